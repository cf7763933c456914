//! The driving environment: a unicycle ego among vehicles that replay their NGSIM logs.
//!
//! One episode per recorded vehicle: the ego starts at that vehicle's state once 3 s of its
//! history exist (the grid's past channels need them), the other vehicles replay their logs
//! and never react, and the episode ends where the recorded track ends (the reward needs the
//! logged position one step ahead). The recorded vehicle itself is removed from the scene.
//!
//! `reset(episode)` / `step(action)` follow the Gym conventions; episodes are deterministic
//! given the data and the actions, and [`VecEnv`] shuffles its episode order from a seed.
//!
//! Dynamics (the paper's equation "update_equ"): speed and yaw come from the last displacement,
//! the action adds its (Δv, Δφ), and the unicycle steps `x += v sin φ Δt`, `y += v cos φ Δt`.

use std::sync::Arc;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::action::{Action, ActionConfig, Lateral};
use crate::grid::{self, ContextGrid, FUTURE, FutureInput, GridGeometry, GridMode, PAST};
use crate::labels::{LabelConfig, Labels};
use crate::metrics::{Detail, StepOutcome};
use crate::ngsim::{Dataset, Location, ParseReport, RawRow, Track};
use crate::predict::{ConstantVelocity, PredictionCache};
use crate::reward::{self, RewardConfig, RewardTerms};
use crate::units::{DT, LANE_WIDTH_M};
use crate::{Error, Result};

/// One in this many tracks (by index) is a held-out episode: the `test` split of a window
/// (`pmp`'s `WINDOW@test` datasets and the Gymnasium environment's `split="test"`); the others
/// are its `train` split.
pub const TEST_EVERY: u32 = 5;

/// The road guard's lines lie this far inside the road's edges, metres ([`Env::road_guard`]):
/// a decision is kept only if the ego's centre stays that far inside.
pub const ROAD_GUARD_MARGIN_M: f64 = 0.2;

/// Steps the road guard follows a decision with "same lane & cruise" ([`Env::road_excursion`]):
/// 2 s, longer than the lateral-speed controller takes to straighten from its largest yaw
/// (0.35 rad at 0.03 rad per step: 12 steps).
pub const ROAD_GUARD_SETTLE_STEPS: u32 = 20;

/// Configuration of the environment, with the paper's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// (Δv, Δφ) of the 20 actions.
    pub actions: ActionConfig,
    /// Constants of Algorithm 2.
    pub reward: RewardConfig,
    /// Grid cell sizes.
    pub grid: GridGeometry,
    /// Which channels the observation fills (P, PP or PMP). Default PMP.
    pub mode: GridMode,
    /// Road lanes for the off-road test; `None` takes the site's (`Location::road_lanes`).
    pub road_lanes: Option<u32>,
    /// Upper bound of the ego's speed, m/s. Default 40.
    pub max_speed: f64,
    /// Below this displacement per step (m) the yaw is kept from the previous step, since a
    /// standing vehicle has no heading. Default 0.01.
    pub min_displacement: f64,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            actions: ActionConfig::default(),
            reward: RewardConfig::default(),
            grid: GridGeometry::default(),
            mode: GridMode::PMP,
            road_lanes: None,
            max_speed: 40.0,
            min_displacement: 0.01,
        }
    }
}

/// Everything an environment reads: one window's data, its predictions and its labels.
#[derive(Debug)]
pub struct Scenario {
    /// The indexed window.
    pub ds: Dataset,
    /// Cached predictions for every (vehicle, frame) of `ds`.
    pub preds: PredictionCache,
    /// Rule-based and human decisions per row.
    pub labels: Labels,
}

impl Scenario {
    /// Bundles a window with its predictions, computing its labels.
    pub fn new(
        ds: Dataset,
        preds: PredictionCache,
        labels_cfg: &LabelConfig,
        actions: &ActionConfig,
    ) -> Result<Scenario> {
        if preds.len() != ds.rows() {
            return Err(Error::invalid(
                "predictions",
                format!("cache has {} rows, window {} has {}", preds.len(), ds.name, ds.rows()),
            ));
        }
        let labels = Labels::compute(&ds, labels_cfg, actions);
        Ok(Scenario { ds, preds, labels })
    }

