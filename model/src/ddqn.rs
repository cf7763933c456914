//! Double DQN over the frozen state encoder.
//!
//! The Q network is the imitation network's encoder, frozen, followed by a head of three fully
//! connected layers giving the 20 joint actions' Q values (the paper, "Part 2: RL training").
//! Because the encoder is frozen and actors run it anyway to act, transitions carry the state
//! *embedding* (docs/design.md, "Networks and learning"): the learner trains only the head, on
//! batches of embeddings, and never touches a grid.
//!
//! The target is the standard double-Q target of van Hasselt et al. (2016): the online
//! network picks `a′ = argmax_a Q_online(s′, a)` and the target network values it,
//! `y = r + γ (1 − done) Q_target(s′, a′)`. Algorithm 3 of the paper prints the roles the other
//! way round (`Q_θ(s′, argmax Q_θ′(s′, ·))`); that is not Double DQN, and is not what this does.
//! With [`DdqnConfig::n_step`] = n > 1 (Ape-X style; the paper uses 1), `r` is the actor's
//! n-step return `Σ_{k<n} γ^k r_{t+k}`, `s′` is `s_{t+n}` and the bootstrap discount is `γⁿ`.
//! Rewards enter the target multiplied by [`DdqnConfig::reward_scale`].
//!
//! Parts:
//! - [`DdqnConfig`]: hyper-parameters, exploration (ε schedule and Ape-X spread), replay sizes.
//! - [`QHead`]: the three fully connected layers.
//! - [`QNetwork`]: encoder + head for inference, as an actor holds it; takes [`Weights`].
//! - [`Ddqn`]: the learner's online and target heads, the optimizer, [`Ddqn::update`],
//!   versioned [`Weights`] export and checkpoints ([`ModelKind::Ddqn`]).
//!
//! Variable names: the encoder lives under `encoder.*` (so an imitation checkpoint's encoder
//! loads as is), the head under `q.*` (`q.fc1`, `q.fc2`, `q.fc3`).

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, OptimizerConfig, VarStore};
use tch::{Device, Kind, Reduction, Tensor};

use crate::core::Item;
use pmp_common::action::Action;
use pmp_common::grid::{CHANNELS, COLS, ContextGrid, EGO_FEATURES, LEN, ROWS};

use crate::checkpoint::{self, DataFingerprint, Manifest, ModelKind};
use crate::encoder::{Encoder, EncoderConfig};
use crate::{Error, Result};

/// Number of joint actions (Q values per state).
pub const ACTIONS: i64 = Action::COUNT as i64;

/// Prefix of the encoder's variables.
pub const ENCODER_PREFIX: &str = "encoder";
/// Prefix of the Q head's variables.
pub const HEAD_PREFIX: &str = "q";

/// The ε-greedy exploration of the actors.
///
/// Actor `i` of `N` explores with `ε_i(t) = ε_i + (start − ε_i) · max(0, 1 − t / decay_steps)`
/// at `t` environment steps (all actors together): a linear warm-up from `start` to its final
/// value `ε_i`. With the Ape-X spread (Horgan et al. 2018) and `N > 1`, the final values are
/// `ε_i = base^(1 + α i / (N − 1))` (ε = 0.4, α = 7: from 0.4 down to 0.4⁸ ≈ 0.0007);
/// otherwise every actor ends at `end`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpsilonConfig {
    /// ε at step 0. Default 1.0 (uniformly random actions while the replay fills).
    pub start: f64,
    /// Final ε without the Ape-X spread (or with a single actor). Default 0.05.
    pub end: f64,
    /// Environment steps (all actors together) of the linear decay. Default 50 000.
    pub decay_steps: u64,
    /// Whether the final ε is spread over the actors Ape-X style. Default true.
    pub apex_spread: bool,
    /// Ape-X base ε. Default 0.4.
    pub apex_base: f64,
    /// Ape-X exponent α. Default 7.
    pub apex_alpha: f64,
}

impl Default for EpsilonConfig {
    fn default() -> Self {
        EpsilonConfig {
            start: 1.0,
            end: 0.05,
            decay_steps: 50_000,
            apex_spread: true,
            apex_base: 0.4,
            apex_alpha: 7.0,
        }
    }
}

impl EpsilonConfig {
    /// Final ε of actor `actor` out of `actors`.
    pub fn final_epsilon(&self, actor: usize, actors: usize) -> f64 {
        if self.apex_spread && actors > 1 {
            let i = actor.min(actors - 1) as f64;
            self.apex_base.powf(1.0 + self.apex_alpha * i / (actors - 1) as f64)
        } else {
            self.end
        }
    }

    /// ε of actor `actor` out of `actors` after `env_steps` environment steps.
    pub fn epsilon(&self, actor: usize, actors: usize, env_steps: u64) -> f64 {
        let fin = self.final_epsilon(actor, actors);
        let left = if self.decay_steps == 0 {
            0.0
        } else {
            (1.0 - env_steps as f64 / self.decay_steps as f64).max(0.0)
        };
        (fin + (self.start - fin) * left).clamp(0.0, 1.0)
    }

    fn validate(&self) -> Result<()> {
        for (what, v) in [
            ("epsilon.start", self.start),
            ("epsilon.end", self.end),
            ("epsilon.apex_base", self.apex_base),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::invalid(what, format!("must lie in [0, 1], got {v}")));
            }
        }
        if !(self.apex_alpha.is_finite() && self.apex_alpha >= 0.0) {
            return Err(Error::invalid(
                "epsilon.apex_alpha",
                format!("must be finite and ≥ 0, got {}", self.apex_alpha),
            ));
        }
        Ok(())
    }
}

fn one_step() -> u32 {
    1
}

/// Hyper-parameters of the Double DQN, its exploration and its replay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DdqnConfig {
    /// Discount γ. Default 0.99 (a horizon of about 100 steps, 10 s; the paper gives none).
    /// Algorithm 2's imitation term grows with a distance that a speed change keeps growing
    /// for the rest of the episode; a 2 s horizon (0.95) undervalues it (README, "Learning").
    pub gamma: f64,
    /// Adam learning rate. Default 1e-4.
    pub lr: f64,
    /// Transitions per update. Default 256.
    pub batch_size: usize,
    /// Updates between hard copies of the online head into the target head. Default 500.
    pub target_update_period: u64,
    /// δ of the Huber loss (quadratic below, linear above). Default 1.
    pub huber_delta: f64,
    /// Widths of the head's two hidden layers (embedding → h1 → h2 → 20). Default [128, 64].
    pub hidden: [i64; 2],
    /// Clip of the global L2 norm of the head's gradient; `None` disables. Default 10.
    pub grad_clip: Option<f64>,
    /// Decisions n of the n-step return an actor accumulates into each transition (Ape-X
    /// uses 3): `reward` is then the discounted sum over the n decisions' steps, `s′` is the
    /// state n decisions later, and the target bootstraps with `γ^(n · decision_period)`.
    /// Default 10, which carries an action's cost (a lane drift, a growing gap to the recorded
    /// vehicle) back to it within the horizon; the paper's target is n = 1.
    pub n_step: usize,
    /// Environment steps (0.1 s each) a decision holds for: the meta-action is chosen every
    /// `decision_period` steps and one transition spans one decision, so `n_step` counts
    /// decisions and the target bootstraps with `γ^(n · P)`. Default 1 (a decision every step,
    /// the paper; checkpoints without the field were trained so). 5 (with `n_step` 3) cut the
    /// greedy policy's jerk from 40–63 % to 6–11 % of steps at the same returns (README,
    /// "Learning"); it is not the default yet because a decision period of P sends P times
    /// fewer transitions per step, and the replay's samples-per-insert limit and the
    /// curriculum's episode budgets are set in transitions.
    #[serde(default = "one_step")]
    pub decision_period: u32,
    /// Factor on the environment's reward inside the target (Algorithm 2's rewards reach tens
    /// per step off the road; Q values of hundreds would take the linear part of the Huber loss
    /// a long time to reach). It scales Q values, not the optimal policy. Default 0.1.
    pub reward_scale: f64,
    /// ε-greedy exploration of the actors.
    pub epsilon: EpsilonConfig,
    /// Capacity of the replay table, transitions (FIFO eviction). Default 200 000.
    pub replay_capacity: usize,
    /// Transitions the replay must hold before the first update. Default 5 000.
    pub min_replay: usize,
    /// Updates per environment step once learning has started (all actors together). Default
    /// 0.25 (one batch of 256 per 4 steps: each transition is replayed about 64 times).
    pub updates_per_step: f64,
    /// Seed of the head's initial weights, the replay's sampling and the actors' exploration
    /// (and of a random encoder's weights). Default 0.
    pub seed: u64,
    /// Whether the Q head also takes the ego's own state ([`ContextGrid::ego`]: offset in its
    /// lane, position on the road, heading, speed, route command, lead-vehicle gap and closing
    /// speed; only what a vehicle observes, docs/design.md "What the policy sees") beside the
    /// grid's embedding. The paper's state is the grid alone, whose columns are whole lanes:
    /// it shows neither how far the ego sits from its lane's centre or the road's edge nor
    /// where it heads. Default true; false is the paper's state.
    pub ego_state: bool,
}

