//! The greedy DDQN policy of every evaluation.

use std::sync::{Arc, Mutex};

use pmp_common::action::Action;
use pmp_common::env::Env;
use pmp_common::grid::ContextGrid;
use pmp_common::policy::{Hold, Policy};

use super::QNetwork;

/// Greedy actions of a shared Q network on the environment's observations, each decision held
/// for the network's decision period (as it was trained): the DDQN row of the learner's phase
/// evaluations, `pmp evaluate`, `pmp reproduce`, `pmp render` and `pmp pipeline`.
#[derive(Debug)]
pub struct GreedyPolicy {
    net: Arc<Mutex<QNetwork>>,
    grid: ContextGrid,
    hold: Hold,
    comfort_margin: f32,
    road_guard: bool,
}

impl GreedyPolicy {
    /// Greedy decisions of `net`, each held for `decision_period` steps.
    pub fn new(net: &Arc<Mutex<QNetwork>>, decision_period: u32) -> GreedyPolicy {
        GreedyPolicy {
            net: Arc::clone(net),
            grid: ContextGrid::new(),
            hold: Hold::new(decision_period),
            comfort_margin: 0.0,
            road_guard: false,
        }
    }

    /// Greedy decisions of `net` as `cfg` trains and evaluates them: held for its
    /// `decision_period`, near ties broken by its `comfort_margin`, guarded by its `road_guard`.
    pub fn for_config(net: &Arc<Mutex<QNetwork>>, cfg: &super::DdqnConfig) -> GreedyPolicy {
        GreedyPolicy::new(net, cfg.decision_period)
            .with_comfort_margin(cfg.comfort_margin)
            .with_road_guard(cfg.road_guard)
    }

    /// Guards each decision against leaving the road ([`Env::road_guard`], held for the
    /// decision period), as [`super::DdqnConfig::road_guard`] trains them.
    pub fn with_road_guard(mut self, on: bool) -> GreedyPolicy {
        self.road_guard = on;
        self
    }

    /// Breaks near ties toward comfort: see [`comfortable_greedy`]. 0 is the plain argmax.
    pub fn with_comfort_margin(mut self, margin: f32) -> GreedyPolicy {
        self.comfort_margin = if margin.is_finite() { margin.max(0.0) } else { 0.0 };
        self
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

impl Policy for GreedyPolicy {
    fn name(&self) -> &str {
        "ddqn"
    }

    fn act(&mut self, env: &Env) -> Action {
        let (net, grid, margin) = (&self.net, &mut self.grid, self.comfort_margin);
        let (guard, period) = (self.road_guard, self.hold.period());
        let prev = self.hold.previous(env);
        self.hold.act(env, || {
            env.observe(grid);
            // A poisoned lock means another evaluation thread panicked; its network is intact.
            let mut net = net.lock().unwrap_or_else(|p| p.into_inner());
            let (_, q) = net.forward(std::iter::once(&*grid));
            let mut values = [f32::NAN; Action::COUNT];
            let n = values.len().min(q.numel());
            q.view([-1]).copy_data(&mut values[..n], n);
            let a = comfortable_greedy(&values, prev, margin);
            if guard { env.road_guard(a, period) } else { a }
        })
    }
}