    /// A synthetic scene for tests and examples: vehicles that keep their lateral position,
    /// each `(vehicle, x, y)` at `x` metres from the left edge with `y(k)` its longitudinal
    /// position (m) at its k-th frame, all `frames` long from frame 1 (a nominal 10 m/s in the
    /// speed field), on US-101, predicted at constant velocity, default labels.
    pub fn straight(vehicles: &[(u32, f32, &dyn Fn(u32) -> f32)], frames: u32) -> Result<Scenario> {
        let mut rows = Vec::new();
        for &(vehicle, x, y) in vehicles {
            let lane = (f64::from(x) / LANE_WIDTH_M).ceil() as u8;
            rows.extend(
                RawRow::track(vehicle, 1, frames, 10.0, |k| (x, y(k)))
                    .into_iter()
                    .map(|r| RawRow { lane, ..r }),
            );
        }
        let ds = Dataset::from_rows(Location::Us101, 0, rows, &mut ParseReport::default(), false)?;
        Scenario::constant_velocity(ds)
    }

    /// `ds` predicted at constant velocity, with the default labels and actions (tests,
    /// benchmarks and examples on real data without a trained predictor).
    pub fn constant_velocity(ds: Dataset) -> Result<Scenario> {
        let preds = PredictionCache::build(&ds, &ConstantVelocity::default())?;
        Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())
    }

    /// Episodes: indices of tracks long enough for at least one step (history + 2 frames).
    pub fn episodes(&self) -> Vec<u32> {
        (0..self.ds.tracks.len() as u32)
            .filter(|&t| self.ds.tracks[t as usize].len as usize > PAST + 1)
            .collect()
    }
}

/// Result of one step.
#[derive(Debug, Clone, Copy)]
pub struct Step {
    /// Terms of the reward (Algorithm 2).
    pub reward: RewardTerms,
    /// True when the episode ended with this step.
    pub done: bool,
    /// True when it ended because the recording ended: a time limit (Gymnasium's
    /// `truncated`), not a terminal state. The observation then holds the final state, and
    /// value targets bootstrap from it. Every episode ends so today; `done && !truncated`
    /// would be a real terminal (leaving the road or a collision, if chosen).
    pub truncated: bool,
    /// What the metrics count for this step.
    pub outcome: StepOutcome,
    /// Rule-based decision of the recorded vehicle at this step (cruise sub-sampling uses it).
    pub rule: Action,
    /// Human decision of the recorded vehicle at this step.
    pub human: Action,
}

/// A single environment over one [`Scenario`].
#[derive(Debug, Clone)]
pub struct Env {
    scenario: Arc<Scenario>,
    cfg: EnvConfig,
    road_width: f64,
    state: Option<EgoState>,
    others: Vec<(f64, f64)>,
}

/// The ego's state inside an episode.
#[derive(Debug, Clone)]
struct EgoState {
    track: u32,
    /// Row offset of the current step inside the track (frame = first_frame + k).
    k: u32,
    pos: (f64, f64),
    prev: (f64, f64),
    yaw: f64,
    /// Past occupancy masks for t−29..t, as a ring indexed by `k % PAST`.
    masks: [u64; PAST],
    prev_action: Option<Action>,
    steps: u32,
}

impl Env {
    /// An environment over `scenario`.
    pub fn new(scenario: Arc<Scenario>, cfg: EnvConfig) -> Env {
        let lanes = cfg.road_lanes.unwrap_or_else(|| scenario.ds.location.road_lanes());
        let road_width = f64::from(lanes) * LANE_WIDTH_M;
        Env { scenario, cfg, road_width, state: None, others: Vec::with_capacity(64) }
    }

