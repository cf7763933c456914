//! The in-process trainer: the actor–learner core's two sides in one process, joined by
//! channels instead of gRPC.
//!
//! The same roles as the distributed service (docs/design.md, "Services"), with crossbeam
//! channels and shared memory instead of the replay server:
//!
//! - **Actors** (`actors` threads): each runs the core's [`Rollout`] (the actor service runs
//!   the same one) over `envs_per_actor` slots fed from a seeded [`EpisodeCycle`]: one
//!   batched forward pass per step (frozen encoder + Q head, no gradient), ε-greedy on the
//!   one schedule over all actors' environment steps ([`EpsilonConfig`], Ape-X spread of the
//!   final ε), cruise sub-sampling (`cruise_keep_every`; the paper keeps 1 in 2), n-step
//!   returns, and truncation at the recording's end bootstrapped from the final state.
//!   Transitions (states as embeddings) go in batches over a bounded channel. Between steps
//!   an actor applies newer published weights.
//! - **Learner** (the calling thread): owns the [`ReplayTable`], inserts what arrives, and
//!   once the table holds `min_replay` transitions runs [`Ddqn::update`] at
//!   `updates_per_step` updates per environment step. It drains the channel only while it is
//!   not owed updates, so a full channel blocks the actors: the ratio holds in both
//!   directions. Every `publish_every` updates it publishes the head's weights with their
//!   version; the policy lag of a batch is the learner's version minus the version the actor
//!   acted with.
//!
//! The run ends at the first budget reached (environment steps, updates, seconds); then the
//! learner raises the stop flag and drops its receiver (unblocking any actor in `send`), and
//! joins every actor. An actor's error stops the run and is returned; nothing hangs.
//!
//! libtorch threads: each actor thread runs libtorch on `actor_threads` threads (1 by default),
//! the learner on `learner_threads`; oversubscribing the cores with OpenMP threads that spin
//! makes small matrix products tens of times slower.
//!
//! [`EpsilonConfig`]: pmp_model::ddqn::EpsilonConfig

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use crossbeam_channel::{RecvTimeoutError, Sender};
use serde::{Deserialize, Serialize};

use pmp_common::env::{EnvConfig, EpisodeCycle, Scenario};
use pmp_model::core::{
    ActorSettings, Cadence, EpisodeEnd, Item, LearnerStep, ReplayTable, Rollout, StepOutcome,
    actor_seed,
};

use crate::{Error, Result};
use pmp_model::ddqn::{Batch, Ddqn, DdqnConfig, QNetwork, Weights};
use pmp_model::encoder::EncoderConfig;

/// Configuration of a local training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalConfig {
    /// DDQN, exploration and replay settings.
    pub ddqn: DdqnConfig,
    /// Encoder architecture for [`EncoderSource::Random`], and for a checkpoint whose manifest
    /// does not state its own.
    pub encoder: EncoderConfig,
    /// The environments.
    pub env: EnvConfig,
    /// Actor threads. Default 2.
    pub actors: usize,
    /// Environments per actor, stepped together (one batched forward pass per step).
    /// Default 16.
    pub envs_per_actor: usize,
    /// Episodes (track indices of the scenario) the actors drive, e.g. a training split;
    /// `None` drives them all. Default `None`.
    pub episodes: Option<Vec<u32>>,
    /// Stop after this many environment steps (all actors). Default `None`.
    pub max_env_steps: Option<u64>,
    /// Stop after this many updates. Default `None`. At least one budget must be set.
    pub max_updates: Option<u64>,
    /// Stop after this many seconds of wall time. Default `None`.
    pub max_seconds: Option<f64>,
    /// Transitions per message from an actor. Default 64.
    pub send_batch: usize,
    /// Messages the actor → learner channel holds before actors block. Default 4 (what waits
    /// in the channel is what makes the policy lag).
    pub channel_capacity: usize,
    /// Keep 1 in this many transitions whose rule-based decision is same lane & cruise
    /// (1 keeps all). Default 2 (the paper).
    pub cruise_keep_every: u32,
    /// Updates between weight publications to the actors. Default 50.
    pub publish_every: u64,
    /// Updates per loss window (the mean loss is reported per window). Default 250.
    pub loss_window: u64,
    /// Finished episodes per return window. Default 20.
    pub return_window: usize,
    /// libtorch threads of each actor thread. Default 1.
    pub actor_threads: i32,
    /// libtorch threads of the learner. Default 1.
    pub learner_threads: i32,
    /// Keep a copy of the online head's weights every this many updates, for learning
    /// curves ([`LocalReport::snapshots`]). Default `None` (none kept).
    pub snapshot_every: Option<u64>,
}

