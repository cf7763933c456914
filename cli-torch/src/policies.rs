//! The policies by name, as `pmp evaluate` (and the pipeline) run them: the rule-based
//! decisions, the reactive planner, the logged human decisions, the car-follower on the ego
//! state, the imitation network and the DDQN (greedy). Learned models are shared by the evaluation workers behind a mutex.

use std::path::Path;
use std::sync::{Arc, Mutex};

use anyhow::{Context, bail};
use pmp_common::action::Action;
use pmp_common::env::Env;
use pmp_common::grid::{ContextGrid, GridMode};
use pmp_common::policy::{
    BatchPolicy, Follower, HumanDecisions, Lanes, OneLane, Policy, Reactive, RuleBased,
};
use pmp_model::ddqn::{Ddqn, GreedyBatch, QNetwork};
use pmp_model::imitation::ImitationModel;

/// Imitation actions on rebuilt observations, for every running lane of a batched evaluation
/// in one network call.
pub struct SharedImitation {
    /// The shared network.
    pub net: Arc<Mutex<ImitationModel>>,
    /// Observation buffers, one per running lane.
    pub grids: Vec<ContextGrid>,
}

impl SharedImitation {
    /// `net`'s actions for `lanes` environments.
    pub fn new(net: &Arc<Mutex<ImitationModel>>, lanes: usize) -> SharedImitation {
        SharedImitation {
            net: Arc::clone(net),
            grids: (0..lanes).map(|_| ContextGrid::new()).collect(),
        }
    }
}

impl BatchPolicy for SharedImitation {
    fn act_lanes(&mut self, active: &[(usize, &Env)], actions: &mut Vec<Action>) {
        if self.grids.len() < active.len() {
            self.grids.resize_with(active.len(), ContextGrid::new);
        }
        for (grid, &(_, env)) in self.grids.iter_mut().zip(active) {
            env.observe(grid);
        }
        let acted = match self.net.lock() {
            Ok(net) => net.act_batch(&self.grids[..active.len()]),
            Err(_) => Ok(Vec::new()),
        };
        actions.clear();
        match acted {
            Ok(a) if a.len() == active.len() => actions.extend(a),
            other => {
                if let Err(e) = other {
                    tracing::warn!(error = %e, "imitation model failed to act; cruising");
                }
                actions.resize(active.len(), Action::CRUISE);
            }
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
    /// `ddqn`: its network, how it decides, and the networks of an ensemble whose Q values
    /// are averaged with its own (none for one checkpoint).
    Ddqn(Arc<Mutex<QNetwork>>, Decide, Vec<Arc<Mutex<QNetwork>>>),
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
                let (net, c) = load_ddqn(need()?)?;
                let decide = Decide {
                    period: c.decision_period,
                    comfort_margin: c.comfort_margin,
                    road_guard: c.road_guard,
                };
                Named::Ddqn(net, decide, Vec::new())
            }
            other => bail!(
                "unknown policy `{other}` (expected rule, reactive, human, follower, imitation or ddqn)"
            ),
        })
    }

    /// `self` deciding on the mean Q values of its DDQN checkpoint and those of `dirs` (an
    /// ensemble of runs, `pmp evaluate --ensemble`). Each must decide as the first does
    /// (decision period); only a DDQN policy takes an ensemble.
    pub fn with_ensemble(self, dirs: &[std::path::PathBuf]) -> anyhow::Result<Named> {
        if dirs.is_empty() {
            return Ok(self);
        }
        let Named::Ddqn(net, decide, mut others) = self else {
            bail!("--ensemble needs --policy ddqn");
        };
        for dir in dirs {
            let (other, c) = load_ddqn(dir)?;
            if c.decision_period != decide.period {
                bail!(
                    "ensemble checkpoint {} decides every {} steps, the first every {}",
                    dir.display(),
                    c.decision_period,
                    decide.period
                );
            }
            others.push(other);
        }
        Ok(Named::Ddqn(net, decide, others))
    }

    /// `self` with its DDQN comfort margin replaced by `margin` (other policies unchanged).
    pub fn with_comfort_margin(self, margin: Option<f32>) -> Named {
        match (self, margin) {
            (Named::Ddqn(m, d, e), Some(c)) => Named::Ddqn(m, Decide { comfort_margin: c, ..d }, e),
            (other, _) => other,
        }
    }

    /// `self` with its DDQN road guard switched to `on` (other policies unchanged).
    pub fn with_road_guard(self, on: Option<bool>) -> Named {
        match (self, on) {
            (Named::Ddqn(m, d, e), Some(g)) => Named::Ddqn(m, Decide { road_guard: g, ..d }, e),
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

    /// A fresh policy for one environment.
    pub fn make(&self) -> Box<dyn Policy + Send> {
        match self {
            Named::Rule => Box::new(RuleBased),
            Named::Reactive => Box::new(Reactive::default()),
            Named::Human => Box::new(HumanDecisions),
            Named::Follower => Box::new(Follower::default()),
            Named::Imitation(..) => Box::new(OneLane::new(self.make_lanes(1), "imitation")),
            Named::Ddqn(..) => Box::new(OneLane::new(self.make_lanes(1), "ddqn")),
        }
    }

    /// A fresh policy for `lanes` environments stepped in lockstep (the batched evaluation):
    /// the learned ones run their network once per step for all of them.
    pub fn make_lanes(&self, lanes: usize) -> Box<dyn BatchPolicy + Send> {
        match self {
            Named::Imitation(m, _) => Box::new(SharedImitation::new(m, lanes)),
            Named::Ddqn(m, d, e) => Box::new(
                GreedyBatch::new(m, d.period, lanes)
                    .with_comfort_margin(d.comfort_margin)
                    .with_road_guard(d.road_guard)
                    .with_ensemble(e),
            ),
            other => Box::new(Lanes((0..lanes).map(|_| Boxed(other.make())).collect())),
        }
    }
}

/// The greedy network of the DDQN checkpoint in `dir`, shared, with its configuration.
fn load_ddqn(dir: &Path) -> anyhow::Result<(Arc<Mutex<QNetwork>>, pmp_model::ddqn::DdqnConfig)> {
    let d =
        Ddqn::load(dir).with_context(|| format!("loading DDQN checkpoint {}", dir.display()))?;
    let net = d.inference_network()?;
    Ok((Arc::new(Mutex::new(net)), d.config().clone()))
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