impl Default for DdqnConfig {
    fn default() -> Self {
        DdqnConfig {
            gamma: 0.99,
            lr: 1e-4,
            batch_size: 256,
            target_update_period: 500,
            huber_delta: 1.0,
            hidden: [128, 64],
            grad_clip: Some(10.0),
            n_step: 10,
            decision_period: 1,
            reward_scale: 0.1,
            epsilon: EpsilonConfig::default(),
            replay_capacity: 200_000,
            min_replay: 5_000,
            updates_per_step: 0.25,
            seed: 0,
            ego_state: true,
        }
    }
}

impl DdqnConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.gamma) {
            return Err(Error::invalid(
                "ddqn.gamma",
                format!("must lie in [0, 1], got {}", self.gamma),
            ));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::invalid("ddqn.lr", format!("must be positive, got {}", self.lr)));
        }
        if self.batch_size == 0 {
            return Err(Error::invalid("ddqn.batch_size", "must be at least 1"));
        }
        if self.target_update_period == 0 {
            return Err(Error::invalid("ddqn.target_update_period", "must be at least 1 update"));
        }
        if !(self.huber_delta.is_finite() && self.huber_delta > 0.0) {
            return Err(Error::invalid(
                "ddqn.huber_delta",
                format!("must be positive, got {}", self.huber_delta),
            ));
        }
        if self.hidden.iter().any(|&h| h < 1) {
            return Err(Error::invalid(
                "ddqn.hidden",
                format!("widths must be at least 1, got {:?}", self.hidden),
            ));
        }
        if let Some(c) = self.grad_clip
            && !(c.is_finite() && c > 0.0)
        {
            return Err(Error::invalid("ddqn.grad_clip", format!("must be positive, got {c}")));
        }
        if !(1..=1000).contains(&self.n_step) {
            return Err(Error::invalid(
                "ddqn.n_step",
                format!("must lie in 1..=1000, got {}", self.n_step),
            ));
        }
        if !(1..=100).contains(&self.decision_period) {
            return Err(Error::invalid(
                "ddqn.decision_period",
                format!("must lie in 1..=100 steps, got {}", self.decision_period),
            ));
        }
        if !(self.reward_scale.is_finite() && self.reward_scale > 0.0) {
            return Err(Error::invalid(
                "ddqn.reward_scale",
                format!("must be positive, got {}", self.reward_scale),
            ));
        }
        if self.replay_capacity == 0 {
            return Err(Error::invalid("ddqn.replay_capacity", "must be at least 1"));
        }
        if !(self.updates_per_step.is_finite() && self.updates_per_step > 0.0) {
            return Err(Error::invalid(
                "ddqn.updates_per_step",
                format!("must be positive, got {}", self.updates_per_step),
            ));
        }
        self.epsilon.validate()
    }
}

/// The Q head: three fully connected layers, ReLU between them, 20 linear outputs.
#[derive(Debug)]
pub struct QHead {
    fc1: nn::Linear,
    fc2: nn::Linear,
    fc3: nn::Linear,
}

impl QHead {
    /// Creates the head's variables under `p` (`fc1`, `fc2`, `fc3`) for embeddings of size
    /// `input`.
    pub fn new(p: &nn::Path, input: i64, hidden: [i64; 2]) -> QHead {
        QHead {
            fc1: nn::linear(p / "fc1", input, hidden[0], Default::default()),
            fc2: nn::linear(p / "fc2", hidden[0], hidden[1], Default::default()),
            fc3: nn::linear(p / "fc3", hidden[1], ACTIONS, Default::default()),
        }
    }
}

impl Module for QHead {
    /// `[N, embedding]` → `[N, 20]` Q values.
    fn forward(&self, xs: &Tensor) -> Tensor {
        xs.apply(&self.fc1).relu().apply(&self.fc2).relu().apply(&self.fc3)
    }
}

/// One tensor of a [`Weights`] blob.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NamedTensor {
    /// Variable name, e.g. `q.fc1.weight`.
    pub name: String,
    /// Shape.
    pub shape: Vec<i64>,
    /// Values, row-major.
    pub data: Vec<f32>,
}

/// A versioned set of weights as plain vectors, for shipping to actors (threads or, later,
/// gRPC peers). The version is the number of updates that produced them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Weights {
    /// Updates that produced these weights.
    pub version: u64,
    /// Tensors sorted by name.
    pub tensors: Vec<NamedTensor>,
}

impl Weights {
    /// Copies the variables of `vs` whose names start with one of `prefixes` (all when empty).
    pub fn of(vs: &VarStore, prefixes: &[&str], version: u64) -> Weights {
        let mut vars: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(n, _)| prefixes.is_empty() || prefixes.iter().any(|p| has_prefix(n, p)))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let tensors = vars
            .into_iter()
            .map(|(name, t)| {
                let t = t.detach().to_kind(Kind::Float).to_device(Device::Cpu).contiguous();
                let n = t.numel();
                let mut data = vec![0f32; n];
                t.copy_data(&mut data, n);
                NamedTensor { name, shape: t.size(), data }
            })
            .collect();
        Weights { version, tensors }
    }

    /// Copies every tensor of the blob into the variable of the same name of `vs`; each must
    /// exist there with the same shape (checked before anything is written). Variables of
    /// `vs` the blob does not name are left alone.
    pub fn apply_to(&self, vs: &VarStore) -> Result<()> {
        let vars = vs.variables();
        let mut pairs = Vec::with_capacity(self.tensors.len());
        for t in &self.tensors {
            let var = vars.get(&t.name).ok_or_else(|| {
                Error::invalid("weights", format!("tensor `{}` is not part of this model", t.name))
            })?;
            let numel: i64 = t.shape.iter().product();
            if var.size() != t.shape || usize::try_from(numel).ok() != Some(t.data.len()) {
                return Err(Error::invalid(
                    "weights",
                    format!(
                        "tensor `{}` has shape {:?} ({} values), the model expects {:?}",
                        t.name,
                        t.shape,
                        t.data.len(),
                        var.size()
                    ),
                ));
            }
            pairs.push((var.shallow_clone(), t));
        }
        tch::no_grad(|| {
            for (mut var, t) in pairs {
                let src = Tensor::from_slice(&t.data).view(t.shape.as_slice());
                var.copy_(&src);
            }
        });
        Ok(())
    }

    /// Number of values over all tensors.
    pub fn numel(&self) -> usize {
        self.tensors.iter().map(|t| t.data.len()).sum()
    }
}