impl Default for LocalConfig {
    fn default() -> Self {
        LocalConfig {
            ddqn: DdqnConfig::default(),
            encoder: EncoderConfig::default(),
            env: EnvConfig::default(),
            actors: 2,
            envs_per_actor: 16,
            episodes: None,
            max_env_steps: None,
            max_updates: None,
            max_seconds: None,
            send_batch: 64,
            channel_capacity: 4,
            cruise_keep_every: 2,
            publish_every: 50,
            loss_window: 250,
            return_window: 20,
            actor_threads: 1,
            learner_threads: 1,
            snapshot_every: None,
        }
    }
}

impl LocalConfig {
    /// Checks ranges and that some budget ends the run.
    pub fn validate(&self) -> Result<()> {
        self.ddqn.validate()?;
        let positive = [
            ("local.actors", self.actors as u64),
            ("local.envs_per_actor", self.envs_per_actor as u64),
            ("local.send_batch", self.send_batch as u64),
            ("local.channel_capacity", self.channel_capacity as u64),
            ("local.cruise_keep_every", u64::from(self.cruise_keep_every)),
            ("local.publish_every", self.publish_every),
            ("local.loss_window", self.loss_window),
            ("local.return_window", self.return_window as u64),
            ("local.snapshot_every", self.snapshot_every.unwrap_or(1)),
        ];
        for (what, v) in positive {
            if v == 0 {
                return Err(Error::invalid(what, "must be at least 1"));
            }
        }
        if self.actor_threads < 1 || self.learner_threads < 1 {
            return Err(Error::invalid(
                "local.actor_threads/learner_threads",
                "must be at least 1",
            ));
        }
        if let Some(s) = self.max_seconds
            && !(s.is_finite() && s > 0.0)
        {
            return Err(Error::invalid("local.max_seconds", format!("must be positive, got {s}")));
        }
        if self.max_env_steps.is_none() && self.max_updates.is_none() && self.max_seconds.is_none()
        {
            return Err(Error::invalid(
                "local",
                "no budget: set max_env_steps, max_updates or max_seconds",
            ));
        }
        Ok(())
    }
}

/// Where the frozen encoder comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum EncoderSource {
    /// Random weights from `seed` (random convolutional features; tests and ablations).
    Random {
        /// Seed of the weights.
        seed: u64,
    },
    /// The `encoder.*` tensors of an imitation checkpoint directory.
    Checkpoint(PathBuf),
}

pub use pmp_model::core::LossWindow;

/// Mean return over one window of finished episodes (exploration included).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ReturnWindow {
    /// Environment steps when the window closed.
    pub end_env_steps: u64,
    /// Episodes in the window.
    pub episodes: usize,
    /// Mean undiscounted return (sum of Algorithm 2's rewards).
    pub mean_return: f64,
    /// Algorithm 2's `r_dis`, `r_imit` and `r_off_road` per step over the window's episodes.
    pub terms: [f64; 3],
}

/// Policy lag of the received batches: learner version − actor's weights version.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct LagStats {
    /// Mean over batches.
    pub mean: f64,
    /// Largest seen.
    pub max: u64,
}

/// A snapshot for progress reports, taken when a loss window closes and at the end.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LocalProgress {
    /// Seconds since the start.
    pub elapsed_s: f64,
    /// Environment steps (all actors).
    pub env_steps: u64,
    /// Transitions stored (after cruise sub-sampling).
    pub transitions: u64,
    /// Updates done.
    pub updates: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Live items in the replay table.
    pub replay_size: usize,
    /// Updates per second since learning started.
    pub updates_per_s: f64,
    /// Environment steps per second since the start.
    pub steps_per_s: f64,
    /// The last closed loss window.
    pub loss: Option<LossWindow>,
    /// The last closed return window.
    pub returns: Option<ReturnWindow>,
    /// Latest ε of each actor.
    pub epsilon: Vec<f64>,
    /// Policy lag of the batches received so far.
    pub policy_lag: LagStats,
}

/// Statistics of a finished run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LocalStats {
    /// Environment steps (all actors, as received by the learner).
    pub env_steps: u64,
    /// Transitions stored (after cruise sub-sampling).
    pub transitions: u64,
    /// Transitions dropped by cruise sub-sampling.
    pub cruise_dropped: u64,
    /// Updates done.
    pub updates: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Wall time, seconds.
    pub elapsed_s: f64,
    /// Environment steps when learning started.
    pub learning_started_at: Option<u64>,
    /// Updates per second since learning started.
    pub updates_per_s: f64,
    /// Environment steps per second over the run.
    pub steps_per_s: f64,
    /// Mean loss per window of `loss_window` updates, in order.
    pub loss_windows: Vec<LossWindow>,
    /// Mean return per window of `return_window` episodes, in order.
    pub return_windows: Vec<ReturnWindow>,
    /// Final ε of each actor.
    pub epsilon: Vec<f64>,
    /// Policy lag of the received batches.
    pub policy_lag: LagStats,
    /// Live replay items at the end.
    pub replay_size: usize,
    /// Items sampled from the replay.
    pub replay_samples: u64,
    /// Why the run ended: `env_steps`, `updates`, `seconds` or `actors_finished`.
    pub stopped_by: String,
}

