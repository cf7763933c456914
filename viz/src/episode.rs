//! [`FrameView`]s from the environment: one step ([`FrameView::capture`]) or a whole episode
//! played by a policy ([`record_episode`]).
//!
//! Only the environment's public API is used: the ego's position and kinematics, the current
//! frame and row, the observation (`Env::observe`), and the scenario's dataset (neighbours via
//! `Dataset::near`, sizes from the tracks) and prediction cache.

use pmp_common::action::Action;
use pmp_common::env::Env;
use pmp_common::grid::{self, ContextGrid, FUTURE, PAST};
use pmp_common::units::DT;

use crate::render::{FrameView, GridView, PredictedPose, RoadView, VehicleView};
use crate::{Error, Result};

/// Longitudinal reach around the ego within which neighbours are captured, metres.
pub const CAPTURE_REACH_M: f64 = 100.0;

/// Rows back over which a neighbour's heading is measured (0.3 s: the logged positions are
/// noisy from one frame to the next).
const HEADING_ROWS: usize = 3;

impl FrameView {
    /// The view of `env`'s current step: `grid` is its observation (as `Env::observe` wrote
    /// it), `action` the action about to be taken, `title` the caption's first line. The time
    /// is counted from the episode's first step. `None` when no episode is running.
    pub fn capture(
        env: &Env,
        grid: &ContextGrid,
        action: Option<Action>,
        title: &str,
    ) -> Option<FrameView> {
        let (x, y) = env.ego_position()?;
        let (speed, yaw) = env.ego_kinematics()?;
        let frame = env.frame()?;
        let row = env.row()?;
        let track_ix = env.episode()?;
        let sc = env.scenario();
        let ds = &sc.ds;
        let track = ds.tracks.get(track_ix as usize)?;
        let cfg = env.config();
        let with_future = cfg.mode.uses_future();

        let mut ego = VehicleView::new(
            track.vehicle,
            x,
            y,
            yaw,
            f64::from(track.length),
            f64::from(track.width),
        );
        let (vx, vy) = (speed * yaw.sin(), speed * yaw.cos());
        ego.future = grid::ego_projection((x, y), (vx, vy))
            .iter()
            .enumerate()
            .map(|(k, &(px, py))| PredictedPose { tau: k + 1, x: px, y: py, yaw, p: 1.0 })
            .collect();

        let mut neighbours = Vec::new();
        for o in ds.near(frame, y as f32, CAPTURE_REACH_M as f32) {
            if o.track == track_ix || (f64::from(o.y) - y).abs() > CAPTURE_REACH_M {
                continue;
            }
            let Some(t) = ds.tracks.get(o.track as usize) else { continue };
            let r = o.row as usize;
            let (ox, oy) = (f64::from(o.x), f64::from(o.y));
            let back = r.saturating_sub(HEADING_ROWS).max(t.offset as usize);
            let yaw = if back < r {
                let (dx, dy) = (ox - f64::from(ds.x[back]), oy - f64::from(ds.y[back]));
                if dx.hypot(dy) > 0.05 { dx.atan2(dy) } else { 0.0 }
            } else {
                0.0
            };
            let mut v =
                VehicleView::new(t.vehicle, ox, oy, yaw, f64::from(t.length), f64::from(t.width));
            if with_future && r < sc.preds.len() {
                let fut = sc.preds.future(r);
                let mut prev = (ox, oy);
                let mut heading = yaw;
                v.future = fut
                    .iter()
                    .take(FUTURE)
                    .enumerate()
                    .map(|(k, &(dx, dy))| {
                        let p = (ox + f64::from(dx), oy + f64::from(dy));
                        let (ddx, ddy) = (p.0 - prev.0, p.1 - prev.1);
                        if ddx.hypot(ddy) > 0.02 {
                            heading = ddx.atan2(ddy);
                        }
                        prev = p;
                        PredictedPose {
                            tau: k + 1,
                            x: p.0,
                            y: p.1,
                            yaw: heading,
                            p: grid::pom(k + 1),
                        }
                    })
                    .collect();
            }
            neighbours.push(v);
        }
        let logged = (row < ds.rows()).then(|| {
            let (lx, ly) = (f64::from(ds.x[row]), f64::from(ds.y[row]));
            let back = row.saturating_sub(HEADING_ROWS).max(track.offset as usize);
            let (dx, dy) = (lx - f64::from(ds.x[back]), ly - f64::from(ds.y[back]));
            let lyaw = if dx.hypot(dy) > 0.05 { dx.atan2(dy) } else { yaw };
            VehicleView::new(track.vehicle, lx, ly, lyaw, ego.length, ego.width)
        });
        let first_frame = track.first_frame + (PAST as u32 - 1);
        Some(FrameView {
            title: title.to_string(),
            frame,
            time_s: f64::from(frame.saturating_sub(first_frame)) * DT,
            ego,
            speed,
            logged,
            neighbours,
            grid: Some(GridView::from_grid(grid, cfg.mode, cfg.grid)),
            action,
            road: RoadView::from_width(env.road_width()),
            events: Vec::new(),
        })
    }
}