fn has_prefix(name: &str, prefix: &str) -> bool {
    name.strip_prefix(prefix).is_some_and(|rest| rest.starts_with('.'))
}

/// Where a DDQN's frozen encoder came from (recorded in its checkpoint's manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum EncoderOrigin {
    /// Random weights from a seed (tests, ablations, no imitation checkpoint yet).
    Random {
        /// Seed of the weights.
        seed: u64,
    },
    /// The `encoder.*` tensors of an imitation checkpoint.
    Imitation {
        /// The checkpoint directory.
        path: PathBuf,
        /// Its training step.
        step: u64,
        /// The data it was trained on.
        data: Vec<DataFingerprint>,
    },
    /// Inherited from an earlier DDQN checkpoint (the origin of that one's encoder).
    Ddqn {
        /// The DDQN checkpoint directory.
        path: PathBuf,
        /// Where its encoder came from.
        from: Box<EncoderOrigin>,
    },
}

/// Fills the variables of `vs` under `prefix` reproducibly from `seed`: weights Kaiming
/// uniform for ReLU (bound √(6 / fan_in)), biases zero. Independent of libtorch's global
/// generator, so concurrent threads cannot perturb it.
fn seeded_init(vs: &VarStore, prefix: &str, seed: u64, last_layer_gain: Option<(&str, f64)>) {
    let mut vars: Vec<(String, Tensor)> =
        vs.variables().into_iter().filter(|(n, _)| has_prefix(n, prefix)).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    tch::no_grad(|| {
        for (name, mut var) in vars {
            let shape = var.size();
            let numel: i64 = shape.iter().product();
            let values: Vec<f32> = if name.ends_with(".bias") || shape.len() < 2 {
                vec![0.0; numel as usize]
            } else {
                let fan_in = (numel / shape[0]).max(1) as f64;
                let mut bound = (6.0 / fan_in).sqrt();
                if let Some((layer, gain)) = last_layer_gain
                    && name.contains(layer)
                {
                    bound *= gain;
                }
                (0..numel).map(|_| rng.random_range(-bound..bound) as f32).collect()
            };
            var.copy_(&Tensor::from_slice(&values).view(shape.as_slice()));
        }
    });
}

fn freeze_prefix(vs: &VarStore, prefix: &str) {
    for (name, var) in vs.variables() {
        if has_prefix(&name, prefix) {
            let _ = var.set_requires_grad(false);
        }
    }
}

/// Copies grids into `buf` and views them as a `[N, 60, 13, 3]` tensor.
fn grids_tensor<'a>(
    grids: impl ExactSizeIterator<Item = &'a ContextGrid>,
    buf: &mut Vec<f32>,
) -> Tensor {
    let n = grids.len();
    buf.clear();
    buf.reserve(n * LEN);
    for g in grids {
        buf.extend_from_slice(g.values());
    }
    Tensor::from_slice(buf).view([n as i64, CHANNELS as i64, ROWS as i64, COLS as i64])
}

/// `[N, EGO_FEATURES]`: the ego states of `grids`.
fn ego_tensor(grids: &[&ContextGrid]) -> Tensor {
    let flat: Vec<f32> = grids.iter().flat_map(|g| g.ego()).collect();
    Tensor::from_slice(&flat).view([grids.len() as i64, EGO_FEATURES as i64])
}

/// Width of the Q head's input: the encoder's embedding, and the ego state with `ego_state`.
pub fn state_dim(encoder: &EncoderConfig, ego_state: bool) -> i64 {
    encoder.embedding + if ego_state { EGO_FEATURES as i64 } else { 0 }
}

/// The Q head's input `[N, state_dim]` for `grids` (no gradient): their embeddings, and with
/// `ego_state` their ego states beside them.
fn state_of<'a>(
    encoder: &Encoder,
    grids: impl ExactSizeIterator<Item = &'a ContextGrid>,
    buf: &mut Vec<f32>,
    ego_state: bool,
) -> Tensor {
    let grids: Vec<&ContextGrid> = grids.collect();
    let x = grids_tensor(grids.iter().copied(), buf);
    tch::no_grad(|| {
        let e = encoder.forward(&x);
        if ego_state { Tensor::cat(&[e, ego_tensor(&grids)], 1) } else { e }
    })
}

/// Encoder + Q head for inference (an actor's copy of the network). Its variables are named
/// as the learner's, so [`Weights`] from [`Ddqn::weights`] apply directly.
#[derive(Debug)]
pub struct QNetwork {
    vs: VarStore,
    encoder: Encoder,
    head: QHead,
    ego_state: bool,
    version: u64,
    input: Vec<f32>,
}

impl QNetwork {
    /// A network of the given architecture with libtorch's default initial weights (apply
    /// [`Weights`] before use); `ego_state` as [`DdqnConfig::ego_state`].
    pub fn new(encoder: &EncoderConfig, hidden: [i64; 2], ego_state: bool) -> QNetwork {
        let vs = VarStore::new(Device::Cpu);
        let enc = Encoder::new(&(vs.root() / ENCODER_PREFIX), encoder);
        let head = QHead::new(&(vs.root() / HEAD_PREFIX), state_dim(encoder, ego_state), hidden);
        for (_, v) in vs.variables() {
            let _ = v.set_requires_grad(false);
        }
        QNetwork { vs, encoder: enc, head, ego_state, version: 0, input: Vec::new() }
    }

    /// A network loaded with `weights` (which must cover every variable: encoder and head).
    pub fn from_weights(
        encoder: &EncoderConfig,
        hidden: [i64; 2],
        ego_state: bool,
        weights: &Weights,
    ) -> Result<QNetwork> {
        let mut net = QNetwork::new(encoder, hidden, ego_state);
        let vars = net.vs.variables();
        if let Some(missing) = vars.keys().find(|k| !weights.tensors.iter().any(|t| &t.name == *k))
        {
            return Err(Error::invalid("weights", format!("tensor `{missing}` is missing")));
        }
        net.apply(weights)?;
        Ok(net)
    }

    /// Loads `weights` (all tensors or only the head's) and takes their version.
    pub fn apply(&mut self, weights: &Weights) -> Result<()> {
        weights.apply_to(&self.vs)?;
        self.version = weights.version;
        Ok(())
    }

    /// Version of the weights last applied.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Whether the head takes the ego state beside the embedding.
    pub fn ego_state(&self) -> bool {
        self.ego_state
    }

    /// Width of the head's input (the state a transition carries): the embedding, and the
    /// ego state with [`QNetwork::ego_state`].
    pub fn embedding_dim(&self) -> usize {
        state_dim(&self.encoder.cfg, self.ego_state) as usize
    }

    /// Head inputs `[N, E]` and Q values `[N, 20]` of `grids` (no gradient).
    pub fn forward<'a>(
        &mut self,
        grids: impl ExactSizeIterator<Item = &'a ContextGrid>,
    ) -> (Tensor, Tensor) {
        let e = state_of(&self.encoder, grids, &mut self.input, self.ego_state);
        let q = tch::no_grad(|| self.head.forward(&e));
        (e, q)
    }

    /// Encodes `grids` and picks the greedy action of each: `embeddings` receives `N × E`
    /// head inputs (row-major), `greedy` the `N` joint action indices.
    pub fn embed_and_act<'a>(
        &mut self,
        grids: impl ExactSizeIterator<Item = &'a ContextGrid>,
        embeddings: &mut Vec<f32>,
        greedy: &mut Vec<i64>,
    ) {
        let (e, q) = self.forward(grids);
        let a = q.argmax(1, false);
        embeddings.resize(e.numel(), 0.0);
        e.copy_data(embeddings, e.numel());
        greedy.resize(a.numel(), 0);
        a.copy_data(greedy, a.numel());
    }
}

