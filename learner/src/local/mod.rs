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
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use pmp_common::action::Action;
use pmp_common::env::{Env, EnvConfig, EpisodeCycle, Scenario};
use pmp_common::grid::ContextGrid;
use pmp_model::core::{
    ActorSettings, Cadence, EpisodeEnd, Item, LearnerStep, ReplayTable, Rollout, StepOutcome,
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
    let seed = cfg.ddqn.seed.wrapping_add(0x9E37_79B9 * (actor as u64 + 1));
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
    .rollout(actor, seed ^ 0xAC70);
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

/// The learner's side of a run.
struct Learner {
    cfg: LocalConfig,
    step: LearnerStep,
    replay: ReplayTable,
    batch: Batch,
    start: Instant,
    learn_start: Option<(Instant, u64)>,
    env_steps: u64,
    transitions: u64,
    cruise_dropped: u64,
    episodes: u64,
    epsilon: Vec<f64>,
    lag_sum: f64,
    lag_n: u64,
    lag_max: u64,
    loss_windows: Vec<LossWindow>,
    open_returns: Vec<EpisodeEnd>,
    return_windows: Vec<ReturnWindow>,
    snapshots: Vec<Weights>,
}

impl Learner {
    fn new(cfg: &LocalConfig, ddqn: Ddqn) -> Result<Learner> {
        let replay = ReplayTable::new(cfg.ddqn.replay_capacity, cfg.ddqn.seed)
            .map_err(|e| Error::invalid("ddqn.replay_capacity", e.to_string()))?;
        let batch = Batch::new(ddqn.embedding_dim());
        let cadence = Cadence {
            publish_every: cfg.publish_every,
            checkpoint_every: cfg.snapshot_every,
            loss_window: cfg.loss_window,
            ..Cadence::default()
        };
        Ok(Learner {
            cfg: cfg.clone(),
            step: LearnerStep::new(ddqn, cadence)?,
            replay,
            batch,
            start: Instant::now(),
            learn_start: None,
            env_steps: 0,
            transitions: 0,
            cruise_dropped: 0,
            episodes: 0,
            epsilon: vec![cfg.ddqn.epsilon.start; cfg.actors],
            lag_sum: 0.0,
            lag_n: 0,
            lag_max: 0,
            loss_windows: Vec::new(),
            open_returns: Vec::new(),
            return_windows: Vec::new(),
            snapshots: Vec::new(),
        })
    }

    fn budget_reached(&self) -> Option<&'static str> {
        if self.cfg.max_env_steps.is_some_and(|m| self.env_steps >= m) {
            Some("env_steps")
        } else if self.cfg.max_updates.is_some_and(|m| self.step.version() >= m) {
            Some("updates")
        } else if self.cfg.max_seconds.is_some_and(|s| self.start.elapsed().as_secs_f64() >= s) {
            Some("seconds")
        } else {
            None
        }
    }

    /// Runs until a budget is reached; returns which, or an error (an actor failed, all
    /// actors ended, or an update failed).
    fn run(
        &mut self,
        rx: &crossbeam_channel::Receiver<ActorBatch>,
        published: &Published,
        failed: &AtomicBool,
        progress: &mut dyn FnMut(&LocalProgress),
    ) -> Result<String> {
        let min_replay = self.cfg.ddqn.min_replay.max(1);
        loop {
            if failed.load(Ordering::Acquire) {
                // The actor's own error is returned by the join.
                return Ok("actor_failed".into());
            }
            if let Some(why) = self.budget_reached() {
                return Ok(why.into());
            }
            if self.learn_start.is_none() && self.replay.len() >= min_replay {
                self.learn_start = Some((Instant::now(), self.env_steps));
                tracing::info!(
                    env_steps = self.env_steps,
                    replay = self.replay.len(),
                    "learning starts"
                );
            }
            let owed = self.learn_start.is_some_and(|(_, s0)| {
                (self.step.version() as f64)
                    < self.cfg.ddqn.updates_per_step * (self.env_steps - s0) as f64
            });
            if owed {
                self.update_once(published, progress)?;
                continue;
            }
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(msg) => self.ingest(msg)?,
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return Ok("actors_finished".into()),
            }
        }
    }

    fn ingest(&mut self, msg: ActorBatch) -> Result<()> {
        let dim = self.step.ddqn().embedding_dim();
        for item in msg.items {
            if item.embedding.len() != dim || item.next_embedding.len() != dim {
                return Err(Error::invalid(
                    format!("actor {}", msg.actor),
                    format!(
                        "sent an embedding of {} values, the model takes {dim}",
                        item.embedding.len()
                    ),
                ));
            }
            self.replay.insert(item);
            self.transitions += 1;
        }
        self.env_steps += msg.env_steps;
        self.cruise_dropped += msg.cruise_dropped;
        if let Some(e) = self.epsilon.get_mut(msg.actor) {
            *e = msg.epsilon;
        }
        let lag = self.step.version().saturating_sub(msg.version);
        self.lag_sum += lag as f64;
        self.lag_n += 1;
        self.lag_max = self.lag_max.max(lag);
        for r in msg.returns {
            self.episodes += 1;
            self.open_returns.push(r);
            if self.open_returns.len() >= self.cfg.return_window {
                let n = self.open_returns.len();
                let mean_return = self.open_returns.iter().map(|e| e.ret).sum::<f64>() / n as f64;
                let steps = self.open_returns.iter().map(|e| f64::from(e.steps)).sum::<f64>();
                let terms = std::array::from_fn(|k| {
                    let sum = self.open_returns.iter().map(|e| e.terms[k]).sum::<f64>();
                    if steps > 0.0 { sum / steps } else { 0.0 }
                });
                self.return_windows.push(ReturnWindow {
                    end_env_steps: self.env_steps,
                    episodes: n,
                    mean_return,
                    terms,
                });
                self.open_returns.clear();
            }
        }
        Ok(())
    }

    fn update_once(
        &mut self,
        published: &Published,
        progress: &mut dyn FnMut(&LocalProgress),
    ) -> Result<()> {
        self.batch.clear();
        let mut bad = None;
        let batch = &mut self.batch;
        self.replay
            .sample_with(self.cfg.ddqn.batch_size, |_, it| {
                if let Err(e) = batch.push(it) {
                    bad.get_or_insert(e);
                }
            })
            .map_err(|e| Error::invalid("replay", e.to_string()))?;
        if let Some(e) = bad {
            return Err(e);
        }
        let st = match self.step.step(&self.batch, None)? {
            StepOutcome::Updated(st) => st,
            StepOutcome::Skipped { error, in_a_row } => {
                tracing::warn!(error = %error, in_a_row, "batch skipped");
                return Ok(());
            }
        };
        if st.publish {
            published.publish(self.step.ddqn().head_weights())?;
        }
        if st.checkpoint {
            self.snapshots.push(self.step.ddqn().head_weights());
        }
        if let Some(w) = st.window {
            self.loss_windows.push(w);
            let p = self.progress();
            tracing::debug!(
                updates = p.updates,
                env_steps = p.env_steps,
                loss = p.loss.map(|l| l.mean_loss),
                mean_return = p.returns.map(|r| r.mean_return),
                "local training progress"
            );
            progress(&p);
        }
        Ok(())
    }

    fn updates_per_s(&self) -> f64 {
        match self.learn_start {
            Some((t0, _)) => {
                let dt = t0.elapsed().as_secs_f64();
                if dt > 0.0 { self.step.version() as f64 / dt } else { 0.0 }
            }
            None => 0.0,
        }
    }

    fn lag(&self) -> LagStats {
        LagStats {
            mean: if self.lag_n == 0 { 0.0 } else { self.lag_sum / self.lag_n as f64 },
            max: self.lag_max,
        }
    }

    fn progress(&self) -> LocalProgress {
        let elapsed_s = self.start.elapsed().as_secs_f64();
        LocalProgress {
            elapsed_s,
            env_steps: self.env_steps,
            transitions: self.transitions,
            updates: self.step.version(),
            episodes: self.episodes,
            replay_size: self.replay.len(),
            updates_per_s: self.updates_per_s(),
            steps_per_s: if elapsed_s > 0.0 { self.env_steps as f64 / elapsed_s } else { 0.0 },
            loss: self.loss_windows.last().copied(),
            returns: self.return_windows.last().copied(),
            epsilon: self.epsilon.clone(),
            policy_lag: self.lag(),
        }
    }

    fn finish(&mut self, stopped_by: String) -> LocalStats {
        let elapsed_s = self.start.elapsed().as_secs_f64();
        let rs = self.replay.stats();
        LocalStats {
            env_steps: self.env_steps,
            transitions: self.transitions,
            cruise_dropped: self.cruise_dropped,
            updates: self.step.version(),
            episodes: self.episodes,
            elapsed_s,
            learning_started_at: self.learn_start.map(|(_, s)| s),
            updates_per_s: self.updates_per_s(),
            steps_per_s: if elapsed_s > 0.0 { self.env_steps as f64 / elapsed_s } else { 0.0 },
            loss_windows: self.loss_windows.clone(),
            return_windows: self.return_windows.clone(),
            epsilon: self.epsilon.clone(),
            policy_lag: self.lag(),
            replay_size: rs.size,
            replay_samples: rs.samples,
            stopped_by,
        }
    }
}