    /// The scenario this environment replays.
    pub fn scenario(&self) -> &Arc<Scenario> {
        &self.scenario
    }

    /// The configuration.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// Road width for the off-road test, metres.
    pub fn road_width(&self) -> f64 {
        self.road_width
    }

    /// Starts the episode of track `episode` (an index into `Dataset::tracks`) and writes the
    /// first observation into `obs`.
    pub fn reset(&mut self, episode: u32, obs: &mut ContextGrid) -> Result<()> {
        self.reset_at(episode, 0, obs)
    }

    /// Like [`Env::reset`], but the episode starts `start` frames into the track: the ego on
    /// the logged state of frame `start + 29` of it, with the 3 s before as its history. An
    /// error when fewer than two frames would be left to drive.
    pub fn reset_at(&mut self, episode: u32, start: u32, obs: &mut ContextGrid) -> Result<()> {
        let ds = &self.scenario.ds;
        let t = *ds.tracks.get(episode as usize).ok_or_else(|| {
            Error::invalid(
                "episode",
                format!("{episode} is not a track of {} ({} tracks)", ds.name, ds.tracks.len()),
            )
        })?;
        if (t.len as usize) <= start as usize + PAST + 1 {
            return Err(Error::invalid(
                "episode",
                format!(
                    "vehicle {} has {} frames; an episode starting {start} frames in needs \
                     more than {}",
                    t.vehicle,
                    t.len,
                    start as usize + PAST + 1
                ),
            ));
        }
        let k = start + (PAST - 1) as u32;
        let mut masks = [0u64; PAST];
        for j in start..start + PAST as u32 {
            let row = (t.offset + j) as usize;
            let ego = (f64::from(ds.x[row]), f64::from(ds.y[row]));
            masks[(j as usize) % PAST] =
                grid::occupancy_mask(ds, t.first_frame + j, ego, Some(episode), &self.cfg.grid)
                    | grid::road_edge_mask(ego.0, self.road_width, &self.cfg.grid);
        }
        let row = (t.offset + k) as usize;
        let pos = (f64::from(ds.x[row]), f64::from(ds.y[row]));
        let logged_prev = (f64::from(ds.x[row - 1]), f64::from(ds.y[row - 1]));
        // A logged step that does not go forward is measurement noise of a standing vehicle
        // (NGSIM's positions, and the synthetic windows', jitter at a standstill): started
        // from it, the unicycle would drive backwards and swing round off the road. Such an
        // ego starts standing, heading along the road.
        let (prev, yaw) = if pos.1 - logged_prev.1 > 0.0 {
            (logged_prev, (pos.0 - logged_prev.0).atan2(pos.1 - logged_prev.1))
        } else {
            (pos, 0.0)
        };
        self.state = Some(EgoState {
            track: episode,
            k,
            pos,
            prev,
            yaw,
            masks,
            prev_action: None,
            steps: 0,
        });
        self.observe(obs);
        Ok(())
    }

    /// Whether an episode is running.
    pub fn running(&self) -> bool {
        self.state.is_some()
    }

    /// Steps taken in the running episode.
    pub fn steps(&self) -> Option<u32> {
        self.state.as_ref().map(|s| s.steps)
    }

    /// Track index of the running episode.
    pub fn episode(&self) -> Option<u32> {
        self.state.as_ref().map(|s| s.track)
    }

    /// The ego's current position (x, y) in metres.
    pub fn ego_position(&self) -> Option<(f64, f64)> {
        self.state.as_ref().map(|s| s.pos)
    }

    /// The ego's current speed (m/s) and yaw (rad), from its last displacement.
    pub fn ego_kinematics(&self) -> Option<(f64, f64)> {
        self.state.as_ref().map(|s| self.speed_yaw(s))
    }

    /// Current frame of the running episode.
    pub fn frame(&self) -> Option<u32> {
        let s = self.state.as_ref()?;
        Some(self.scenario.ds.tracks[s.track as usize].first_frame + s.k)
    }

