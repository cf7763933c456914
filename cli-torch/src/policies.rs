//! The policies by name, as `pmp evaluate` (and the pipeline) run them: the rule-based
//! decisions, the reactive planner, the logged human decisions, the car-follower on the ego
//! state, the imitation network and the DDQN (greedy). Learned models are shared by the evaluation workers behind a mutex.

use std::path::Path;
use std::sync::{Arc, Mutex};

use anyhow::{Context, bail};
use pmp_common::action::Action;
use pmp_common::env::Env;
use pmp_common::grid::{ContextGrid, GridMode};
use pmp_common::policy::{Follower, HumanDecisions, Policy, Reactive, RuleBased};
use pmp_model::ddqn::{Ddqn, GreedyPolicy, QNetwork};
use pmp_model::imitation::ImitationModel;

/// Imitation actions on rebuilt observations.
pub struct SharedImitation {
    /// The shared network.
    pub net: Arc<Mutex<ImitationModel>>,
    /// Observation buffer.
    pub grid: ContextGrid,
}

impl Policy for SharedImitation {
    fn name(&self) -> &str {
        "imitation"
    }

    fn act(&mut self, env: &Env) -> Action {
        env.observe(&mut self.grid);
        match self.net.lock() {
            Ok(net) => net.act(&self.grid),
            Err(_) => Action::CRUISE,
        }
    }
}

/// A policy chosen by name, with its model loaded.
pub enum Named {
    /// `rule`.
    Rule,
    /// `reactive`.
    Reactive,
    /// `human`.
    Human,
    /// `follower`.
    Follower,
    /// `imitation` with its checkpoint's grid mode.
    Imitation(Arc<Mutex<ImitationModel>>, GridMode),
    /// `ddqn`: its network and how it decides.
    Ddqn(Arc<Mutex<QNetwork>>, Decide),
}

/// How a DDQN checkpoint's greedy policy decides (from its `DdqnConfig`, overridable per
/// evaluation).
#[derive(Debug, Clone, Copy)]
pub struct Decide {
    /// Environment steps a decision holds for.
    pub period: u32,
    /// Near ties broken toward comfort by this margin (0: the plain argmax).
    pub comfort_margin: f32,
    /// Whether each decision is guarded against leaving the road.
    pub road_guard: bool,
}

impl Named {
    /// Loads `name` (`rule|reactive|human|follower|imitation|ddqn`); learned policies need `checkpoint`.
    pub fn load(name: &str, checkpoint: Option<&Path>) -> anyhow::Result<Named> {
        let need = || checkpoint.with_context(|| format!("--policy {name} needs --checkpoint DIR"));
        Ok(match name {
            "rule" => Named::Rule,
            "reactive" => Named::Reactive,
            "human" => Named::Human,
            "follower" => Named::Follower,
            "imitation" => {
                let dir = need()?;
                let m = ImitationModel::load(dir)
                    .with_context(|| format!("loading imitation checkpoint {}", dir.display()))?;
                let mode = m.config().grid_mode;
                Named::Imitation(Arc::new(Mutex::new(m)), mode)
            }
            "ddqn" => {
                let dir = need()?;
                let d = Ddqn::load(dir)
                    .with_context(|| format!("loading DDQN checkpoint {}", dir.display()))?;
                let net = d.inference_network()?;
                let c = d.config();
                let decide = Decide {
                    period: c.decision_period,
                    comfort_margin: c.comfort_margin,
                    road_guard: c.road_guard,
                };
                Named::Ddqn(Arc::new(Mutex::new(net)), decide)
            }
            other => bail!(
                "unknown policy `{other}` (expected rule, reactive, human, follower, imitation or ddqn)"
            ),
        })
    }

    /// `self` with its DDQN comfort margin replaced by `margin` (other policies unchanged).
    pub fn with_comfort_margin(self, margin: Option<f32>) -> Named {
        match (self, margin) {
            (Named::Ddqn(m, d), Some(c)) => Named::Ddqn(m, Decide { comfort_margin: c, ..d }),
            (other, _) => other,
        }
    }

    /// `self` with its DDQN road guard switched to `on` (other policies unchanged).
    pub fn with_road_guard(self, on: Option<bool>) -> Named {
        match (self, on) {
            (Named::Ddqn(m, d), Some(g)) => Named::Ddqn(m, Decide { road_guard: g, ..d }),
            (other, _) => other,
        }
    }

    /// The grid mode the policy was trained on, if it has one.
    pub fn grid_mode(&self) -> Option<GridMode> {
        match self {
            Named::Imitation(_, m) => Some(*m),
            _ => None,
        }
    }

    /// The grid geometry the policy was trained with, if it has one.
    pub fn grid_geometry(&self) -> Option<pmp_common::grid::GridGeometry> {
        match self {
            Named::Imitation(m, _) => m.lock().ok().map(|m| m.config().grid),
            _ => None,
        }
    }

    /// A fresh per-worker policy.
    pub fn make(&self) -> Box<dyn Policy + Send> {
        match self {
            Named::Rule => Box::new(RuleBased),
            Named::Reactive => Box::new(Reactive::default()),
            Named::Human => Box::new(HumanDecisions),
            Named::Follower => Box::new(Follower::default()),
            Named::Imitation(m, _) => {
                Box::new(SharedImitation { net: Arc::clone(m), grid: ContextGrid::new() })
            }
            Named::Ddqn(m, d) => Box::new(
                GreedyPolicy::new(m, d.period)
                    .with_comfort_margin(d.comfort_margin)
                    .with_road_guard(d.road_guard),
            ),
        }
    }
}

/// A boxed policy as a [`Policy`].
pub struct Boxed(pub Box<dyn Policy + Send>);

impl Policy for Boxed {
    fn name(&self) -> &str {
        self.0.name()
    }

    fn act(&mut self, env: &Env) -> Action {
        self.0.act(env)
    }
}
