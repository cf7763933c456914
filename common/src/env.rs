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

use crate::action::{Action, ActionConfig};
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
        let prev = (f64::from(ds.x[row - 1]), f64::from(ds.y[row - 1]));
        let yaw = (pos.0 - prev.0).atan2(pos.1 - prev.1);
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
        let (dx, dy) = (s.pos.0 - s.prev.0, s.pos.1 - s.prev.1);
        let d = dx.hypot(dy);
        let yaw = if d < self.cfg.min_displacement { s.yaw } else { dx.atan2(dy) };
        (d / DT, yaw)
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
        let lw = self.cfg.grid.lane_width_m;
        let (lead, traffic_speed) = surroundings(ds, frame, s.pos, vy, s.track, lw);
        let pose = grid::EgoPose {
            x: s.pos.0,
            yaw,
            speed: v,
            route_lanes: route_lanes(ds, t, s.k, s.pos.0, lw),
            lead,
            traffic_speed,
        };
        obs.set_ego(grid::ego_state(&pose, self.cfg.grid.lane_width_m, self.road_width));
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
        let (dv, dphi) = self.cfg.actions.steer(action, v, yaw);
        let v_up = (v + dv).clamp(0.0, self.cfg.max_speed);
        let yaw_up = yaw + dphi;
        let next = (s.pos.0 + v_up * yaw_up.sin() * DT, s.pos.1 + v_up * yaw_up.cos() * DT);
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
                speed_diff: v_up - f64::from(ds.speed[row + 1]),
                jerk_lateral_pct: if jerk_lat { 100.0 } else { 0.0 },
                jerk_longitudinal_pct: if jerk_lon { 100.0 } else { 0.0 },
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
mod tests {
    use super::*;
    use crate::action::{Lateral, Longitudinal};

    /// Two vehicles on a straight road at 10 m/s: vehicle 1 in lane 2, vehicle 2 ahead of it
    /// by 20 m in lane 3, both 200 frames long.
    fn scenario() -> Arc<Scenario> {
        scenario_of(&[(1, 5.49, 0.0), (2, 9.15, 20.0)])
    }

    /// Straight vehicles at 10 m/s, 200 frames long, each `(id, x, y at the first frame)`.
    fn scenario_of(vehicles: &[(u32, f32, f32)]) -> Arc<Scenario> {
        let ys: Vec<Box<dyn Fn(u32) -> f32>> =
            vehicles.iter().map(|&(_, _, y0)| Box::new(move |k: u32| y0 + k as f32) as _).collect();
        let tracks: Vec<(u32, f32, &dyn Fn(u32) -> f32)> =
            vehicles.iter().zip(&ys).map(|(&(v, x, _), y)| (v, x, &**y)).collect();
        Arc::new(Scenario::straight(&tracks, 200).unwrap())
    }

    #[test]
    fn an_episode_runs_from_three_seconds_in_to_the_end_of_the_track() {
        let sc = scenario();
        let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
        let mut obs = ContextGrid::new();
        env.reset(0, &mut obs).unwrap();
        assert_eq!(env.frame(), Some(30));
        let mut steps = 0;
        loop {
            let s = env.step(Action::CRUISE, &mut obs).unwrap();
            steps += 1;
            // Cruising replays the log exactly on a straight constant-speed track.
            assert!(s.reward.r_imit.abs() < 1e-3, "step {steps}: {:?}", s.reward);
            assert!(s.outcome.accel.abs() < 1e-3);
            assert!(!s.outcome.near_collision && !s.outcome.off_road);
            if s.done {
                break;
            }
        }
        assert_eq!(steps, 200 - 30);
        assert!(env.step(Action::CRUISE, &mut obs).is_err(), "stepping a finished episode fails");
    }