/// The result of [`run`]: statistics and the trained DDQN.
#[derive(Debug)]
pub struct LocalReport {
    /// What the run measured.
    pub stats: LocalStats,
    /// The trained network (version = updates).
    pub ddqn: Ddqn,
    /// The online head every [`LocalConfig::snapshot_every`] updates (version = updates), in
    /// order; evaluate one with [`QNetwork::from_weights`] and the run's encoder.
    pub snapshots: Vec<Weights>,
}

/// Weights the learner publishes and actors read between steps.
struct Published {
    version: AtomicU64,
    weights: RwLock<Arc<Weights>>,
}

impl Published {
    fn publish(&self, w: Weights) -> Result<()> {
        let v = w.version;
        let mut slot = self
            .weights
            .write()
            .map_err(|_| Error::invalid("weights", "publication lock poisoned"))?;
        *slot = Arc::new(w);
        drop(slot);
        self.version.store(v, Ordering::Release);
        Ok(())
    }

    fn latest(&self) -> Result<Arc<Weights>> {
        Ok(Arc::clone(
            &*self
                .weights
                .read()
                .map_err(|_| Error::invalid("weights", "publication lock poisoned"))?,
        ))
    }
}

/// One message from an actor.
struct ActorBatch {
    actor: usize,
    /// Weights version the actor acted with.
    version: u64,
    items: Vec<Item>,
    env_steps: u64,
    cruise_dropped: u64,
    /// The policy's finished episodes (demonstrations left out).
    returns: Vec<EpisodeEnd>,
    epsilon: f64,
}

/// Restores libtorch's thread count of the calling thread when dropped.
struct ThreadsGuard(i32);

impl Drop for ThreadsGuard {
    fn drop(&mut self) {
        tch::set_num_threads(self.0);
    }
}

/// Shared state of the actors.
struct ActorShared {
    cfg: LocalConfig,
    scenario: Arc<Scenario>,
    published: Arc<Published>,
    stop: Arc<AtomicBool>,
    failed: Arc<AtomicBool>,
    global_steps: Arc<AtomicU64>,
    hidden: [i64; 2],
    ego_state: bool,
    encoder: EncoderConfig,
}

/// Trains a DDQN on `scenario` with actor threads and the learner on the calling thread;
/// `progress` is called on the calling thread whenever a loss window closes and at the end.
pub fn run(
    cfg: &LocalConfig,
    scenario: Arc<Scenario>,
    encoder: EncoderSource,
    progress: &mut dyn FnMut(&LocalProgress),
) -> Result<LocalReport> {
    cfg.validate()?;
    let _threads = ThreadsGuard(tch::get_num_threads());
    tch::set_num_threads(cfg.learner_threads);
    let ddqn = match &encoder {
        EncoderSource::Random { seed } => Ddqn::new(&cfg.ddqn, &cfg.encoder, *seed)?,
        EncoderSource::Checkpoint(dir) => {
            Ddqn::with_imitation_encoder(&cfg.ddqn, dir, &cfg.encoder)?
        }
    };
    let published = Arc::new(Published {
        version: AtomicU64::new(ddqn.version()),
        weights: RwLock::new(Arc::new(ddqn.weights())),
    });
    let shared = Arc::new(ActorShared {
        cfg: cfg.clone(),
        scenario,
        published: Arc::clone(&published),
        stop: Arc::new(AtomicBool::new(false)),
        failed: Arc::new(AtomicBool::new(false)),
        global_steps: Arc::new(AtomicU64::new(0)),
        hidden: cfg.ddqn.hidden,
        ego_state: cfg.ddqn.ego_state,
        encoder: ddqn.encoder_config().clone(),
    });
    // Whatever way this function is left (a learner panic included), the actors stop.
    let _stop_guard = StopOnDrop(Arc::clone(&shared.stop));
    let (tx, rx) = crossbeam_channel::bounded::<ActorBatch>(cfg.channel_capacity);
    let mut handles = Vec::with_capacity(cfg.actors);
    for i in 0..cfg.actors {
        let sh = Arc::clone(&shared);
        let tx = tx.clone();
        let h = std::thread::Builder::new()
            .name(format!("pmp-actor-{i}"))
            .spawn(move || {
                // A panic (libtorch reports its errors so) fails the run like an error does.
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    actor_loop(i, &sh, tx)
                }))
                .unwrap_or_else(|p| {
                    Err(Error::invalid(
                        format!("actor {i}"),
                        format!("panicked: {}", panic_message(&*p)),
                    ))
                });
                if r.is_err() {
                    sh.failed.store(true, Ordering::Release);
                }
                r
            })
            .map_err(|e| Error::io("thread", e));
        match h {
            Ok(h) => handles.push(h),
            Err(e) => {
                shared.stop.store(true, Ordering::Release);
                drop(rx);
                join_actors(handles)?;
                return Err(e);
            }
        }
    }
    drop(tx);

    let mut learner = Learner::new(cfg, ddqn)?;
    let outcome = learner.run(&rx, &published, &shared.failed, progress);
    shared.stop.store(true, Ordering::Release);
    drop(rx);
    let joined = join_actors(handles);
    let stopped_by = outcome?;
    joined?;
    let stats = learner.finish(stopped_by);
    progress(&learner.progress());
    tracing::info!(
        env_steps = stats.env_steps,
        updates = stats.updates,
        updates_per_s = stats.updates_per_s,
        steps_per_s = stats.steps_per_s,
        stopped_by = %stats.stopped_by,
        "local training finished"
    );
    Ok(LocalReport { stats, ddqn: learner.step.into_ddqn(), snapshots: learner.snapshots })
}

