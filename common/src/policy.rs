//! Non-learned policies: the paper's rule-based policy (an oracle of the labels) and a fair
//! reactive rule planner that looks only at the present.

use serde::{Deserialize, Serialize};

use crate::action::{Action, Lateral, Longitudinal};
use crate::env::Env;
use crate::grid::{EGO_FEATURES, read_ego_state};
use crate::units::{DT, LANE_WIDTH_M};

/// Something that picks an action for an environment's current state.
pub trait Policy {
    /// A short name for reports.
    fn name(&self) -> &str;
    /// The action for `env`'s current state. `env` has a running episode.
    fn act(&mut self, env: &Env) -> Action;
}

/// A policy that decides for several environments at once, so that a learned one runs its
/// network once for all of them: the batched evaluation
/// ([`crate::evaluate::evaluate_batched_with_progress`]) steps a group of episodes in lockstep
/// and asks for all their actions together. A batch policy is made for a number of lanes; each
/// environment keeps its lane for its whole episode, and lanes whose episode ended are left out.
pub trait BatchPolicy {
    /// Sets `actions` to one action per entry of `active` (`(lane, environment)`, each with a
    /// running episode), in order.
    fn act_lanes(&mut self, active: &[(usize, &Env)], actions: &mut Vec<Action>);
}

impl<B: BatchPolicy + ?Sized> BatchPolicy for Box<B> {
    fn act_lanes(&mut self, active: &[(usize, &Env)], actions: &mut Vec<Action>) {
        (**self).act_lanes(active, actions);
    }
}

/// A [`BatchPolicy`] of one lane as a [`Policy`] for one environment (rendering, anything that
/// drives a single episode).
#[derive(Debug, Clone)]
pub struct OneLane<B> {
    batch: B,
    name: &'static str,
    actions: Vec<Action>,
}

impl<B: BatchPolicy> OneLane<B> {
    /// `batch` (made for at least one lane) deciding for one environment, named `name`.
    pub fn new(batch: B, name: &'static str) -> OneLane<B> {
        OneLane { batch, name, actions: Vec::with_capacity(1) }
    }
}

impl<B: BatchPolicy> Policy for OneLane<B> {
    fn name(&self) -> &str {
        self.name
    }

    fn act(&mut self, env: &Env) -> Action {
        self.batch.act_lanes(&[(0, env)], &mut self.actions);
        self.actions.first().copied().unwrap_or(Action::CRUISE)
    }
}

/// One [`Policy`] per lane, as a [`BatchPolicy`] (each decides for its own environment).
#[derive(Debug, Clone)]
pub struct Lanes<P>(pub Vec<P>);

impl<P: Policy> BatchPolicy for Lanes<P> {
    fn act_lanes(&mut self, active: &[(usize, &Env)], actions: &mut Vec<Action>) {
        actions.clear();
        actions.extend(active.iter().map(|&(lane, env)| match self.0.get_mut(lane) {
            Some(p) => p.act(env),
            None => Action::CRUISE,
        }));
    }
}

/// Holds a decision for `period` steps: a learned policy decides at steps 0, P, 2P, … of an
/// episode and repeats its decision in between, as it was trained
/// (`DdqnConfig::decision_period`). With period 1 it decides at every step.
#[derive(Debug, Clone)]
pub struct Hold {
    period: u32,
    action: Action,
}

impl Hold {
    /// Decisions held for `period` steps (at least 1).
    pub fn new(period: u32) -> Hold {
        Hold { period: period.max(1), action: Action::CRUISE }
    }

    /// Steps each decision holds for.
    pub fn period(&self) -> u32 {
        self.period
    }

    /// The decision before the one `act` makes now: `None` at an episode's first step.
    pub fn previous(&self, env: &Env) -> Option<Action> {
        (env.steps().unwrap_or(0) > 0).then_some(self.action)
    }

    /// Whether `env`'s current step is a decision point (where [`Hold::act`] calls `decide`).
    pub fn due(&self, env: &Env) -> bool {
        env.steps().unwrap_or(0).is_multiple_of(self.period)
    }

    /// The action for `env`'s current step: `decide()` at a decision point, else the held one.
    pub fn act(&mut self, env: &Env, decide: impl FnOnce() -> Action) -> Action {
        if self.due(env) {
            self.action = decide();
        }
        self.action
    }
}

/// The paper's "Rule based" row: plays the rule-based decision of the recorded vehicle at each
/// step. It reads the recorded future (the rules look 4–5 s ahead), so it is an oracle of the
/// labels, not a fair planner.
#[derive(Debug, Default, Clone)]
pub struct RuleBased;

