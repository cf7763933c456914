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
}

impl GreedyPolicy {
    /// Greedy decisions of `net`, each held for `decision_period` steps.
    pub fn new(net: &Arc<Mutex<QNetwork>>, decision_period: u32) -> GreedyPolicy {
        GreedyPolicy {
            net: Arc::clone(net),
            grid: ContextGrid::new(),
            hold: Hold::new(decision_period),
        }
    }
}

impl Policy for GreedyPolicy {
    fn name(&self) -> &str {
        "ddqn"
    }

    fn act(&mut self, env: &Env) -> Action {
        let (net, grid) = (&self.net, &mut self.grid);
        self.hold.act(env, || {
            env.observe(grid);
            // A poisoned lock means another evaluation thread panicked; its network is intact.
            let mut net = net.lock().unwrap_or_else(|p| p.into_inner());
            let (_, q) = net.forward(std::iter::once(&*grid));
            let a = q.argmax(1, false).int64_value(&[0]);
            Action::from_index(a as usize).unwrap_or(Action::CRUISE)
        })
    }
}