/// Raises the stop flag when dropped.
struct StopOnDrop(Arc<AtomicBool>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown panic".into())
}

fn join_actors(handles: Vec<std::thread::JoinHandle<Result<()>>>) -> Result<()> {
    let mut first: Option<Error> = None;
    for (i, h) in handles.into_iter().enumerate() {
        let r = match h.join() {
            Ok(r) => r,
            Err(panic) => Err(Error::invalid(
                format!("actor {i}"),
                format!("panicked: {}", panic_message(&*panic)),
            )),
        };
        if let Err(e) = r {
            tracing::error!(actor = i, error = %e, "actor failed");
            first.get_or_insert(e);
        }
    }
    first.map_or(Ok(()), Err)
}

fn actor_loop(actor: usize, sh: &ActorShared, tx: Sender<ActorBatch>) -> Result<()> {
    let cfg = &sh.cfg;
    tch::set_num_threads(cfg.actor_threads);
    // Episodes on their own stream; exploration on the one every path derives.
    let seed = actor_seed(cfg.ddqn.seed, actor) ^ 0xAC70;
    let mut net =
        QNetwork::from_weights(&sh.encoder, sh.hidden, sh.ego_state, &*sh.published.latest()?)?;
    // The same settings, and the same derivation of the actor step's, as the service's.
    let rollout_cfg = ActorSettings::of_run(
        &cfg.ddqn,
        sh.encoder.clone(),
        cfg.env.clone(),
        cfg.actors,
        cfg.cruise_keep_every,
        cfg.send_batch,
        0.0,
    )
    .actor_rollout(actor, cfg.ddqn.seed);
    let mut rollout = Rollout::new(rollout_cfg, cfg.env.clone(), cfg.envs_per_actor);
    let mut episodes = match &cfg.episodes {
        Some(list) => EpisodeCycle::of(&sh.scenario, list.clone(), seed)?,
        None => EpisodeCycle::new(&sh.scenario, seed)?,
    };
    let n_step = cfg.ddqn.n_step.max(1);
    let n = rollout.len();
    let new_batch = |version, epsilon| ActorBatch {
        actor,
        version,
        items: Vec::with_capacity(cfg.send_batch + n * n_step),
        env_steps: 0,
        cruise_dropped: 0,
        returns: Vec::new(),
        epsilon,
    };
    let mut out = new_batch(net.version(), cfg.ddqn.epsilon.start);
    while !sh.stop.load(Ordering::Acquire) {
        if sh.published.version.load(Ordering::Acquire) != net.version() {
            net.apply(&*sh.published.latest()?)?;
        }
        while let Some(slot) = rollout.idle_slot() {
            rollout.start(slot, &sh.scenario, episodes.next_episode())?;
        }
        let version = net.version();
        let clock = sh.global_steps.load(Ordering::Relaxed);
        let step = rollout.step(&mut net, clock)?;
        let stepped = step.stepped.len() as u64;
        sh.global_steps.fetch_add(stepped, Ordering::Relaxed);
        out.items.extend(step.items.drain(..).map(|(_, item)| item));
        out.cruise_dropped += step.cruise_dropped();
        out.returns.extend(step.ended.iter().filter(|e| !e.demonstration).copied());
        out.env_steps += stepped;
        out.epsilon = step.epsilon;
        out.version = version;
        if out.items.len() >= cfg.send_batch {
            let eps = out.epsilon;
            let full = std::mem::replace(&mut out, new_batch(version, eps));
            if tx.send(full).is_err() {
                break; // the learner has finished
            }
        }
    }
    Ok(())
}

mod eval;
mod learner;
#[cfg(test)]
mod tests;

pub use eval::{EvalPolicy, episode_returns};
use learner::Learner;