    #[test]
    fn the_unicycle_follows_the_update_equation() {
        let sc = scenario();
        let mut cfg = EnvConfig::default();
        cfg.actions.steering = crate::action::Steering::YawRate;
        let mut env = Env::new(Arc::clone(&sc), cfg);
        let mut obs = ContextGrid::new();
        env.reset(0, &mut obs).unwrap();
        let (x0, y0) = env.ego_position().unwrap();
        let a = Action::new(Lateral::SoftRight, Longitudinal::Accelerate);
        env.step(a, &mut obs).unwrap();
        // v = 10 (1 m per 0.1 s), φ = 0; v_up = 10.1, φ_up = 0.01.
        let (x1, y1) = env.ego_position().unwrap();
        assert!((x1 - (x0 + 10.1 * 0.01f64.sin() * 0.1)).abs() < 1e-9);
        assert!((y1 - (y0 + 10.1 * 0.01f64.cos() * 0.1)).abs() < 1e-9);
        let (v, yaw) = env.ego_kinematics().unwrap();
        assert!((v - 10.1).abs() < 1e-6 && (yaw - 0.01).abs() < 1e-9);
        // A jerk: soft right → soft left moves the lateral index by two.
        let s =
            env.step(Action::new(Lateral::SoftLeft, Longitudinal::Accelerate), &mut obs).unwrap();
        assert!(s.outcome.jerk);
        assert!((s.outcome.accel - 1.0).abs() < 1e-6);
    }

    #[test]
    fn observations_carry_the_ego_state() {
        let sc = scenario();
        let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
        let mut obs = ContextGrid::new();
        env.reset(0, &mut obs).unwrap();
        // Vehicle 1 at x = 5.49 m: lane 1 (from 0) of 3.6576 m, 0.0 from its centre; left of
        // the road's centre; straight at 10 m/s; its route keeps the lane; the vehicle ahead
        // drives in the lane to the right, so its own lane ahead is free.
        let e = obs.ego();
        let on_road = 5.49 / env.road_width() - 0.5;
        let want = [5.49 / 3.6576 - 1.5, on_road, 0.0, -0.5, 0.0, 1.0, 0.0];
        for (got, want) in e.iter().zip(want) {
            assert!((f64::from(*got) - want).abs() < 1e-3, "{e:?} vs {want:?}");
        }
        // Braking and steering left into lane 0: slower, heading left, and the route (its
        // recorded vehicle stays in lane 1) asks for one lane to the right.
        for _ in 0..20 {
            env.step(Action::new(Lateral::HardLeft, Longitudinal::Brake), &mut obs).unwrap();
        }
        let (x, _) = env.ego_position().unwrap();
        assert!(x < 3.6576, "still in lane 1 at x = {x}");
        let e = obs.ego();
        assert!(e[1] < want[1] as f32, "{e:?}");
        assert!(e[2] < 0.0 && e[3] < -0.5, "{e:?}");
        assert_eq!(e[4], 0.5, "{e:?}");
    }

    #[test]
    fn the_ego_state_measures_the_lead_vehicle_not_the_log() {
        // Vehicle 2 drives 20 m ahead of vehicle 1 in the same lane.
        let sc = scenario_of(&[(1, 5.49, 0.0), (2, 5.49, 20.0)]);
        let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
        let mut obs = ContextGrid::new();
        env.reset(0, &mut obs).unwrap();
        let e = obs.ego();
        assert!((f64::from(e[5]) - 20.0 / grid::LEAD_RANGE_M).abs() < 1e-3, "{e:?}");
        assert!(e[6].abs() < 1e-3, "same speed, no closing: {e:?}");
        // Braking: the gap opens and the lead pulls away (negative closing speed).
        for _ in 0..5 {
            env.step(Action::new(Lateral::SameLane, Longitudinal::Brake), &mut obs).unwrap();
        }
        let e2 = obs.ego();
        assert!(e2[5] > e[5] && e2[6] < -0.1, "{e2:?}");
    }