/// A batch of transitions as flat buffers, ready for [`Ddqn::update`].
#[derive(Debug, Clone, Default)]
pub struct Batch {
    dim: usize,
    /// `len × dim` embeddings of `s`.
    pub embeddings: Vec<f32>,
    /// Joint action indices.
    pub actions: Vec<i64>,
    /// Rewards (as the environment gave them; [`DdqnConfig::reward_scale`] applies in the
    /// target).
    pub rewards: Vec<f32>,
    /// `len × dim` embeddings of `s′`.
    pub next_embeddings: Vec<f32>,
    /// 1.0 where the episode ended, else 0.0.
    pub dones: Vec<f32>,
}

impl Batch {
    /// An empty batch of `dim`-sized embeddings.
    pub fn new(dim: usize) -> Batch {
        Batch { dim, ..Default::default() }
    }

    /// Size of the embeddings.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Empties the batch, keeping its buffers.
    pub fn clear(&mut self) {
        self.embeddings.clear();
        self.actions.clear();
        self.rewards.clear();
        self.next_embeddings.clear();
        self.dones.clear();
    }

    /// Appends one transition given by parts; checks sizes, the action and finiteness.
    pub fn push_parts(
        &mut self,
        s: &[f32],
        action: u8,
        reward: f32,
        s_next: &[f32],
        done: bool,
    ) -> Result<()> {
        if s.len() != self.dim || s_next.len() != self.dim {
            return Err(Error::invalid(
                "transition",
                format!(
                    "embeddings of {} and {} values, the model takes {}",
                    s.len(),
                    s_next.len(),
                    self.dim
                ),
            ));
        }
        if i64::from(action) >= ACTIONS {
            return Err(Error::invalid(
                "transition",
                format!("action {action} is not in 0..{ACTIONS}"),
            ));
        }
        if !reward.is_finite() {
            return Err(Error::invalid("transition", format!("reward {reward} is not finite")));
        }
        self.embeddings.extend_from_slice(s);
        self.actions.push(i64::from(action));
        self.rewards.push(reward);
        self.next_embeddings.extend_from_slice(s_next);
        self.dones.push(if done { 1.0 } else { 0.0 });
        Ok(())
    }

    /// Appends a replay item.
    pub fn push(&mut self, item: &Item) -> Result<()> {
        self.push_parts(&item.embedding, item.action, item.reward, &item.next_embedding, item.done)
    }

    fn tensors(&self) -> (Tensor, Tensor, Tensor, Tensor, Tensor) {
        let n = self.len() as i64;
        let d = self.dim as i64;
        (
            Tensor::from_slice(&self.embeddings).view([n, d]),
            Tensor::from_slice(&self.actions),
            Tensor::from_slice(&self.rewards),
            Tensor::from_slice(&self.next_embeddings).view([n, d]),
            Tensor::from_slice(&self.dones),
        )
    }
}

/// What one update measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct UpdateStats {
    /// Huber loss of the batch.
    pub loss: f64,
    /// Mean `Q_online(s, a)` over the batch (before the step).
    pub mean_q: f64,
    /// Whether the target head was synchronised after this update.
    pub target_synced: bool,
}

/// The learner's Double DQN: frozen encoder, online and target heads, Adam.
pub struct Ddqn {
    cfg: DdqnConfig,
    encoder_cfg: EncoderConfig,
    origin: EncoderOrigin,
    /// `encoder.*` (frozen) and the online head `q.*`.
    vs: VarStore,
    encoder: Encoder,
    online: QHead,
    target_vs: VarStore,
    target: QHead,
    /// (target, online) tensors of the same name, for the hard sync.
    sync_pairs: Vec<(Tensor, Tensor)>,
    opt: nn::Optimizer,
    updates: u64,
    input: Vec<f32>,
}

impl std::fmt::Debug for Ddqn {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ddqn")
            .field("cfg", &self.cfg)
            .field("encoder_cfg", &self.encoder_cfg)
            .field("origin", &self.origin)
            .field("updates", &self.updates)
            .finish_non_exhaustive()
    }
}

impl Ddqn {
    /// A DDQN with a random encoder (weights from `encoder_seed`) and a fresh head.
    pub fn new(cfg: &DdqnConfig, encoder: &EncoderConfig, encoder_seed: u64) -> Result<Ddqn> {
        let d = Ddqn::build(cfg, encoder, EncoderOrigin::Random { seed: encoder_seed })?;
        seeded_init(&d.vs, ENCODER_PREFIX, encoder_seed, None);
        Ok(d)
    }

    /// A DDQN whose frozen encoder is the `encoder.*` tensors of imitation checkpoint `dir`.
    /// The encoder's architecture comes from the manifest's `config.encoder` when present,
    /// else `fallback`.
    pub fn with_imitation_encoder(
        cfg: &DdqnConfig,
        dir: &Path,
        fallback: &EncoderConfig,
    ) -> Result<Ddqn> {
        let manifest = checkpoint::load_manifest(dir)?;
        let enc_cfg = encoder_config_of(&manifest, dir)?.unwrap_or_else(|| fallback.clone());
        // Load into a store holding only the encoder (what `load_partial` checks), then copy.
        let mut enc_vs = VarStore::new(Device::Cpu);
        let _enc = Encoder::new(&(enc_vs.root() / ENCODER_PREFIX), &enc_cfg);
        let manifest = checkpoint::load_partial(dir, ModelKind::Imitation, &mut enc_vs)?;
        let origin = EncoderOrigin::Imitation {
            path: dir.to_path_buf(),
            step: manifest.step,
            data: manifest.data,
        };
        let d = Ddqn::build(cfg, &enc_cfg, origin)?;
        Weights::of(&enc_vs, &[ENCODER_PREFIX], 0).apply_to(&d.vs)?;
        tracing::info!(checkpoint = %dir.display(), step = manifest.step, "DDQN encoder loaded from imitation checkpoint");
        Ok(d)
    }

