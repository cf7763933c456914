//! The greedy DDQN policy of every evaluation.

use std::sync::{Arc, Mutex};

use pmp_common::action::Action;
use pmp_common::env::Env;
use pmp_common::grid::ContextGrid;
use pmp_common::policy::{BatchPolicy, Hold, OneLane};

use super::QNetwork;

/// The DDQN's greedy policy for one environment (`pmp render`, anything that drives one
/// episode): a [`GreedyBatch`] of one lane ([`GreedyBatch::into_policy`]).
pub type GreedyPolicy = OneLane<GreedyBatch>;

/// Greedy actions of a shared Q network on the environments' observations, each decision held
/// for the network's decision period (as it was trained), for several environments at once:
/// at each step the lanes at a decision point are encoded and scored in one network call (the
/// batched evaluations of the learner's phases, `pmp evaluate`, `pmp reproduce` and `pmp
/// pipeline`). Each lane holds its own decision; the decisions of a lane are those of the
/// same policy deciding for its environment alone, up to the network's float rounding in a
/// batch.
#[derive(Debug)]
pub struct GreedyBatch {
    net: Arc<Mutex<QNetwork>>,
    /// The other networks of an ensemble, each with whether it shares `net`'s head inputs.
    ensemble: Vec<(Arc<Mutex<QNetwork>>, bool)>,
    grids: Vec<ContextGrid>,
    holds: Vec<Hold>,
    comfort_margin: f32,
    road_guard: bool,
    due: Vec<usize>,
    q: Vec<f32>,
}

impl GreedyBatch {
    /// Greedy decisions of `net` for `lanes` environments, each held for `decision_period`
    /// steps.
    pub fn new(net: &Arc<Mutex<QNetwork>>, decision_period: u32, lanes: usize) -> GreedyBatch {
        GreedyBatch {
            net: Arc::clone(net),
            ensemble: Vec::new(),
            grids: (0..lanes).map(|_| ContextGrid::new()).collect(),
            holds: vec![Hold::new(decision_period); lanes],
            comfort_margin: 0.0,
            road_guard: false,
            due: Vec::with_capacity(lanes),
            q: Vec::new(),
        }
    }

    /// Greedy decisions of `net` for `lanes` environments as `cfg` trains and evaluates them:
    /// held for its `decision_period`, near ties broken by its `comfort_margin`, guarded by its
    /// `road_guard`.
    pub fn for_config(
        net: &Arc<Mutex<QNetwork>>,
        cfg: &super::DdqnConfig,
        lanes: usize,
    ) -> GreedyBatch {
        GreedyBatch::new(net, cfg.decision_period, lanes)
            .with_comfort_margin(cfg.comfort_margin)
            .with_road_guard(cfg.road_guard)
    }

    /// This batch (of one lane) deciding for one environment, as a policy named `ddqn`.
    pub fn into_policy(self) -> GreedyPolicy {
        OneLane::new(self, "ddqn")
    }

    /// Guards each decision against leaving the road ([`Env::road_guard`], held for the
    /// decision period), as [`super::DdqnConfig::road_guard`] trains them.
    pub fn with_road_guard(mut self, on: bool) -> GreedyBatch {
        self.road_guard = on;
        self
    }

    /// Decides on the mean Q values of this batch's network and `others` (an ensemble of
    /// independently trained runs on the same action space): each network scores the lanes
    /// due for a decision, and the greedy decision is taken on the mean of the scores. The
    /// members with this network's encoder (snapshots of one run) share one encoder pass.
    pub fn with_ensemble(mut self, others: &[Arc<Mutex<QNetwork>>]) -> GreedyBatch {
        let net = self.net.lock().unwrap_or_else(|p| p.into_inner());
        let shared = |other: &Arc<Mutex<QNetwork>>| {
            Arc::ptr_eq(&self.net, other)
                || net.same_state_as(&other.lock().unwrap_or_else(|p| p.into_inner()))
        };
        let ensemble = others.iter().map(|o| (Arc::clone(o), shared(o))).collect();
        drop(net);
        self.ensemble = ensemble;
        self
    }

    /// The Q values of the last decisions (one row of 20 per lane that was due).
    #[cfg(test)]
    pub(super) fn last_q_values(&self) -> &[f32] {
        &self.q
    }

    /// Breaks near ties toward comfort: see [`comfortable_greedy`]. 0 is the plain argmax.
    pub fn with_comfort_margin(mut self, margin: f32) -> GreedyBatch {
        self.comfort_margin = if margin.is_finite() { margin.max(0.0) } else { 0.0 };
        self
    }
}