    #[test]
    fn the_policy_never_sees_where_the_recorded_driver_is() {
        // Two scenes that differ only in the ego's own recorded track after frame 40: in one
        // the recorded driver keeps 10 m/s, in the other it speeds up to 15 m/s (same lane).
        // Driven by the same actions, the ego sees the same state in both.
        let lead = |k: u32| 40.0 + k as f32;
        let steady = Arc::new(
            Scenario::straight(&[(1, 5.49, &|k| k as f32), (2, 5.49, &lead)], 200).unwrap(),
        );
        let speeds_up = |k: u32| if k < 40 { k as f32 } else { 40.0 + 1.5 * (k - 40) as f32 };
        let faster =
            Arc::new(Scenario::straight(&[(1, 5.49, &speeds_up), (2, 5.49, &lead)], 200).unwrap());
        let (mut a, mut b) =
            (Env::new(steady, EnvConfig::default()), Env::new(faster, EnvConfig::default()));
        let (mut oa, mut ob) = (ContextGrid::new(), ContextGrid::new());
        a.reset(0, &mut oa).unwrap();
        b.reset(0, &mut ob).unwrap();
        for _ in 0..30 {
            let act = Action::new(Lateral::SameLane, Longitudinal::Cruise);
            let (sa, sb) = (a.step(act, &mut oa).unwrap(), b.step(act, &mut ob).unwrap());
            assert_eq!(oa.ego(), ob.ego());
            assert_eq!(oa.values(), ob.values());
            // The reward still measures the recorded driver (Algorithm 2's imitation term).
            let _ = (sa, sb);
        }
        assert_ne!(
            a.step(Action::CRUISE, &mut oa).unwrap().reward.total,
            b.step(Action::CRUISE, &mut ob).unwrap().reward.total,
            "the scenes should differ in the reward"
        );
    }

    #[test]
    fn the_grid_sees_the_other_vehicle_ahead_right() {
        let sc = scenario();
        let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
        let mut obs = ContextGrid::new();
        env.reset(0, &mut obs).unwrap();
        // Vehicle 2 is 20 m (65.6 ft) ahead, one lane right: row 6 − round(65.6/15) = 2.
        assert_eq!(obs.get(29, 2, 2), 1.0);
        assert_eq!(obs.values()[..30 * 39].iter().filter(|&&v| v == 1.0).count(), 30);
        // Its predicted future stays 20 m ahead relative to the ego's projection.
        assert_eq!(obs.get(30, 2, 2), crate::grid::pom(1));
    }

    #[test]
    fn steering_off_the_road_is_penalised() {
        let sc = scenario();
        let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
        let mut obs = ContextGrid::new();
        env.reset(0, &mut obs).unwrap();
        let mut off = false;
        for _ in 0..60 {
            let s =
                env.step(Action::new(Lateral::HardLeft, Longitudinal::Cruise), &mut obs).unwrap();
            if s.outcome.off_road {
                assert_eq!(s.reward.r_off_road, -6.0);
                off = true;
                break;
            }
        }
        assert!(off, "hard left for 6 s leaves the road");
    }

    #[test]
    fn logged_observations_match_the_first_observation_of_an_episode() {
        let sc = scenario();
        let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
        let mut obs = ContextGrid::new();
        env.reset(0, &mut obs).unwrap();
        let mut seen = 0;
        logged_observations(&sc, 0, GridMode::PMP, &GridGeometry::default(), |k, row, g| {
            if k == 29 {
                assert_eq!(g.values(), obs.values());
                assert_eq!(row, 29);
            }
            seen += 1;
        })
        .unwrap();
        assert_eq!(seen, 200 - 29);
    }

    #[test]
    fn vec_env_restarts_finished_episodes() {
        let sc = scenario();
        let mut v = VecEnv::new(sc, EnvConfig::default(), 3, 1).unwrap();
        let mut out = Vec::new();
        for _ in 0..400 {
            v.step(&[Action::CRUISE; 3], &mut out).unwrap();
        }
        assert_eq!(out.len(), 3);
        assert!(v.episodes_done >= 6, "{}", v.episodes_done);
    }
}