impl Policy for RuleBased {
    fn name(&self) -> &str {
        "rule"
    }

    fn act(&mut self, env: &Env) -> Action {
        env.row().map(|r| env.scenario().labels.rule[r]).unwrap_or(Action::CRUISE)
    }
}

/// The "Logged driver" decisions: plays the human decision label of the recorded vehicle at
/// each step (what the driver did, read as one of the 20 meta-actions).
#[derive(Debug, Default, Clone)]
pub struct HumanDecisions;

impl Policy for HumanDecisions {
    fn name(&self) -> &str {
        "human"
    }

    fn act(&mut self, env: &Env) -> Action {
        env.row().map(|r| env.scenario().labels.human[r]).unwrap_or(Action::CRUISE)
    }
}

/// Parameters of the [`Follower`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FollowerConfig {
    /// Gap kept to the lead vehicle at standstill, m (centre to centre). Default 8.
    pub min_gap_m: f64,
    /// Time gap added to it per m/s of the ego's speed, s. Default 1.
    pub time_gap_s: f64,
    /// With the lane ahead free, match the traffic's speed (true) or accelerate (false).
    /// Default true.
    pub flow: bool,
    /// Steps each decision is held for, as the DDQN's are (`DdqnConfig::decision_period`).
    /// Default 5.
    pub decision_period: u32,
}

impl Default for FollowerConfig {
    fn default() -> Self {
        FollowerConfig { min_gap_m: 8.0, time_gap_s: 1.0, flow: true, decision_period: 5 }
    }
}

/// A car-follower on the ego state alone (the eight values the Q head sees beside the grid's
/// embedding, [`crate::grid::ego_state`]): keep a gap of `min_gap + v · time_gap` to the lead
/// vehicle (a linear law on the gap error and the closing speed, braking when the gap is below
/// 60 % of it or the time to collision below 2 s); with the lane ahead free, match the
/// traffic's speed; steer to the centre of the route command's lane. It reads nothing of the
/// recorded driver but the route command, so it is a fair planner, and a reference for what
/// the ego state alone permits (docs/design.md, "What the policy sees").
pub fn follower_decision(ego: &[f32; EGO_FEATURES], cfg: &FollowerConfig) -> Action {
    let r = read_ego_state(ego);
    let v = r.speed;
    let want = cfg.min_gap_m + v * cfg.time_gap_s;
    let long = match r.lead {
        Some((gap, closing)) if gap < 0.6 * want || (closing > 0.0 && gap / closing < 2.0) => {
            Longitudinal::Brake
        }
        lead => {
            let acc = match (lead, cfg.flow) {
                (None, true) => 0.5 * r.traffic_delta,
                (None, false) => 0.5,
                (Some((gap, closing)), _) => 0.3 * (gap - want) - 0.8 * closing,
            };
            // The nearest meta-action to that acceleration (m/s²).
            if acc > 0.5 {
                Longitudinal::Accelerate
            } else if acc < -0.5 {
                Longitudinal::Decelerate
            } else {
                Longitudinal::Cruise
            }
        }
    };
    // Lateral: towards the centre of the route's lane (route lanes − in-lane offset, in lanes).
    let err_m = (r.route_lanes - r.in_lane) * LANE_WIDTH_M;
    let lat = if err_m > 1.5 {
        Lateral::SoftRight
    } else if err_m < -1.5 {
        Lateral::SoftLeft
    } else {
        Lateral::SameLane
    };
    Action::new(lat, long)
}

/// [`follower_decision`] as a policy (`pmp evaluate --policy follower`), each decision held
/// for [`FollowerConfig::decision_period`] steps.
#[derive(Debug, Clone)]
pub struct Follower {
    cfg: FollowerConfig,
    hold: Hold,
}

impl Follower {
    /// A follower with `cfg`.
    pub fn new(cfg: FollowerConfig) -> Follower {
        let hold = Hold::new(cfg.decision_period);
        Follower { cfg, hold }
    }
}

impl Default for Follower {
    fn default() -> Self {
        Follower::new(FollowerConfig::default())
    }
}

impl Policy for Follower {
    fn name(&self) -> &str {
        "follower"
    }

    fn act(&mut self, env: &Env) -> Action {
        let cfg = &self.cfg;
        self.hold
            .act(env, || env.ego_state().map_or(Action::CRUISE, |ego| follower_decision(&ego, cfg)))
    }
}