    /// Dataset row of the recorded vehicle at the current step.
    pub fn row(&self) -> Option<usize> {
        let s = self.state.as_ref()?;
        Some((self.scenario.ds.tracks[s.track as usize].offset + s.k) as usize)
    }

    fn speed_yaw(&self, s: &EgoState) -> (f64, f64) {
        self.speed_yaw_of(s.pos, s.prev, s.yaw)
    }

    /// Speed (m/s) and yaw of an ego at `pos` that was at `prev` one step before, with yaw
    /// `yaw` kept when it barely moved.
    fn speed_yaw_of(&self, pos: (f64, f64), prev: (f64, f64), yaw: f64) -> (f64, f64) {
        let (dx, dy) = (pos.0 - prev.0, pos.1 - prev.1);
        let d = dx.hypot(dy);
        let yaw = if d < self.cfg.min_displacement { yaw } else { dx.atan2(dy) };
        (d / DT, yaw)
    }

    /// The unicycle step (the paper's equation "update_equ") of an ego at `pos` with speed `v`
    /// and yaw `yaw` under `action`: its next position, yaw and speed.
    fn advance(&self, pos: (f64, f64), v: f64, yaw: f64, action: Action) -> ((f64, f64), f64, f64) {
        let (dv, dphi) = self.cfg.actions.steer(action, v, yaw);
        let v_up = (v + dv).clamp(0.0, self.cfg.max_speed);
        let yaw_up = yaw + dphi;
        ((pos.0 + v_up * yaw_up.sin() * DT, pos.1 + v_up * yaw_up.cos() * DT), yaw_up, v_up)
    }

    /// How far and how long the ego's centre would be beyond the road guard's lines
    /// ([`ROAD_GUARD_MARGIN_M`] inside either road edge) if it held `action` for `hold` steps
    /// and then kept its lane at cruise for [`ROAD_GUARD_SETTLE_STEPS`] more: the sum over
    /// those steps of its distance beyond them (metre-steps), 0 when it stays inside. Only the ego's own kinematics and
    /// the road's edges enter (what a vehicle knows of itself and the road; no recording, no
    /// other vehicle). `None` without a running episode.
    pub fn road_excursion(&self, action: Action, hold: u32) -> Option<f64> {
        let s = self.state.as_ref()?;
        let (lo, hi) = (ROAD_GUARD_MARGIN_M, self.road_width - ROAD_GUARD_MARGIN_M);
        let (mut pos, mut prev, mut yaw) = (s.pos, s.prev, s.yaw);
        let mut outside = 0.0f64;
        for k in 0..hold.max(1) + ROAD_GUARD_SETTLE_STEPS {
            let a = if k < hold.max(1) { action } else { Action::CRUISE };
            let (v, y) = self.speed_yaw_of(pos, prev, yaw);
            let (next, yaw_up, _) = self.advance(pos, v, y, a);
            (prev, pos, yaw) = (pos, next, yaw_up);
            outside += (lo - pos.0).max(pos.0 - hi).max(0.0);
        }
        Some(outside)
    }

    /// The road guard, a safety layer over a planner's decision (the DDQN's, when
    /// `DdqnConfig::road_guard` is on; docs/design.md "The road guard"): `action` itself when
    /// holding it for `hold` steps keeps the ego inside the road ([`Env::road_excursion`] 0);
    /// otherwise the same longitudinal action with the nearest lateral one that does (nearest
    /// by index, ties toward the road's middle); when none does, the one that leaves it least.
    /// `action` without a running episode.
    pub fn road_guard(&self, action: Action, hold: u32) -> Action {
        let Some(first) = self.road_excursion(action, hold) else { return action };
        if first == 0.0 {
            return action;
        }
        let x = self.state.as_ref().map_or(0.0, |s| s.pos.0);
        // Toward the middle: right (higher index) when left of it.
        let toward = if x < self.road_width / 2.0 { 1 } else { -1 };
        let own = action.lateral as i32;
        let mut best = (action, first);
        for d in 1..Lateral::ALL.len() as i32 {
            for i in [own + toward * d, own - toward * d] {
                let Some(lateral) = usize::try_from(i).ok().and_then(Lateral::from_index) else {
                    continue;
                };
                let candidate = Action::new(lateral, action.longitudinal);
                let e = self.road_excursion(candidate, hold).unwrap_or(f64::INFINITY);
                if e == 0.0 {
                    return candidate;
                }
                if e < best.1 {
                    best = (candidate, e);
                }
            }
        }
        best.0
    }