    fn build(cfg: &DdqnConfig, encoder_cfg: &EncoderConfig, origin: EncoderOrigin) -> Result<Ddqn> {
        cfg.validate()?;
        if encoder_cfg.embedding < 1 || encoder_cfg.time_out() < 1 {
            return Err(Error::invalid(
                "encoder",
                format!("configuration gives no output: {encoder_cfg:?}"),
            ));
        }
        let vs = VarStore::new(Device::Cpu);
        let encoder = Encoder::new(&(vs.root() / ENCODER_PREFIX), encoder_cfg);
        freeze_prefix(&vs, ENCODER_PREFIX);
        let input = state_dim(encoder_cfg, cfg.ego_state);
        let online = QHead::new(&(vs.root() / HEAD_PREFIX), input, cfg.hidden);
        // Small last layer: initial Q values near 0 rather than dominated by random features.
        seeded_init(&vs, HEAD_PREFIX, cfg.seed ^ 0x5EED_0F_4EAD, Some(("fc3", 0.1)));
        let target_vs = VarStore::new(Device::Cpu);
        let target = QHead::new(&(target_vs.root() / HEAD_PREFIX), input, cfg.hidden);
        for (_, v) in target_vs.variables() {
            let _ = v.set_requires_grad(false);
        }
        let online_vars = vs.variables();
        let mut sync_pairs = Vec::new();
        let mut tv: Vec<(String, Tensor)> = target_vs.variables().into_iter().collect();
        tv.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, t) in tv {
            let o = online_vars.get(&name).ok_or_else(|| {
                Error::invalid("ddqn", format!("target tensor `{name}` has no online twin"))
            })?;
            sync_pairs.push((t, o.shallow_clone()));
        }
        // The encoder's tensors do not require gradients: they never get one, and Adam skips
        // parameters without a gradient, so only the head is trained.
        let opt = nn::Adam::default().build(&vs, cfg.lr)?;
        let mut d = Ddqn {
            cfg: cfg.clone(),
            encoder_cfg: encoder_cfg.clone(),
            origin,
            vs,
            encoder,
            online,
            target_vs,
            target,
            sync_pairs,
            opt,
            updates: 0,
            input: Vec::new(),
        };
        d.sync_target();
        Ok(d)
    }

    /// The configuration.
    pub fn config(&self) -> &DdqnConfig {
        &self.cfg
    }

    /// The encoder's configuration.
    pub fn encoder_config(&self) -> &EncoderConfig {
        &self.encoder_cfg
    }

    /// Where the encoder came from.
    pub fn encoder_origin(&self) -> &EncoderOrigin {
        &self.origin
    }

    /// Width of the head's input (the state a transition carries): the embedding, and the
    /// ego state with [`DdqnConfig::ego_state`].
    pub fn embedding_dim(&self) -> usize {
        state_dim(&self.encoder_cfg, self.cfg.ego_state) as usize
    }

    /// Updates done so far: the weights version.
    pub fn version(&self) -> u64 {
        self.updates
    }

    /// The variables: `encoder.*` (frozen) and the online head `q.*`.
    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// Copies the online head into the target head.
    pub fn sync_target(&mut self) {
        tch::no_grad(|| {
            for (t, o) in &mut self.sync_pairs {
                t.copy_(o);
            }
        });
    }

    /// The double-Q targets `y = reward_scale · r + γⁿ (1 − done) Q_target(s′, argmax_a
    /// Q_online(s′, a))` of `batch` (n = [`DdqnConfig::n_step`]), `[N]`, without gradient.
    pub fn targets(&self, batch: &Batch) -> Result<Tensor> {
        self.check_batch(batch)?;
        let (_, _, r, s2, done) = batch.tensors();
        Ok(self.targets_of(&r, &s2, &done))
    }

    fn targets_of(&self, r: &Tensor, s2: &Tensor, done: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let a_star = self.online.forward(s2).argmax(1, true);
            let q_next = self.target.forward(s2).gather(1, &a_star, false).squeeze_dim(1);
            r * self.cfg.reward_scale + q_next * (1.0 - done) * self.bootstrap_discount()
        })
    }

    /// The discount of the bootstrap term, `γ^(n_step · decision_period)`.
    pub fn bootstrap_discount(&self) -> f64 {
        let steps = self.cfg.n_step.saturating_mul(self.cfg.decision_period as usize);
        self.cfg.gamma.powi(steps.min(i32::MAX as usize) as i32)
    }

    fn check_batch(&self, batch: &Batch) -> Result<()> {
        if batch.is_empty() {
            return Err(Error::invalid("batch", "is empty"));
        }
        if batch.dim() != self.embedding_dim() {
            return Err(Error::invalid(
                "batch",
                format!(
                    "embeddings of {} values, the model takes {}",
                    batch.dim(),
                    self.embedding_dim()
                ),
            ));
        }
        Ok(())
    }

    /// One gradient step of the online head on `batch`: Huber loss between `Q_online(s, a)`
    /// and the double-Q target, gradient norm clip, Adam; the target head is synchronised every
    /// [`DdqnConfig::target_update_period`] updates.
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateStats> {
        self.update_weighted(batch, None).map(|(stats, _)| stats)
    }

    /// [`update`](Self::update) with importance-sampling weights (prioritized replay): the
    /// loss is the weighted mean of the per-item Huber losses (`weights` of `None` weighs
    /// all equally, which is the plain update). Returns the stats and each item's absolute TD
    /// error `|y − Q(s, a)|`, the new priorities.
    pub fn update_weighted(
        &mut self,
        batch: &Batch,
        weights: Option<&[f32]>,
    ) -> Result<(UpdateStats, Vec<f32>)> {
        self.check_batch(batch)?;
        if let Some(w) = weights
            && w.len() != batch.len()
        {
            return Err(Error::invalid(
                "importance weights",
                format!("{} weights for {} transitions", w.len(), batch.len()),
            ));
        }
        let (s, a, r, s2, done) = batch.tensors();
        let y = self.targets_of(&r, &s2, &done);
        let q = self.online.forward(&s).gather(1, &a.unsqueeze(1), false).squeeze_dim(1);
        let per_item = q.f_huber_loss(&y, Reduction::None, self.cfg.huber_delta)?;
        let loss = match weights {
            Some(w) => (per_item * Tensor::from_slice(w)).mean(Kind::Float),
            None => per_item.mean(Kind::Float),
        };
        self.opt.zero_grad();
        loss.backward();
        if let Some(c) = self.cfg.grad_clip {
            self.opt.clip_grad_norm(c);
        }
        self.opt.step();
        self.updates += 1;
        let target_synced = self.updates.is_multiple_of(self.cfg.target_update_period);
        if target_synced {
            self.sync_target();
        }
        let loss_v = loss.double_value(&[]);
        if !loss_v.is_finite() {
            return Err(Error::invalid(
                "ddqn update",
                format!("loss became {loss_v} at update {}", self.updates),
            ));
        }
        let td = (q.detach() - y).abs();
        let n = td.numel();
        let mut td_abs = vec![0f32; n];
        td.to_kind(Kind::Float).copy_data(&mut td_abs, n);
        let stats = UpdateStats {
            loss: loss_v,
            mean_q: q.detach().mean(Kind::Float).double_value(&[]),
            target_synced,
        };
        Ok((stats, td_abs))
    }

    /// Online Q values `[N, 20]` of embeddings `[N, E]` (no gradient).
    pub fn q_values(&self, embeddings: &Tensor) -> Tensor {
        tch::no_grad(|| self.online.forward(embeddings))
    }

    /// Target Q values `[N, 20]` of embeddings `[N, E]`.
    pub fn target_q_values(&self, embeddings: &Tensor) -> Tensor {
        tch::no_grad(|| self.target.forward(embeddings))
    }

    /// Head inputs `[N, E]` of grids: the frozen encoder's embeddings (and the ego states
    /// with [`DdqnConfig::ego_state`]), no gradient.
    pub fn embed<'a>(&mut self, grids: impl ExactSizeIterator<Item = &'a ContextGrid>) -> Tensor {
        state_of(&self.encoder, grids, &mut self.input, self.cfg.ego_state)
    }

    /// Greedy actions of embeddings `[N, E]`.
    pub fn act_greedy(&self, embeddings: &Tensor) -> Vec<Action> {
        let a = self.q_values(embeddings).argmax(1, false);
        let n = a.numel();
        let mut idx = vec![0i64; n];
        a.copy_data(&mut idx, n);
        idx.into_iter().map(|i| Action::from_index(i as usize).unwrap_or(Action::CRUISE)).collect()
    }

    /// Greedy actions of grids (encoder, then the online head).
    pub fn act_greedy_grids<'a>(
        &mut self,
        grids: impl ExactSizeIterator<Item = &'a ContextGrid>,
    ) -> Vec<Action> {
        let e = self.embed(grids);
        self.act_greedy(&e)
    }

    /// The online head's weights (`q.*`) at the current version: what actors need after
    /// their first, full copy.
    pub fn head_weights(&self) -> Weights {
        Weights::of(&self.vs, &[HEAD_PREFIX], self.updates)
    }

    /// The target head's weights (`q.*`).
    pub fn target_weights(&self) -> Weights {
        Weights::of(&self.target_vs, &[], self.updates)
    }

    /// Every weight of the Q network (`encoder.*` and `q.*`) at the current version.
    pub fn weights(&self) -> Weights {
        Weights::of(&self.vs, &[], self.updates)
    }

    /// Replaces the online weights (all or only the head's) and synchronises the target;
    /// the version becomes the blob's.
    pub fn import_weights(&mut self, w: &Weights) -> Result<()> {
        w.apply_to(&self.vs)?;
        self.updates = w.version;
        self.sync_target();
        Ok(())
    }

    /// An inference copy of the current Q network (as an actor would hold it).
    pub fn inference_network(&self) -> Result<QNetwork> {
        QNetwork::from_weights(
            &self.encoder_cfg,
            self.cfg.hidden,
            self.cfg.ego_state,
            &self.weights(),
        )
    }

    /// The manifest's `config`: DDQN and encoder configurations, the encoder's origin.
    pub fn manifest_config(&self) -> serde_json::Value {
        serde_json::json!({
            "ddqn": self.cfg,
            "encoder": self.encoder_cfg,
            "encoder_origin": self.origin,
            "embedding": self.encoder_cfg.embedding,
            "actions": ACTIONS,
            "target": "double_q_online_argmax_target_value",
        })
    }

    /// Writes checkpoint `dir` ([`ModelKind::Ddqn`], step = version) with the encoder and the
    /// online head (the target head equals the online head after a load; the optimizer state
    /// is not kept).
    pub fn save(
        &self,
        dir: &Path,
        data: Vec<DataFingerprint>,
        metrics: serde_json::Value,
    ) -> Result<PathBuf> {
        let mut manifest = Manifest::new(ModelKind::Ddqn, self.updates, self.manifest_config());
        manifest.data = data;
        manifest.metrics = metrics;
        let path = checkpoint::save(dir, manifest, &self.vs)?;
        tracing::info!(checkpoint = %path.display(), version = self.updates, "DDQN checkpoint written");
        Ok(path)
    }

    /// Reads DDQN checkpoint `dir`: configuration from its manifest, weights, version = step.
    pub fn load(dir: &Path) -> Result<Ddqn> {
        let manifest = checkpoint::load_manifest(dir)?;
        let mut ddqn = manifest.config.get("ddqn").cloned().unwrap_or_default();
        // Checkpoints written before the ego state existed hold grid-only heads.
        if let Some(o) = ddqn.as_object_mut() {
            o.entry("ego_state").or_insert(serde_json::Value::Bool(false));
        }
        let cfg: DdqnConfig = serde_json::from_value(ddqn)
            .map_err(|e| Error::checkpoint(dir, format!("config.ddqn: {e}")))?;
        let enc_cfg = encoder_config_of(&manifest, dir)?
            .ok_or_else(|| Error::checkpoint(dir, "manifest has no config.encoder"))?;
        let inner: EncoderOrigin = manifest
            .config
            .get("encoder_origin")
            .cloned()
            .map(serde_json::from_value)
            .transpose()
            .map_err(|e| Error::checkpoint(dir, format!("config.encoder_origin: {e}")))?
            .unwrap_or(EncoderOrigin::Random { seed: 0 });
        let origin = EncoderOrigin::Ddqn { path: dir.to_path_buf(), from: Box::new(inner) };
        let mut d = Ddqn::build(&cfg, &enc_cfg, origin)?;
        let m = checkpoint::load(dir, ModelKind::Ddqn, &mut d.vs)?;
        d.updates = m.step;
        d.sync_target();
        Ok(d)
    }
}