/// Parameters of the reactive planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReactiveConfig {
    /// Desired time gap to the leader, s. Default 1.5.
    pub time_gap: f64,
    /// Standstill gap, m. Default 2.
    pub min_gap: f64,
    /// Time to collision below which it brakes, s. Default 2.5.
    pub brake_ttc: f64,
    /// Free-road desired speed, m/s. Default 25.
    pub desired_speed: f64,
    /// Speed advantage (m/s) an adjacent lane's leader must offer before a lane change.
    /// Default 2.
    pub change_advantage: f64,
    /// Heading gain: desired yaw (rad) per metre of lateral error to the target lane centre.
    /// Default 0.04.
    pub heading_gain: f64,
    /// Largest desired yaw, rad. Default 0.12.
    pub max_heading: f64,
}

impl Default for ReactiveConfig {
    fn default() -> Self {
        ReactiveConfig {
            time_gap: 1.5,
            min_gap: 2.0,
            brake_ttc: 2.5,
            desired_speed: 25.0,
            change_advantage: 2.0,
            heading_gain: 0.04,
            max_heading: 0.12,
        }
    }
}

/// A reactive planner: keeps a safe gap to the leader in its lane (IDM-like thresholds),
/// changes lanes only into gaps that are safe ahead and behind and offer a faster leader, and
/// steers to the target lane centre. It sees only the present frame.
#[derive(Debug, Clone, Default)]
pub struct Reactive {
    /// Parameters.
    pub cfg: ReactiveConfig,
    target_lane: Option<i32>,
    episode: Option<u32>,
}

impl Reactive {
    /// A planner with `cfg`.
    pub fn new(cfg: ReactiveConfig) -> Reactive {
        Reactive { cfg, target_lane: None, episode: None }
    }
}

/// Nearest vehicle ahead and behind in a lane: (gap ahead, leader speed, gap behind, follower
/// speed); gaps are bumper-free distances between reference points minus a car length.
#[derive(Debug, Clone, Copy)]
struct LaneView {
    gap_ahead: f64,
    speed_ahead: f64,
    gap_behind: f64,
    speed_behind: f64,
}

fn lane_view(env: &Env, lane: i32, ego: (f64, f64)) -> LaneView {
    let sc = env.scenario();
    let ds = &sc.ds;
    let mut view = LaneView {
        gap_ahead: f64::INFINITY,
        speed_ahead: f64::INFINITY,
        gap_behind: f64::INFINITY,
        speed_behind: 0.0,
    };
    let (Some(frame), Some(me)) = (env.frame(), env.episode()) else { return view };
    for o in ds.near(frame, ego.1 as f32, 80.0) {
        if o.track == me {
            continue;
        }
        let lane_o = (f64::from(o.x) / LANE_WIDTH_M).floor() as i32;
        if lane_o != lane {
            continue;
        }
        let t = &ds.tracks[o.track as usize];
        let row = o.row as usize;
        // Speed from the last recorded displacement (present information only).
        let speed = if row > t.offset as usize {
            let (dx, dy) = (o.x - ds.x[row - 1], o.y - ds.y[row - 1]);
            f64::from(dx.hypot(dy)) / DT
        } else {
            f64::from(ds.speed[row])
        };
        let dy = f64::from(o.y) - ego.1;
        if dy >= 0.0 {
            let gap = dy - f64::from(t.length);
            if gap < view.gap_ahead {
                view.gap_ahead = gap;
                view.speed_ahead = speed;
            }
        } else {
            let gap = -dy - 4.5;
            if gap < view.gap_behind {
                view.gap_behind = gap;
                view.speed_behind = speed;
            }
        }
    }
    view
}

impl Policy for Reactive {
    fn name(&self) -> &str {
        "reactive"
    }