    /// Writes the observation of the current state into `obs`.
    pub fn observe(&self, obs: &mut ContextGrid) {
        let Some(s) = self.state.as_ref() else {
            obs.clear();
            return;
        };
        // Ring → oldest-first array.
        let mut masks = [0u64; PAST];
        for (j, m) in masks.iter_mut().enumerate() {
            let age = PAST - 1 - j; // j = 0 is t−29
            let k = s.k as usize - age;
            *m = s.masks[k % PAST];
        }
        let (v, yaw) = self.speed_yaw(s);
        let (vx, vy) = (v * yaw.sin(), v * yaw.cos());
        let mut ego_future = [(0.0, 0.0); FUTURE];
        for (tau, e) in ego_future.iter_mut().enumerate() {
            let dt = (tau + 1) as f64 * DT;
            *e = (s.pos.0 + vx * dt, s.pos.1 + vy * dt);
        }
        let ds = &self.scenario.ds;
        let t = &ds.tracks[s.track as usize];
        let frame = t.first_frame + s.k;
        let future = FutureInput {
            ds,
            preds: &self.scenario.preds,
            frame,
            ego_future: &ego_future,
            exclude_track: Some(s.track),
        };
        let fut = if self.cfg.mode == GridMode::PMP { Some(&future) } else { None };
        grid::build(&masks, fut, self.cfg.mode, &self.cfg.grid, obs);
        obs.set_ego(self.ego_state_of(s, v, yaw));
    }

    /// The ego state of the current state ([`ContextGrid::ego`] of [`Env::observe`]) without
    /// building the grid; `None` without a running episode.
    pub fn ego_state(&self) -> Option<[f32; grid::EGO_FEATURES]> {
        self.state.as_ref().map(|s| {
            let (v, yaw) = self.speed_yaw(s);
            self.ego_state_of(s, v, yaw)
        })
    }

    /// The ego state of `s`, whose speed and heading ([`Env::speed_yaw`]) are `v`, `yaw`.
    fn ego_state_of(&self, s: &EgoState, v: f64, yaw: f64) -> [f32; grid::EGO_FEATURES] {
        let ds = &self.scenario.ds;
        let t = &ds.tracks[s.track as usize];
        let frame = t.first_frame + s.k;
        let lw = self.cfg.grid.lane_width_m;
        let vy = v * yaw.cos();
        let (lead, traffic_speed) = surroundings(ds, frame, s.pos, vy, s.track, lw);
        let pose = grid::EgoPose {
            x: s.pos.0,
            yaw,
            speed: v,
            route_lanes: route_lanes(ds, t, s.k, s.pos.0, lw),
            lead,
            traffic_speed,
        };
        grid::ego_state(&pose, lw, self.road_width)
    }