impl BatchPolicy for GreedyBatch {
    fn act_lanes(&mut self, active: &[(usize, &Env)], actions: &mut Vec<Action>) {
        let n = Action::COUNT;
        self.due.clear();
        for (j, &(lane, env)) in active.iter().enumerate() {
            if let (Some(hold), Some(grid)) = (self.holds.get(lane), self.grids.get_mut(lane))
                && hold.due(env)
            {
                env.observe(grid);
                self.due.push(j);
            }
        }
        self.q.clear();
        self.q.resize(self.due.len() * n, f32::NAN);
        if !self.due.is_empty() {
            let grids = self.due.iter().map(|&j| &self.grids[active[j].0]);
            // A poisoned lock means another evaluation thread panicked; its network is intact.
            let mut net = self.net.lock().unwrap_or_else(|p| p.into_inner());
            let (state, mut q) = net.forward(grids);
            drop(net);
            for (other, shared) in &self.ensemble {
                let mut other = other.lock().unwrap_or_else(|p| p.into_inner());
                q += if *shared {
                    other.head_q(&state)
                } else {
                    other.forward(self.due.iter().map(|&j| &self.grids[active[j].0])).1
                };
            }
            if !self.ensemble.is_empty() {
                q /= (self.ensemble.len() + 1) as f64;
            }
            let len = self.q.len().min(q.numel());
            q.view([-1]).copy_data(&mut self.q[..len], len);
        }
        actions.clear();
        let mut next_due = self.due.iter().enumerate().peekable();
        for (j, &(lane, env)) in active.iter().enumerate() {
            let Some(hold) = self.holds.get_mut(lane) else {
                actions.push(Action::CRUISE);
                continue;
            };
            let row = match next_due.peek() {
                Some(&(r, &d)) if d == j => {
                    next_due.next();
                    Some(r)
                }
                _ => None,
            };
            let (margin, guard, period) = (self.comfort_margin, self.road_guard, hold.period());
            let prev = hold.previous(env);
            let q = &self.q;
            actions.push(hold.act(env, || {
                let values = row.map_or(&[][..], |r| &q[r * n..(r + 1) * n]);
                let a = comfortable_greedy(values, prev, margin);
                if guard { env.road_guard(a, period) } else { a }
            }));
        }
    }
}

/// The greedy decision of `q` (Q values by joint action index) after the decision `prev`, with
/// near ties broken toward comfort: when the best action would be a jerk after `prev`
/// ([`Action::is_jerk_after`]) and an action that is not one has a Q value within `margin` of
/// the best, the best of those is taken instead. Q values that close are within the network's
/// noise; a decision whose advantage is larger than `margin` (a hard brake that matters) is
/// taken as it is. `margin` 0, or no previous decision, is the plain argmax (the first of equal
/// values; non-finite values are never chosen, and none finite gives cruise).
pub fn comfortable_greedy(q: &[f32], prev: Option<Action>, margin: f32) -> Action {
    let best_of = |keep: &dyn Fn(Action) -> bool| {
        let mut best: Option<(Action, f32)> = None;
        for (i, &v) in q.iter().enumerate() {
            let Some(a) = Action::from_index(i) else { continue };
            if keep(a) && v.is_finite() && best.is_none_or(|(_, b)| v > b) {
                best = Some((a, v));
            }
        }
        best
    };
    let Some((top, top_q)) = best_of(&|_| true) else { return Action::CRUISE };
    match prev {
        Some(p) if margin > 0.0 && top.is_jerk_after(p) => {
            match best_of(&|a| !a.is_jerk_after(p)) {
                Some((smooth, q)) if q >= top_q - margin => smooth,
                _ => top,
            }
        }
        _ => top,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pmp_common::action::{Lateral, Longitudinal};

    fn q_with(values: &[(Action, f32)]) -> Vec<f32> {
        let mut q = vec![-10.0; Action::COUNT];
        for &(a, v) in values {
            q[a.index()] = v;
        }
        q
    }

    #[test]
    fn near_ties_go_to_the_decision_that_is_not_a_jerk() {
        let acc = Action { lateral: Lateral::SameLane, longitudinal: Longitudinal::Accelerate };
        let dec = Action { lateral: Lateral::SameLane, longitudinal: Longitudinal::Decelerate };
        let cruise = Action::CRUISE;
        let q = q_with(&[(dec, 1.0), (cruise, 0.9)]);
        // After accelerate, decelerate is a jerk and cruise is within the margin.
        assert_eq!(comfortable_greedy(&q, Some(acc), 0.25), cruise);
        // Outside the margin the better decision stands, jerk or not.
        assert_eq!(comfortable_greedy(&q, Some(acc), 0.05), dec);
        // Margin 0, no previous decision, or no jerk: the plain argmax.
        assert_eq!(comfortable_greedy(&q, Some(acc), 0.0), dec);
        assert_eq!(comfortable_greedy(&q, None, 0.25), dec);
        assert_eq!(comfortable_greedy(&q, Some(cruise), 0.25), dec);
    }

    #[test]
    fn the_margin_is_checked_and_old_checkpoints_decide_by_the_argmax() {
        use crate::ddqn::{DEFAULT_COMFORT_MARGIN, DdqnConfig};
        assert_eq!(DdqnConfig::default().comfort_margin, DEFAULT_COMFORT_MARGIN);
        for bad in [-0.1, f32::NAN, f32::INFINITY] {
            let cfg = DdqnConfig { comfort_margin: bad, ..DdqnConfig::default() };
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains("comfort_margin"), "{e}");
        }
        let mut json = serde_json::to_value(DdqnConfig::default()).unwrap();
        json.as_object_mut().unwrap().remove("comfort_margin");
        let back: DdqnConfig = serde_json::from_value(json).unwrap();
        assert_eq!(back.comfort_margin, 0.0);
    }

    #[test]
    fn lateral_jerks_count_and_bad_values_are_never_chosen() {
        let left = Action { lateral: Lateral::SoftLeft, longitudinal: Longitudinal::Cruise };
        let right = Action { lateral: Lateral::SoftRight, longitudinal: Longitudinal::Cruise };
        let q = q_with(&[(right, 2.0), (Action::CRUISE, 1.8)]);
        assert_eq!(comfortable_greedy(&q, Some(left), 0.5), Action::CRUISE);
        let mut q = q_with(&[(left, 1.0)]);
        q[right.index()] = f32::NAN;
        q[Action::CRUISE.index()] = f32::INFINITY;
        assert_eq!(comfortable_greedy(&q, None, 0.0), left);
        assert_eq!(comfortable_greedy(&[f32::NAN; 20], None, 0.0), Action::CRUISE);
    }
}