/// A policy for [`episode_returns`].
pub enum EvalPolicy<'a> {
    /// Greedy with respect to a Q network, each decision held for the given number of steps
    /// (the network's `decision_period`).
    Greedy(&'a mut QNetwork, u32),
    /// Uniformly random joint actions from a seeded generator.
    Uniform {
        /// Seed of the generator.
        seed: u64,
    },
    /// The same action at every step.
    Fixed(Action),
}

/// Plays `policy` on each of `episodes` (track indices of `scenario`) from its start, for at
/// most `max_steps` steps each, and returns each episode's undiscounted return (sum of
/// Algorithm 2's rewards), in the order of `episodes`. The episodes run side by side so that
/// a greedy policy's network calls are batched.
pub fn episode_returns(
    scenario: &Arc<Scenario>,
    env_cfg: &EnvConfig,
    episodes: &[u32],
    max_steps: Option<u32>,
    mut policy: EvalPolicy<'_>,
) -> Result<Vec<f64>> {
    let n = episodes.len();
    let mut envs: Vec<Env> =
        (0..n).map(|_| Env::new(Arc::clone(scenario), env_cfg.clone())).collect();
    let mut obs: Vec<ContextGrid> = (0..n).map(|_| ContextGrid::new()).collect();
    for ((env, o), &ep) in envs.iter_mut().zip(obs.iter_mut()).zip(episodes) {
        env.reset(ep, o)?;
    }
    let mut returns = vec![0f64; n];
    let mut steps = vec![0u32; n];
    let mut active: Vec<usize> = (0..n).collect();
    let mut rng = match policy {
        EvalPolicy::Uniform { seed } => rand::rngs::StdRng::seed_from_u64(seed),
        _ => rand::rngs::StdRng::seed_from_u64(0),
    };
    let (mut emb, mut greedy) = (Vec::new(), Vec::new());
    let mut held = vec![Action::CRUISE; n];
    while !active.is_empty() {
        let actions: Vec<Action> = match &mut policy {
            EvalPolicy::Greedy(net, period) => {
                let period = (*period).max(1);
                net.embed_and_act(active.iter().map(|&i| &obs[i]), &mut emb, &mut greedy);
                for (&i, &a) in active.iter().zip(&greedy) {
                    if steps[i].is_multiple_of(period) {
                        held[i] = Action::from_index(a as usize).unwrap_or(Action::CRUISE);
                    }
                }
                active.iter().map(|&i| held[i]).collect()
            }
            EvalPolicy::Uniform { .. } => active
                .iter()
                .map(|_| {
                    Action::from_index(rng.random_range(0..Action::COUNT)).unwrap_or(Action::CRUISE)
                })
                .collect(),
            EvalPolicy::Fixed(a) => vec![*a; active.len()],
        };
        let mut still = Vec::with_capacity(active.len());
        for (&i, &a) in active.iter().zip(&actions) {
            let st = envs[i].step(a, &mut obs[i])?;
            returns[i] += st.reward.total;
            steps[i] += 1;
            if !st.done && max_steps.is_none_or(|m| steps[i] < m) {
                still.push(i);
            }
        }
        active = still;
    }
    Ok(returns)
}

#[cfg(test)]
mod tests;