    fn act(&mut self, env: &Env) -> Action {
        let (Some(ego), Some((v, yaw))) = (env.ego_position(), env.ego_kinematics()) else {
            return Action::CRUISE;
        };
        if self.episode != env.episode() {
            self.episode = env.episode();
            self.target_lane = None;
        }
        let c = &self.cfg;
        let lanes = (env.road_width() / LANE_WIDTH_M).round() as i32;
        let lane = ((ego.0 / LANE_WIDTH_M).floor() as i32).clamp(0, lanes - 1);
        let here = lane_view(env, lane, ego);
        let desired_gap = c.min_gap + v * c.time_gap;

        // Lane choice: only when the current lane is slow and a neighbour is safe and faster.
        if self.target_lane.is_none_or(|t| t == lane) && here.gap_ahead < 2.0 * desired_gap {
            let mut best: Option<(i32, f64)> = None;
            for cand in [lane - 1, lane + 1] {
                if cand < 0 || cand >= lanes {
                    continue;
                }
                let view = lane_view(env, cand, ego);
                let safe_ahead = view.gap_ahead > desired_gap;
                let safe_behind = view.gap_behind > c.min_gap + view.speed_behind * 1.0;
                let gain =
                    view.speed_ahead.min(c.desired_speed) - here.speed_ahead.min(c.desired_speed);
                if safe_ahead
                    && safe_behind
                    && gain > c.change_advantage
                    && best.is_none_or(|b| gain > b.1)
                {
                    best = Some((cand, gain));
                }
            }
            self.target_lane = Some(best.map_or(lane, |b| b.0));
        }
        let target = self.target_lane.unwrap_or(lane);

        let longitudinal = {
            let closing = v - here.speed_ahead;
            let ttc = if closing > 0.0 { here.gap_ahead / closing } else { f64::INFINITY };
            if here.gap_ahead < c.min_gap || ttc < c.brake_ttc {
                Longitudinal::Brake
            } else if here.gap_ahead < desired_gap || v > c.desired_speed + 1.0 {
                Longitudinal::Decelerate
            } else if here.gap_ahead > 1.5 * desired_gap && v < c.desired_speed {
                Longitudinal::Accelerate
            } else {
                Longitudinal::Cruise
            }
        };

        // Steer so that the yaw after the step is closest to the yaw that closes the lateral
        // error to the target lane centre.
        let centre = (f64::from(target) + 0.5) * LANE_WIDTH_M;
        let desired_yaw = (c.heading_gain * (centre - ego.0)).clamp(-c.max_heading, c.max_heading);
        let actions = &env.config().actions;
        let mut lateral = Lateral::SameLane;
        let mut best = f64::INFINITY;
        for l in Lateral::ALL {
            let (_, dphi) = actions.steer(Action::new(l, longitudinal), v, yaw);
            let err = (yaw + dphi - desired_yaw).abs();
            if err < best - 1e-12 {
                best = err;
                lateral = l;
            }
        }
        Action::new(lateral, longitudinal)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{EgoPose, ego_state};

    /// The follower's decision for an ego at the centre of lane 2 (of 6) at `speed`.
    fn decide(speed: f64, lead: Option<(f64, f64)>, traffic: Option<f64>, route: i32) -> Action {
        let pose = EgoPose {
            x: 2.5 * LANE_WIDTH_M,
            yaw: 0.0,
            speed,
            route_lanes: route,
            lead,
            traffic_speed: traffic,
        };
        follower_decision(&ego_state(&pose, LANE_WIDTH_M, 6.0 * LANE_WIDTH_M), &Default::default())
    }

    #[test]
    fn the_follower_keeps_its_gap_and_goes_with_the_traffic() {
        let long = |a: Action| a.longitudinal;
        // 20 m/s wants 8 + 20 = 28 m: 10 m while closing at 5 m/s is a brake.
        assert_eq!(long(decide(20.0, Some((10.0, 5.0)), None, 0)), Longitudinal::Brake);
        // At the gap it wants and not closing: cruise; well short of it: decelerate.
        assert_eq!(long(decide(15.0, Some((23.0, 0.0)), None, 0)), Longitudinal::Cruise);
        assert_eq!(long(decide(15.0, Some((17.0, 0.0)), None, 0)), Longitudinal::Decelerate);
        // Opening away from the leader: accelerate.
        assert_eq!(long(decide(10.0, Some((25.0, -3.0)), None, 0)), Longitudinal::Accelerate);
        // A free lane: the traffic's speed, within 1 m/s of it cruise.
        assert_eq!(long(decide(10.0, None, Some(14.0), 0)), Longitudinal::Accelerate);
        assert_eq!(long(decide(10.0, None, Some(6.0), 0)), Longitudinal::Decelerate);
        assert_eq!(long(decide(10.0, None, Some(10.5), 0)), Longitudinal::Cruise);
        assert_eq!(long(decide(10.0, None, None, 0)), Longitudinal::Cruise);
    }

    #[test]
    fn the_follower_steers_to_the_route_lane() {
        let lat = |a: Action| a.lateral;
        assert_eq!(lat(decide(10.0, None, None, 0)), Lateral::SameLane);
        assert_eq!(lat(decide(10.0, None, None, 1)), Lateral::SoftRight);
        assert_eq!(lat(decide(10.0, None, None, -1)), Lateral::SoftLeft);
    }
}