fn encoder_config_of(manifest: &Manifest, dir: &Path) -> Result<Option<EncoderConfig>> {
    manifest
        .config
        .get("encoder")
        .cloned()
        .map(serde_json::from_value::<EncoderConfig>)
        .transpose()
        .map_err(|e| Error::checkpoint(dir, format!("config.encoder: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_encoder() -> EncoderConfig {
        EncoderConfig {
            conv1_channels: 2,
            conv2_channels: 2,
            embedding: 2,
            ..EncoderConfig::default()
        }
    }

    fn tiny_cfg() -> DdqnConfig {
        DdqnConfig {
            hidden: [2, 2],
            gamma: 0.9,
            reward_scale: 1.0,
            target_update_period: 3,
            n_step: 1,
            decision_period: 1,
            ego_state: false,
            ..DdqnConfig::default()
        }
    }

    /// Sets a head (under `q.`) to `Q(s) = W s + b` for non-negative `s`: identity hidden
    /// layers (ReLU passes non-negative values) and a last layer `W` (20×2), `b`.
    fn set_linear_head(vs: &VarStore, w: &[f32; 40], b: &[f32; 20]) {
        let eye = vec![1.0, 0.0, 0.0, 1.0];
        let weights = Weights {
            version: 0,
            tensors: vec![
                NamedTensor { name: "q.fc1.weight".into(), shape: vec![2, 2], data: eye.clone() },
                NamedTensor { name: "q.fc1.bias".into(), shape: vec![2], data: vec![0.0; 2] },
                NamedTensor { name: "q.fc2.weight".into(), shape: vec![2, 2], data: eye },
                NamedTensor { name: "q.fc2.bias".into(), shape: vec![2], data: vec![0.0; 2] },
                NamedTensor { name: "q.fc3.weight".into(), shape: vec![20, 2], data: w.to_vec() },
                NamedTensor { name: "q.fc3.bias".into(), shape: vec![20], data: b.to_vec() },
            ],
        };
        weights.apply_to(vs).unwrap();
    }

    fn values(t: &Tensor) -> Vec<f32> {
        let t = t.contiguous();
        let n = t.numel();
        let mut v = vec![0f32; n];
        t.copy_data(&mut v, n);
        v
    }

    #[test]
    fn double_q_target_matches_a_hand_computation() {
        let mut d = Ddqn::new(&tiny_cfg(), &tiny_encoder(), 1).unwrap();
        // Online: Q(s, a) = w_a · s with w_3 = (1, 0), w_7 = (0, 1), others 0: for s′ = (2, 1)
        // the online argmax is action 3 (Q = 2 > 1).
        let mut w_on = [0f32; 40];
        w_on[3 * 2] = 1.0;
        w_on[7 * 2 + 1] = 1.0;
        set_linear_head(&d.vs, &w_on, &[0.0; 20]);
        // Target: Q_t(s′, a) = bias_a with bias_3 = 5, bias_7 = 11, bias_12 = 20: the target's
        // own argmax (12) and its max (20) must not be used.
        let mut b_t = [0f32; 20];
        b_t[3] = 5.0;
        b_t[7] = 11.0;
        b_t[12] = 20.0;
        set_linear_head(&d.target_vs, &[0.0; 40], &b_t);

        let mut batch = Batch::new(2);
        batch.push_parts(&[0.5, 0.5], 0, 1.0, &[2.0, 1.0], false).unwrap();
        batch.push_parts(&[0.5, 0.5], 1, -2.0, &[2.0, 1.0], true).unwrap();
        // For s′ = (1, 3) the online argmax is 7 (Q = 3 > 1): target value 11.
        batch.push_parts(&[0.5, 0.5], 2, 0.5, &[1.0, 3.0], false).unwrap();
        let y = values(&d.targets(&batch).unwrap());
        let expect = [1.0 + 0.9 * 5.0, -2.0, 0.5 + 0.9 * 11.0];
        for (a, b) in y.iter().zip(expect) {
            assert!((a - b).abs() < 1e-5, "targets {y:?}, expected {expect:?}");
        }

        // The reward scale applies to r only.
        d.cfg.reward_scale = 0.5;
        let y = values(&d.targets(&batch).unwrap());
        assert!((y[0] - (0.5 + 0.9 * 5.0)).abs() < 1e-5 && (y[1] + 1.0).abs() < 1e-5, "{y:?}");

        // Q(s, a) of the batch with the online head: w_0 = w_1 = w_2 = 0 → 0; the Huber loss
        // of errors (5.0, 1.0, 10.4) with δ = 1: mean of |e| − 0.5.
        d.cfg.reward_scale = 1.0;
        let stats = d.update(&batch).unwrap();
        let expect_loss = ((5.5 - 0.5) + (2.0 - 0.5) + (10.4 - 0.5)) / 3.0;
        assert!((stats.loss - expect_loss).abs() < 1e-4, "loss {} vs {expect_loss}", stats.loss);
        assert!(stats.mean_q.abs() < 1e-6);
    }

    #[test]
    fn target_head_syncs_every_period_and_the_encoder_stays_frozen() {
        let cfg = DdqnConfig { target_update_period: 3, lr: 1e-2, ..tiny_cfg() };
        let mut d = Ddqn::new(&cfg, &tiny_encoder(), 2).unwrap();
        let enc_before = Weights::of(&d.vs, &[ENCODER_PREFIX], 0);
        let head_before = d.head_weights();
        let mut batch = Batch::new(2);
        for i in 0..16 {
            let x = i as f32 / 16.0;
            batch.push_parts(&[x, 1.0 - x], (i % 20) as u8, x, &[1.0 - x, x], i % 5 == 0).unwrap();
        }
        let probe = Tensor::from_slice(&[0.3f32, 0.7, 1.0, 0.2]).view([2, 2]);
        let same =
            |d: &Ddqn| d.q_values(&probe).allclose(&d.target_q_values(&probe), 0.0, 0.0, false);
        assert!(same(&d), "target starts equal to online");
        for u in 1..=7u64 {
            let s = d.update(&batch).unwrap();
            assert_eq!(s.target_synced, u % 3 == 0, "update {u}");
            assert_eq!(
                same(&d),
                u % 3 == 0,
                "after update {u} online and target should differ unless synced"
            );
        }
        assert_eq!(d.version(), 7);
        d.sync_target();
        assert_eq!(d.target_weights().tensors, d.head_weights().tensors);
        assert_eq!(
            Weights::of(&d.vs, &[ENCODER_PREFIX], 0),
            enc_before,
            "the encoder must not train"
        );
        assert_ne!(d.head_weights().tensors, head_before.tensors, "the head must train");
    }

    #[test]
    fn the_ego_state_widens_the_head_input_and_reaches_the_q_values() {
        let cfg = DdqnConfig { hidden: [16, 8], ego_state: true, ..DdqnConfig::default() };
        let enc = EncoderConfig { embedding: 8, ..EncoderConfig::default() };
        let mut d = Ddqn::new(&cfg, &enc, 3).unwrap();
        assert_eq!(d.embedding_dim(), 8 + EGO_FEATURES);
        // Two observations with the same grid and different ego states.
        let (mut a, mut b) = (ContextGrid::new(), ContextGrid::new());
        a.values_mut()[100] = 1.0;
        b.values_mut()[100] = 1.0;
        a.set_ego([0.1, -0.2, 0.0, 0.3, 0.0, 0.0, 0.0]);
        b.set_ego([-0.4, 0.4, 1.0, -0.5, 0.9, -0.9, 0.5]);
        let e = d.embed([&a, &b].into_iter());
        assert_eq!(e.size(), vec![2, (8 + EGO_FEATURES) as i64]);
        let mut tail = vec![0f32; 2 * EGO_FEATURES];
        e.narrow(1, 8, EGO_FEATURES as i64).contiguous().copy_data(&mut tail, 2 * EGO_FEATURES);
        assert_eq!(&tail[..EGO_FEATURES], &a.ego());
        assert_eq!(&tail[EGO_FEATURES..], &b.ego());
        let e8 = e.narrow(1, 0, 8);
        assert!(e8.get(0).allclose(&e8.get(1), 0.0, 0.0, false), "same grid, same embedding");
        let q = d.q_values(&e);
        assert!(!q.get(0).allclose(&q.get(1), 1e-6, 1e-6, false), "the ego state moves Q");
        // An actor's copy gives the same Q values; one built without the ego state refuses
        // the weights (the head's first layer is wider).
        let mut net = d.inference_network().unwrap();
        assert!(net.ego_state());
        let (_, q2) = net.forward([&a, &b].into_iter());
        assert!(q.allclose(&q2, 1e-6, 1e-6, false));
        let err = QNetwork::from_weights(&enc, cfg.hidden, false, &d.weights()).unwrap_err();
        assert!(err.to_string().contains("shape"), "{err}");
    }

    #[test]
    fn weights_move_to_an_actor_network_and_checkpoints_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = DdqnConfig { hidden: [16, 8], ego_state: false, ..DdqnConfig::default() };
        let enc = EncoderConfig { embedding: 8, ..EncoderConfig::default() };
        let mut d = Ddqn::new(&cfg, &enc, 3).unwrap();
        let mut batch = Batch::new(8);
        for i in 0..32 {
            let e: Vec<f32> = (0..8).map(|j| ((i * 8 + j) % 7) as f32 / 7.0).collect();
            batch.push_parts(&e, (i % 20) as u8, 1.0, &e, false).unwrap();
        }
        for _ in 0..5 {
            d.update(&batch).unwrap();
        }
        let mut grids = [ContextGrid::new(), ContextGrid::new()];
        grids[1].values_mut()[29 * 39 + 7] = 1.0;
        let e = d.embed(grids.iter());
        let q = d.q_values(&e);

        let mut actor = d.inference_network().unwrap();
        assert_eq!(actor.version(), 5);
        let (e2, q2) = actor.forward(grids.iter());
        assert!(e.allclose(&e2, 1e-6, 1e-6, false) && q.allclose(&q2, 1e-6, 1e-6, false));
        // Head-only updates keep the actor's encoder and bump its version.
        d.update(&batch).unwrap();
        actor.apply(&d.head_weights()).unwrap();
        assert_eq!(actor.version(), 6);
        let (_, q3) = actor.forward(grids.iter());
        assert!(d.q_values(&e).allclose(&q3, 1e-6, 1e-6, false));
        let mut emb = Vec::new();
        let mut greedy = Vec::new();
        actor.embed_and_act(grids.iter(), &mut emb, &mut greedy);
        assert_eq!(emb.len(), 16);
        let expect: Vec<i64> = d.act_greedy(&e).iter().map(|a| a.index() as i64).collect();
        assert_eq!(greedy, expect);

        // Wrong shapes or names are errors, not panics.
        let mut bad = d.head_weights();
        bad.tensors[0].shape = vec![3, 3];
        assert!(actor.apply(&bad).unwrap_err().to_string().contains("shape"));
        let mut bad = d.head_weights();
        bad.tensors[0].name = "q.nope.weight".into();
        assert!(actor.apply(&bad).is_err());
        assert!(
            QNetwork::from_weights(&enc, cfg.hidden, false, &d.head_weights()).is_err(),
            "encoder missing"
        );

        let path = d.save(&dir.path().join("ddqn-6"), vec![], serde_json::json!({"x": 1})).unwrap();
        let back = Ddqn::load(&path).unwrap();
        assert_eq!(back.version(), 6);
        assert_eq!(back.config(), d.config());
        assert!(back.q_values(&e).allclose(&q3, 1e-6, 1e-6, false));
        assert!(back.target_q_values(&e).allclose(&q3, 1e-6, 1e-6, false));
        let m = checkpoint::load_manifest(&path).unwrap();
        assert_eq!(m.config["encoder"]["embedding"], 8);
        assert_eq!(m.config["encoder_origin"]["type"], "random");
        assert!(
            matches!(back.encoder_origin(), EncoderOrigin::Ddqn { from, .. } if **from == EncoderOrigin::Random { seed: 3 })
        );
    }

    #[test]
    fn the_encoder_loads_from_an_imitation_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let enc = EncoderConfig { embedding: 16, ..EncoderConfig::default() };
        // A stand-in imitation network: the encoder plus a decision head.
        let vs = VarStore::new(Device::Cpu);
        let _e = Encoder::new(&(vs.root() / "encoder"), &enc);
        let _h = nn::linear(vs.root() / "lateral", 16, 5, Default::default());
        let path = checkpoint::save(
            &dir.path().join("imitation-9"),
            Manifest::new(ModelKind::Imitation, 9, serde_json::json!({ "encoder": enc })),
            &vs,
        )
        .unwrap();
        let d =
            Ddqn::with_imitation_encoder(&DdqnConfig::default(), &path, &EncoderConfig::default())
                .unwrap();
        assert_eq!(d.embedding_dim(), 16 + EGO_FEATURES);
        assert_eq!(
            Weights::of(&d.vs, &[ENCODER_PREFIX], 0),
            Weights::of(&vs, &[ENCODER_PREFIX], 0)
        );
        assert!(matches!(d.encoder_origin(), EncoderOrigin::Imitation { step: 9, .. }));
        // A DDQN checkpoint is not an imitation checkpoint.
        let ddqn = d.save(&dir.path().join("ddqn"), vec![], serde_json::Value::Null).unwrap();
        let e = Ddqn::with_imitation_encoder(&DdqnConfig::default(), &ddqn, &enc)
            .unwrap_err()
            .to_string();
        assert!(e.contains("expected a imitation model") || e.contains("imitation"), "{e}");
    }

    /// A corridor of 8 cells, one-hot embeddings: action 0 steps right, action 1 left, the
    /// other 18 stay. Reaching cell 7 pays 1 and ends the episode; every other step pays
    /// −0.05. From uniformly random transitions the greedy policy must learn to go right, with
    /// Q values near the exact ones.
    #[test]
    fn the_bootstrap_discounts_n_decisions_of_their_period() {
        let cfg = DdqnConfig { gamma: 0.9, n_step: 3, decision_period: 5, ..tiny_cfg() };
        let d = Ddqn::new(&cfg, &tiny_encoder(), 0).unwrap();
        assert!((d.bootstrap_discount() - 0.9f64.powi(15)).abs() < 1e-12);
        let bad = DdqnConfig { decision_period: 0, ..tiny_cfg() };
        assert!(bad.validate().unwrap_err().to_string().contains("decision_period"));
        // A checkpoint's configuration without the field was trained deciding every step.
        let mut json = serde_json::to_value(DdqnConfig::default()).unwrap();
        json.as_object_mut().unwrap().remove("decision_period");
        let back: DdqnConfig = serde_json::from_value(json).unwrap();
        assert_eq!(back.decision_period, 1);
    }

    #[test]
    fn learns_a_corridor_from_random_transitions() {
        const N: usize = 8;
        let enc = EncoderConfig { embedding: N as i64, ..tiny_encoder() };
        let cfg = DdqnConfig {
            hidden: [32, 32],
            gamma: 0.9,
            reward_scale: 1.0,
            lr: 3e-3,
            batch_size: 128,
            target_update_period: 100,
            n_step: 1,
            decision_period: 1,
            ego_state: false,
            ..DdqnConfig::default()
        };
        let mut d = Ddqn::new(&cfg, &enc, 0).unwrap();
        let one_hot = |i: usize| {
            let mut v = vec![0f32; N];
            v[i] = 1.0;
            v
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let mut data = Vec::new();
        for _ in 0..4000 {
            let s = rng.random_range(0..N - 1);
            let a = rng.random_range(0..20u8);
            let s2 = match a {
                0 => s + 1,
                1 => s.saturating_sub(1),
                _ => s,
            };
            let done = s2 == N - 1;
            data.push((s, a, if done { 1.0 } else { -0.05 }, s2, done));
        }
        let mut batch = Batch::new(N);
        let mut first = 0.0;
        let mut last = 0.0;
        for u in 0..3000 {
            batch.clear();
            for _ in 0..cfg.batch_size {
                let (s, a, r, s2, done) = data[rng.random_range(0..data.len())];
                batch.push_parts(&one_hot(s), a, r, &one_hot(s2), done).unwrap();
            }
            let st = d.update(&batch).unwrap();
            if u < 100 {
                first += st.loss / 100.0;
            }
            if u >= 2900 {
                last += st.loss / 100.0;
            }
        }
        assert!(last < first, "loss {first} → {last}");
        let states: Vec<f32> = (0..N - 1).flat_map(one_hot).collect();
        let e = Tensor::from_slice(&states).view([(N - 1) as i64, N as i64]);
        let greedy = d.act_greedy(&e);
        assert!(greedy.iter().all(|a| a.index() == 0), "greedy {greedy:?}");
        // Exact: Q*(s, right) = Σ_{k < m} −0.05 γ^k + γ^m with m = 6 − s steps before the last.
        let q = values(&d.q_values(&e));
        for s in 0..N - 1 {
            let m = (N - 2 - s) as i32;
            let exact = (0..m).map(|k| -0.05 * 0.9f64.powi(k)).sum::<f64>() + 0.9f64.powi(m);
            let got = f64::from(q[s * 20]);
            assert!((got - exact).abs() < 0.1, "Q({s}, right) = {got}, exact {exact}");
        }
    }

    #[test]
    fn epsilon_schedule_and_apex_spread() {
        let e = EpsilonConfig::default();
        assert!((e.epsilon(0, 1, 0) - 1.0).abs() < 1e-12);
        assert!((e.epsilon(0, 1, 25_000) - 0.525).abs() < 1e-12);
        assert!((e.epsilon(0, 1, 1_000_000) - 0.05).abs() < 1e-12);
        // Ape-X: ε_i = 0.4^(1 + 7 i / (N − 1)).
        assert!((e.final_epsilon(0, 8) - 0.4).abs() < 1e-12);
        assert!((e.final_epsilon(7, 8) - 0.4f64.powi(8)).abs() < 1e-12);
        assert!((e.final_epsilon(1, 3) - 0.4f64.powf(4.5)).abs() < 1e-12);
        let flat = EpsilonConfig { apex_spread: false, ..e };
        assert_eq!(flat.final_epsilon(2, 3), 0.05);
    }

    #[test]
    fn bad_batches_and_configs_are_errors() {
        let d = Ddqn::new(&tiny_cfg(), &tiny_encoder(), 1).unwrap();
        let mut b = Batch::new(3);
        assert!(b.push_parts(&[0.0; 2], 0, 0.0, &[0.0; 2], false).is_err());
        assert!(b.push_parts(&[0.0; 3], 20, 0.0, &[0.0; 3], false).is_err());
        assert!(b.push_parts(&[0.0; 3], 1, f32::NAN, &[0.0; 3], false).is_err());
        b.push_parts(&[0.0; 3], 1, 0.0, &[0.0; 3], false).unwrap();
        assert!(d.targets(&b).is_err(), "dimension mismatch");
        assert!(d.targets(&Batch::new(2)).is_err(), "empty");
        let bad = DdqnConfig { gamma: 1.5, ..DdqnConfig::default() };
        assert!(Ddqn::new(&bad, &tiny_encoder(), 0).is_err());
    }
}