    /// Applies `action` for one step and writes the next observation into `obs` (when the
    /// episode ended by truncation, the final state's observation, for bootstrapping).
    pub fn step(&mut self, action: Action, obs: &mut ContextGrid) -> Result<Step> {
        let mut s = self
            .state
            .take()
            .ok_or_else(|| Error::invalid("step", "no running episode: call reset first"))?;
        let sc = Arc::clone(&self.scenario);
        let ds = &sc.ds;
        let t = ds.tracks[s.track as usize];
        let row = (t.offset + s.k) as usize;

        let (v, yaw) = self.speed_yaw(&s);
        let (next, yaw_up, v_up) = self.advance(s.pos, v, yaw, action);
        let next_frame = t.first_frame + s.k + 1;
        let actual = (f64::from(ds.x[row + 1]), f64::from(ds.y[row + 1]));

        self.others.clear();
        let reach = crate::units::ft_to_m(self.cfg.reward.sensor_range_long_ft);
        for o in ds.near(next_frame, next.1 as f32, reach as f32) {
            if o.track != s.track {
                self.others.push((f64::from(o.x), f64::from(o.y)));
            }
        }
        let terms = reward::reward(&self.cfg.reward, next, actual, &self.others, self.road_width);
        let (jerk_lat, jerk_lon) =
            s.prev_action.map_or((false, false), |p| action.jerk_axes_after(p));
        let jerk = jerk_lat || jerk_lon;
        let labels = &sc.labels;
        let outcome = StepOutcome {
            consensus: labels.consensus(row),
            accel: (v_up - v) / DT,
            jerk,
            near_collision: terms.n_count > 0,
            off_road: terms.r_off_road != 0.0,
            reward: terms.total,
            detail: Detail {
                r_dis: terms.r_dis,
                r_imit: terms.r_imit,
                r_off_road: terms.r_off_road,
                log_gap_m: (next.0 - actual.0).hypot(next.1 - actual.1),
                lateral_gap_m: (next.0 - actual.0).abs(),
                longitudinal_gap_m: (next.1 - actual.1).abs(),
                speed_diff: v_up - f64::from(ds.speed[row + 1]),
                jerk_lateral_pct: if jerk_lat { 100.0 } else { 0.0 },
                jerk_longitudinal_pct: if jerk_lon { 100.0 } else { 0.0 },
                near_collision_rear_pct: if terms.n_count > 0 && terms.n_behind == terms.n_count {
                    100.0
                } else {
                    0.0
                },
            },
        };

        s.prev = s.pos;
        s.pos = next;
        s.yaw = yaw_up;
        s.k += 1;
        s.steps += 1;
        s.prev_action = Some(action);
        let done = (s.k + 1) as usize >= t.len as usize;
        let mask = grid::occupancy_mask(ds, next_frame, next, Some(s.track), &self.cfg.grid)
            | grid::road_edge_mask(next.0, self.road_width, &self.cfg.grid);
        s.masks[s.k as usize % PAST] = mask;
        let step = Step {
            reward: terms,
            done,
            truncated: done,
            outcome,
            rule: labels.rule[row],
            human: labels.human[row],
        };
        // The final state is observed too (a truncation bootstraps from it); the episode is
        // over afterwards.
        self.state = Some(s);
        self.observe(obs);
        if done {
            self.state = None;
        }
        Ok(step)
    }
}