/// Which steps of an episode [`record_episode`] keeps.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordOptions {
    /// Keep every this many steps (1: all). Default 1.
    pub every: usize,
    /// Stop after this many frames. Default none.
    pub max_frames: Option<usize>,
    /// Keep only this step (0-based) and stop after it; overrides `every`. Default none.
    pub only_step: Option<usize>,
    /// The caption's first line of every frame.
    pub title: String,
}

impl Default for RecordOptions {
    fn default() -> Self {
        RecordOptions { every: 1, max_frames: None, only_step: None, title: String::new() }
    }
}

/// The frames of an episode and what happened in it.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// The frames kept.
    pub frames: Vec<FrameView>,
    /// Steps played (fewer than the episode's when recording stopped early).
    pub steps: usize,
    /// Steps of the whole episode.
    pub episode_steps: usize,
    /// Steps with a near collision.
    pub near_collisions: usize,
    /// Steps off the road.
    pub off_road: usize,
    /// Sum of the rewards of the steps played.
    pub reward: f64,
}

/// The number of steps of episode `episode` (a track index) of `env`'s scenario: the track's
/// frames less the 3 s of history; `None` for a track too short for an episode.
pub fn episode_steps(env: &Env, episode: u32) -> Option<usize> {
    let t = env.scenario().ds.tracks.get(episode as usize)?;
    (t.len as usize > PAST + 1).then(|| t.len as usize - PAST)
}

/// Plays episode `episode` (an index into the dataset's tracks) of `env` with `policy`, which
/// gets the environment and its observation and returns the action, and keeps the frames
/// `opts` selects. A frame shows the state before its step, the action taken and the step's
/// events (near collision, off road). Recording stops after the last frame wanted.
pub fn record_episode(
    env: &mut Env,
    episode: u32,
    opts: &RecordOptions,
    mut policy: impl FnMut(&Env, &ContextGrid) -> Action,
) -> Result<Recording> {
    if opts.every == 0 {
        return Err(Error::invalid("every", "must be at least 1"));
    }
    if opts.max_frames == Some(0) {
        return Err(Error::invalid("max frames", "must be at least 1"));
    }
    let total = episode_steps(env, episode).ok_or_else(|| {
        let ds = &env.scenario().ds;
        match ds.tracks.get(episode as usize) {
            Some(t) => Error::invalid(
                "episode",
                format!(
                    "vehicle {} has {} frames; an episode needs more than {}",
                    t.vehicle,
                    t.len,
                    PAST + 1
                ),
            ),
            None => Error::invalid(
                "episode",
                format!("{episode} is not a track of {} ({} tracks)", ds.name, ds.tracks.len()),
            ),
        }
    })?;
    if let Some(k) = opts.only_step
        && k >= total
    {
        return Err(Error::invalid(
            "frame",
            format!("step {k} is past the episode's end ({total} steps)"),
        ));
    }
    let mut obs = ContextGrid::new();
    env.reset(episode, &mut obs)?;
    let mut rec = Recording {
        frames: Vec::new(),
        steps: 0,
        episode_steps: total,
        near_collisions: 0,
        off_road: 0,
        reward: 0.0,
    };
    loop {
        let k = rec.steps;
        let action = policy(env, &obs);
        let keep = match opts.only_step {
            Some(s) => k == s,
            None => k.is_multiple_of(opts.every),
        };
        let view =
            if keep { FrameView::capture(env, &obs, Some(action), &opts.title) } else { None };
        let step = env.step(action, &mut obs)?;
        rec.steps += 1;
        rec.reward += step.reward.total;
        if step.outcome.near_collision {
            rec.near_collisions += 1;
        }
        if step.outcome.off_road {
            rec.off_road += 1;
        }
        if let Some(mut v) = view {
            if step.outcome.near_collision {
                v.events.push("near collision".into());
            }
            if step.outcome.off_road {
                v.events.push("off road".into());
            }
            rec.frames.push(v);
        }
        let enough = match opts.only_step {
            Some(s) => k >= s,
            None => opts.max_frames.is_some_and(|m| rec.frames.len() >= m),
        };
        if step.done || enough {
            break;
        }
    }
    Ok(rec)
}