/// Visits the observation the recorded vehicle of `track` itself had at every step of its
/// episode (as if it were the ego: past masks relative to its logged positions, the future
/// relative to its constant-velocity projection): `visit(k, row, grid)` for each row offset
/// `k` from 29 to the last. These are the imitation network's training samples; masks slide,
/// so each step costs one mask and one grid build.
pub fn logged_observations(
    sc: &Scenario,
    track: u32,
    mode: GridMode,
    geo: &GridGeometry,
    mut visit: impl FnMut(u32, usize, &ContextGrid),
) -> Result<()> {
    let ds = &sc.ds;
    let t = *ds
        .tracks
        .get(track as usize)
        .ok_or_else(|| Error::invalid("track", format!("{track} is not a track of {}", ds.name)))?;
    if (t.len as usize) < PAST {
        return Ok(());
    }
    let pos = |k: u32| {
        let r = (t.offset + k) as usize;
        (f64::from(ds.x[r]), f64::from(ds.y[r]))
    };
    let road_width = f64::from(ds.location.road_lanes()) * LANE_WIDTH_M;
    let mask_at = |k: u32| {
        grid::occupancy_mask(ds, t.first_frame + k, pos(k), Some(track), geo)
            | grid::road_edge_mask(pos(k).0, road_width, geo)
    };
    let mut ring = [0u64; PAST];
    for k in 0..(PAST as u32 - 1) {
        ring[k as usize % PAST] = mask_at(k);
    }
    let mut grid = ContextGrid::new();
    let mut masks = [0u64; PAST];
    for k in (PAST as u32 - 1)..t.len {
        ring[k as usize % PAST] = mask_at(k);
        for (j, m) in masks.iter_mut().enumerate() {
            *m = ring[(k as usize + 1 + j) % PAST];
        }
        let (p, q) = (pos(k), pos(k - 1));
        let vel = ((p.0 - q.0) / DT, (p.1 - q.1) / DT);
        let ego_future = grid::ego_projection(p, vel);
        let future = FutureInput {
            ds,
            preds: &sc.preds,
            frame: t.first_frame + k,
            ego_future: &ego_future,
            exclude_track: Some(track),
        };
        let fut = if mode == GridMode::PMP { Some(&future) } else { None };
        grid::build(&masks, fut, mode, geo, &mut grid);
        // As `Env` does by default: below 0.01 m per step a standing vehicle has no heading.
        let speed = vel.0.hypot(vel.1);
        let yaw = if speed * DT < 0.01 { 0.0 } else { vel.0.atan2(vel.1) };
        let (lead, traffic_speed) =
            surroundings(ds, t.first_frame + k, p, vel.1, track, geo.lane_width_m);
        let pose = grid::EgoPose {
            x: p.0,
            yaw,
            speed,
            route_lanes: route_lanes(ds, &t, k, p.0, geo.lane_width_m),
            lead,
            traffic_speed,
        };
        grid.set_ego(grid::ego_state(&pose, geo.lane_width_m, road_width));
        visit(k, (t.offset + k) as usize, &grid);
    }
    Ok(())
}

/// The route command at row offset `k` of `track` for an ego at lateral position `x`: lanes
/// from the ego's lane to the one the recorded vehicle is in [`grid::ROUTE_HORIZON_S`] later
/// (its track's end when sooner). Whole lanes only: what a navigation system tells a driver.
fn route_lanes(ds: &Dataset, t: &Track, k: u32, x: f64, lane_width: f64) -> i32 {
    let ahead = (grid::ROUTE_HORIZON_S / DT).round() as u32;
    let row = (t.offset + (k + ahead).min(t.len - 1)) as usize;
    let target = f64::from(ds.x[row]);
    ((target / lane_width).floor() - (x / lane_width).floor()) as i32
}

/// What the ego's sensors see at `frame` around `pos`, other than `exclude`, in one pass over
/// the vehicles within [`grid::LEAD_RANGE_M`]:
/// - the lead vehicle, the nearest one ahead in the same lane (lateral distance below half a
///   lane): its gap (m) and closing speed against the ego's longitudinal speed `ego_vy` (m/s),
///   as a forward radar measures them;
/// - the traffic's speed, the mean speed (m/s) of the vehicles ahead or behind and within 1.5
///   lanes to either side (the ego's lane and the two beside it).
///
/// Each is `None` when there is no such vehicle.
fn surroundings(
    ds: &Dataset,
    frame: u32,
    pos: (f64, f64),
    ego_vy: f64,
    exclude: u32,
    lane_width: f64,
) -> (Option<(f64, f64)>, Option<f64>) {
    let mut lead: Option<(f64, f64)> = None;
    let (mut sum, mut n) = (0.0, 0u32);
    for o in ds.near(frame, pos.1 as f32, grid::LEAD_RANGE_M as f32) {
        if o.track == exclude {
            continue;
        }
        let (dx, dy) = (f64::from(o.x) - pos.0, f64::from(o.y) - pos.1);
        let speed = f64::from(ds.speed[o.row as usize]);
        if dy.abs() <= grid::LEAD_RANGE_M && dx.abs() <= 1.5 * lane_width {
            sum += speed;
            n += 1;
        }
        if dy > 0.0
            && dy <= grid::LEAD_RANGE_M
            && dx.abs() < lane_width / 2.0
            && lead.is_none_or(|(g, _)| dy < g)
        {
            lead = Some((dy, ego_vy - speed));
        }
    }
    (lead, (n > 0).then(|| sum / f64::from(n)))
}

/// A scenario's episodes in a seeded shuffle, cycled: where [`VecEnv`] and the in-process
/// trainer take their next episode from.
#[derive(Debug, Clone)]
pub struct EpisodeCycle {
    queue: Vec<u32>,
    next: usize,
}

impl EpisodeCycle {
    /// Every episode of `scenario`, shuffled by `seed`; an error when it has none.
    pub fn new(scenario: &Scenario, seed: u64) -> Result<EpisodeCycle> {
        Self::of(scenario, scenario.episodes(), seed)
    }

    /// `episodes` of `scenario` (track indices; e.g. a training split), shuffled by `seed`; an
    /// error when there are none or one is not an episode of `scenario`.
    pub fn of(scenario: &Scenario, mut episodes: Vec<u32>, seed: u64) -> Result<EpisodeCycle> {
        if episodes.is_empty() {
            return Err(Error::invalid(
                "scenario",
                format!("window {} has no track long enough for an episode", scenario.ds.name),
            ));
        }
        let all = scenario.episodes();
        if let Some(bad) = episodes.iter().find(|e| all.binary_search(e).is_err()) {
            return Err(Error::invalid(
                "episodes",
                format!("{bad} is not an episode of window {}", scenario.ds.name),
            ));
        }
        episodes.shuffle(&mut rand::rngs::StdRng::seed_from_u64(seed));
        Ok(EpisodeCycle { queue: episodes, next: 0 })
    }

    /// The next episode (after the last, the first again).
    pub fn next_episode(&mut self) -> u32 {
        let ep = self.queue[self.next % self.queue.len()];
        self.next += 1;
        ep
    }
}

/// Many environments over one scenario stepped together, each taking episodes in turn from a
/// shared, seeded shuffle of all episodes; an environment whose episode ends starts the next
/// one at once (its observation is then the new episode's first).
#[derive(Debug)]
pub struct VecEnv {
    envs: Vec<Env>,
    episodes: EpisodeCycle,
    /// Observations, one per environment.
    pub obs: Vec<ContextGrid>,
    /// Episodes completed so far.
    pub episodes_done: u64,
}

impl VecEnv {
    /// `n` environments over `scenario`, episodes shuffled by `seed` and cycled.
    pub fn new(scenario: Arc<Scenario>, cfg: EnvConfig, n: usize, seed: u64) -> Result<VecEnv> {
        let episodes = EpisodeCycle::new(&scenario, seed)?;
        let envs: Vec<Env> =
            (0..n.max(1)).map(|_| Env::new(Arc::clone(&scenario), cfg.clone())).collect();
        let obs = (0..envs.len()).map(|_| ContextGrid::new()).collect();
        let mut v = VecEnv { envs, episodes, obs, episodes_done: 0 };
        for i in 0..v.envs.len() {
            let ep = v.episodes.next_episode();
            v.envs[i].reset(ep, &mut v.obs[i])?;
        }
        Ok(v)
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether there are no environments (never: at least one is made).
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The environments.
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }

    /// Steps every environment with its action; `out[i]` receives environment i's step.
    pub fn step(&mut self, actions: &[Action], out: &mut Vec<Step>) -> Result<()> {
        if actions.len() != self.envs.len() {
            return Err(Error::invalid(
                "actions",
                format!("{} actions for {} environments", actions.len(), self.envs.len()),
            ));
        }
        out.clear();
        for ((env, obs), &a) in self.envs.iter_mut().zip(self.obs.iter_mut()).zip(actions) {
            let step = env.step(a, obs)?;
            if step.done {
                self.episodes_done += 1;
                env.reset(self.episodes.next_episode(), obs)?;
            }
            out.push(step);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
