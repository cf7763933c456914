//! The single-process trainer: actors, replay and learner in one process, wired by channels.
//!
//! The same roles as the distributed service (DESIGN.md, "Services"), with crossbeam channels
//! and shared memory instead of gRPC; it is the embedded default until the services exist.
//!
//! - **Actors** (`actors` threads): each steps a [`VecEnv`] of `envs_per_actor` environments,
//!   encodes all observations in one batched forward pass (frozen encoder + Q head, no
//!   gradient), acts ε-greedily with its own ε (Ape-X spread, [`EpsilonConfig`]), and sends
//!   transitions — states as embeddings — in batches over a bounded channel. Transitions whose
//!   rule-based decision is "same lane & cruise" are kept 1 in `cruise_keep_every` (the paper
//!   keeps 1 in 2). Between steps an actor applies newer published weights.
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
//! [`EpsilonConfig`]: crate::ddqn::EpsilonConfig

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use crossbeam_channel::{RecvTimeoutError, Sender};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use pmp_common::action::Action;
use pmp_common::env::{Env, EnvConfig, Scenario, Step, VecEnv};
use pmp_common::grid::ContextGrid;
use pmp_replay::table::{Item, ReplayTable};

use crate::ddqn::{Batch, Ddqn, DdqnConfig, QNetwork, Weights};
use crate::encoder::EncoderConfig;
use crate::{Error, Result};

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
}

impl Default for LocalConfig {
    fn default() -> Self {
        LocalConfig {
            ddqn: DdqnConfig::default(),
            encoder: EncoderConfig::default(),
            env: EnvConfig::default(),
            actors: 2,
            envs_per_actor: 16,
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
        ];
        for (what, v) in positive {
            if v == 0 {
                return Err(Error::invalid(what, "must be at least 1"));
            }
        }
        if self.actor_threads < 1 || self.learner_threads < 1 {
            return Err(Error::invalid("local.actor_threads/learner_threads", "must be at least 1"));
        }
        if let Some(s) = self.max_seconds
            && !(s.is_finite() && s > 0.0)
        {
            return Err(Error::invalid("local.max_seconds", format!("must be positive, got {s}")));
        }
        if self.max_env_steps.is_none() && self.max_updates.is_none() && self.max_seconds.is_none() {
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

/// Mean loss and Q over one window of updates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LossWindow {
    /// Updates done at the end of the window.
    pub end_update: u64,
    /// Mean Huber loss.
    pub mean_loss: f64,
    /// Mean `Q_online(s, a)` of the sampled transitions.
    pub mean_q: f64,
}

/// Mean return over one window of finished episodes (exploration included).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ReturnWindow {
    /// Environment steps when the window closed.
    pub end_env_steps: u64,
    /// Episodes in the window.
    pub episodes: usize,
    /// Mean undiscounted return (sum of Algorithm 2's rewards).
    pub mean_return: f64,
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
}

/// Weights the learner publishes and actors read between steps.
struct Published {
    version: AtomicU64,
    weights: RwLock<Arc<Weights>>,
}

impl Published {
    fn publish(&self, w: Weights) -> Result<()> {
        let v = w.version;
        let mut slot = self.weights.write().map_err(|_| Error::invalid("weights", "publication lock poisoned"))?;
        *slot = Arc::new(w);
        drop(slot);
        self.version.store(v, Ordering::Release);
        Ok(())
    }

    fn latest(&self) -> Result<Arc<Weights>> {
        Ok(Arc::clone(&*self.weights.read().map_err(|_| Error::invalid("weights", "publication lock poisoned"))?))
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
    returns: Vec<f64>,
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
        EncoderSource::Checkpoint(dir) => Ddqn::with_imitation_encoder(&cfg.ddqn, dir, &cfg.encoder)?,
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
        encoder: ddqn.encoder_config().clone(),
    });
    let (tx, rx) = crossbeam_channel::bounded::<ActorBatch>(cfg.channel_capacity);
    let mut handles = Vec::with_capacity(cfg.actors);
    for i in 0..cfg.actors {
        let sh = Arc::clone(&shared);
        let tx = tx.clone();
        let h = std::thread::Builder::new()
            .name(format!("pmp-actor-{i}"))
            .spawn(move || {
                let r = actor_loop(i, &sh, tx);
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
    Ok(LocalReport { stats, ddqn: learner.ddqn })
}

fn join_actors(handles: Vec<std::thread::JoinHandle<Result<()>>>) -> Result<()> {
    let mut first: Option<Error> = None;
    for (i, h) in handles.into_iter().enumerate() {
        let r = match h.join() {
            Ok(r) => r,
            Err(panic) => {
                let msg = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "unknown panic".into());
                Err(Error::invalid(format!("actor {i}"), format!("panicked: {msg}")))
            }
        };
        if let Err(e) = r {
            tracing::error!(actor = i, error = %e, "actor failed");
            first.get_or_insert(e);
        }
    }
    first.map_or(Ok(()), Err)
}

/// One step waiting in an environment's n-step window.
struct Pending {
    embedding: Box<[f32]>,
    action: u8,
    reward: f32,
    /// Whether cruise sub-sampling keeps the transition that starts here.
    keep: bool,
}

/// `Σ_k γ^k r_k` over the window from its front.
fn discounted(window: &std::collections::VecDeque<Pending>, gamma: f64) -> f32 {
    let mut sum = 0.0f64;
    for p in window.iter().rev() {
        sum = f64::from(p.reward) + gamma * sum;
    }
    sum as f32
}

fn actor_loop(actor: usize, sh: &ActorShared, tx: Sender<ActorBatch>) -> Result<()> {
    let cfg = &sh.cfg;
    tch::set_num_threads(cfg.actor_threads);
    let seed = cfg.ddqn.seed.wrapping_add(0x9E37_79B9 * (actor as u64 + 1));
    let mut net = QNetwork::from_weights(&sh.encoder, sh.hidden, &*sh.published.latest()?)?;
    let mut venv = VecEnv::new(Arc::clone(&sh.scenario), cfg.env.clone(), cfg.envs_per_actor, seed)?;
    let n = venv.len();
    let dim = net.embedding_dim();
    let n_step = cfg.ddqn.n_step.max(1);
    let gamma = cfg.ddqn.gamma;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0xAC70);
    let (mut emb, mut greedy) = (Vec::with_capacity(n * dim), Vec::with_capacity(n));
    // Per environment, the last (up to n) steps whose transitions still wait for s_{t+n}.
    let mut windows: Vec<std::collections::VecDeque<Pending>> =
        (0..n).map(|_| std::collections::VecDeque::with_capacity(n_step + 1)).collect();
    let mut running_return = vec![0f64; n];
    let mut actions = vec![Action::CRUISE; n];
    let mut steps: Vec<Step> = Vec::with_capacity(n);
    let mut cruise_seen = 0u64;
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
        net.embed_and_act(venv.obs.iter(), &mut emb, &mut greedy);
        if emb.len() != n * dim || greedy.len() != n {
            return Err(Error::invalid("actor", format!("network gave {} values for {n} states", emb.len())));
        }
        // This step's s is s_{t+n} of the oldest step of a full window.
        for (i, w) in windows.iter_mut().enumerate() {
            if w.len() == n_step {
                let reward = discounted(w, gamma);
                if let Some(p) = w.pop_front()
                    && p.keep
                {
                    out.items.push(Item {
                        embedding: p.embedding,
                        action: p.action,
                        reward,
                        next_embedding: emb[i * dim..(i + 1) * dim].into(),
                        done: false,
                    });
                }
            }
        }
        let eps = cfg.ddqn.epsilon.epsilon(actor, cfg.actors, sh.global_steps.load(Ordering::Relaxed));
        for (i, a) in actions.iter_mut().enumerate() {
            let idx = if rng.random::<f64>() < eps { rng.random_range(0..Action::COUNT) } else { greedy[i] as usize };
            *a = Action::from_index(idx).unwrap_or(Action::CRUISE);
        }
        let version = net.version();
        venv.step(&actions, &mut steps)?;
        sh.global_steps.fetch_add(n as u64, Ordering::Relaxed);
        for (i, st) in steps.iter().enumerate() {
            running_return[i] += st.reward.total;
            let keep = if st.rule == Action::CRUISE {
                cruise_seen += 1;
                cruise_seen % u64::from(cfg.cruise_keep_every) == 0
            } else {
                true
            };
            if !keep {
                out.cruise_dropped += 1;
            }
            let w = &mut windows[i];
            w.push_back(Pending {
                embedding: emb[i * dim..(i + 1) * dim].into(),
                action: actions[i].index() as u8,
                reward: st.reward.total as f32,
                keep,
            });
            if st.done {
                // The track ended: no final observation exists, so every waiting transition
                // ends here with the rewards it has (s′ is unused under done).
                while !w.is_empty() {
                    let reward = discounted(w, gamma);
                    if let Some(p) = w.pop_front()
                        && p.keep
                    {
                        let next = p.embedding.clone();
                        out.items.push(Item { embedding: p.embedding, action: p.action, reward, next_embedding: next, done: true });
                    }
                }
                out.returns.push(running_return[i]);
                running_return[i] = 0.0;
            }
        }
        out.env_steps += n as u64;
        out.epsilon = eps;
        out.version = version;
        if out.items.len() >= cfg.send_batch {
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
    ddqn: Ddqn,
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
    win_loss: f64,
    win_q: f64,
    win_n: u64,
    loss_windows: Vec<LossWindow>,
    open_returns: Vec<f64>,
    return_windows: Vec<ReturnWindow>,
}

impl Learner {
    fn new(cfg: &LocalConfig, ddqn: Ddqn) -> Result<Learner> {
        let replay = ReplayTable::new(cfg.ddqn.replay_capacity, cfg.ddqn.seed)
            .map_err(|e| Error::invalid("ddqn.replay_capacity", e.to_string()))?;
        let batch = Batch::new(ddqn.embedding_dim());
        Ok(Learner {
            cfg: cfg.clone(),
            ddqn,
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
            win_loss: 0.0,
            win_q: 0.0,
            win_n: 0,
            loss_windows: Vec::new(),
            open_returns: Vec::new(),
            return_windows: Vec::new(),
        })
    }

    fn budget_reached(&self) -> Option<&'static str> {
        if self.cfg.max_env_steps.is_some_and(|m| self.env_steps >= m) {
            Some("env_steps")
        } else if self.cfg.max_updates.is_some_and(|m| self.ddqn.version() >= m) {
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
                tracing::info!(env_steps = self.env_steps, replay = self.replay.len(), "learning starts");
            }
            let owed = self.learn_start.is_some_and(|(_, s0)| {
                (self.ddqn.version() as f64) < self.cfg.ddqn.updates_per_step * (self.env_steps - s0) as f64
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
        let dim = self.ddqn.embedding_dim();
        for item in msg.items {
            if item.embedding.len() != dim || item.next_embedding.len() != dim {
                return Err(Error::invalid(
                    format!("actor {}", msg.actor),
                    format!("sent an embedding of {} values, the model takes {dim}", item.embedding.len()),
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
        let lag = self.ddqn.version().saturating_sub(msg.version);
        self.lag_sum += lag as f64;
        self.lag_n += 1;
        self.lag_max = self.lag_max.max(lag);
        for r in msg.returns {
            self.episodes += 1;
            self.open_returns.push(r);
            if self.open_returns.len() >= self.cfg.return_window {
                let n = self.open_returns.len();
                let mean_return = self.open_returns.iter().sum::<f64>() / n as f64;
                self.return_windows.push(ReturnWindow { end_env_steps: self.env_steps, episodes: n, mean_return });
                self.open_returns.clear();
            }
        }
        Ok(())
    }

    fn update_once(&mut self, published: &Published, progress: &mut dyn FnMut(&LocalProgress)) -> Result<()> {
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
        let s = self.ddqn.update(&self.batch)?;
        self.win_loss += s.loss;
        self.win_q += s.mean_q;
        self.win_n += 1;
        let v = self.ddqn.version();
        if v.is_multiple_of(self.cfg.publish_every) {
            published.publish(self.ddqn.head_weights())?;
        }
        if self.win_n >= self.cfg.loss_window {
            let n = self.win_n as f64;
            self.loss_windows.push(LossWindow { end_update: v, mean_loss: self.win_loss / n, mean_q: self.win_q / n });
            self.win_loss = 0.0;
            self.win_q = 0.0;
            self.win_n = 0;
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
                if dt > 0.0 { self.ddqn.version() as f64 / dt } else { 0.0 }
            }
            None => 0.0,
        }
    }

    fn lag(&self) -> LagStats {
        LagStats { mean: if self.lag_n == 0 { 0.0 } else { self.lag_sum / self.lag_n as f64 }, max: self.lag_max }
    }

    fn progress(&self) -> LocalProgress {
        let elapsed_s = self.start.elapsed().as_secs_f64();
        LocalProgress {
            elapsed_s,
            env_steps: self.env_steps,
            transitions: self.transitions,
            updates: self.ddqn.version(),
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
            updates: self.ddqn.version(),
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
    /// Greedy with respect to a Q network.
    Greedy(&'a mut QNetwork),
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
    let mut envs: Vec<Env> = (0..n).map(|_| Env::new(Arc::clone(scenario), env_cfg.clone())).collect();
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
    while !active.is_empty() {
        let actions: Vec<Action> = match &mut policy {
            EvalPolicy::Greedy(net) => {
                net.embed_and_act(active.iter().map(|&i| &obs[i]), &mut emb, &mut greedy);
                greedy.iter().map(|&a| Action::from_index(a as usize).unwrap_or(Action::CRUISE)).collect()
            }
            EvalPolicy::Uniform { .. } => active
                .iter()
                .map(|_| Action::from_index(rng.random_range(0..Action::COUNT)).unwrap_or(Action::CRUISE))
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
mod tests {
    use super::*;
    use pmp_common::action::ActionConfig;
    use pmp_common::labels::LabelConfig;
    use pmp_common::ngsim::{self, ParseOptions};
    use pmp_common::predict::{ConstantVelocity, PredictionCache};

    fn real_scenario() -> Arc<Scenario> {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/ngsim/us101-0750-0805-subset.csv.gz");
        let (ds, _) = ngsim::load_one(&[path], &ParseOptions::default()).unwrap();
        let preds = PredictionCache::build(&ds, &ConstantVelocity::default()).unwrap();
        Arc::new(Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default()).unwrap())
    }

    /// The real excerpt with every track cut into pieces of `len` frames, each its own
    /// vehicle: episodes of `len − 30` steps that all start on the logged state, in unchanged
    /// traffic (pieces of one vehicle never share a frame).
    fn chunked_scenario(len: u32) -> Arc<Scenario> {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/ngsim/us101-0750-0805-subset.csv.gz");
        let (groups, mut report) = ngsim::read_rows(&[path], &ParseOptions::default()).unwrap();
        assert_eq!(groups.len(), 1);
        let ((loc, origin), mut rows) = groups.into_iter().next().unwrap();
        let mut first = std::collections::HashMap::new();
        for r in &rows {
            let f = first.entry(r.vehicle).or_insert(r.frame);
            *f = (*f).min(r.frame);
        }
        for r in &mut rows {
            let piece = (r.frame - first[&r.vehicle]) / len;
            r.vehicle = r.vehicle * 1000 + piece;
        }
        let ds = ngsim::Dataset::from_rows(loc, origin, rows, &mut report, false).unwrap();
        let preds = PredictionCache::build(&ds, &ConstantVelocity::default()).unwrap();
        Arc::new(Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default()).unwrap())
    }

    fn mean_se(x: &[f64]) -> (f64, f64) {
        let n = x.len() as f64;
        let m = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0);
        (m, (var / n).sqrt())
    }

    fn envf(k: &str, d: f64) -> f64 {
        std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d)
    }

    fn learning_config() -> LocalConfig {
        let ddqn = DdqnConfig {
            lr: std::env::var("PMP_LR").ok().and_then(|v| v.parse().ok()).unwrap_or(1e-3),
            hidden: [envf("PMP_H", 64.0) as i64, envf("PMP_H", 64.0) as i64],
            min_replay: 2_000,
            updates_per_step: std::env::var("PMP_UPS").ok().and_then(|v| v.parse().ok()).unwrap_or(0.1),
            target_update_period: envf("PMP_TUP", 250.0) as u64,
            gamma: envf("PMP_GAMMA", 0.95),
            reward_scale: envf("PMP_RS", 0.1),
            epsilon: crate::ddqn::EpsilonConfig {
                decay_steps: envf("PMP_DECAY", 20_000.0) as u64,
                end: envf("PMP_EPS_END", 0.05),
                apex_spread: envf("PMP_APEX", 1.0) > 0.5,
                ..Default::default()
            },
            seed: envf("PMP_SEED", 7.0) as u64,
            n_step: envf("PMP_NSTEP", 1.0) as usize,
            ..DdqnConfig::default()
        };
        let mut env = EnvConfig::default();
        let k = envf("PMP_DPHI", 1.0);
        for v in env.actions.dphi.iter_mut() {
            *v *= k;
        }
        let k = envf("PMP_DV", 1.0);
        for v in env.actions.dv.iter_mut() {
            *v *= k;
        }
        LocalConfig {
            ddqn,
            env,
            encoder: EncoderConfig { embedding: envf("PMP_EMB", 64.0) as i64, ..EncoderConfig::default() },
            actors: 2,
            envs_per_actor: 16,
            max_updates: Some(std::env::var("PMP_UPDATES").ok().and_then(|v| v.parse().ok()).unwrap_or(3_000)),
            max_seconds: Some(120.0),
            loss_window: 250,
            ..LocalConfig::default()
        }
    }

    #[test]
    fn ddqn_learns_to_beat_a_random_policy_on_real_traffic() {
        let t0 = Instant::now();
        let chunk = envf("PMP_CHUNK", 0.0) as u32;
        let sc = if chunk > 0 { chunked_scenario(chunk) } else { real_scenario() };
        eprintln!("scenario: {} episodes, {:.1}s", sc.episodes().len(), t0.elapsed().as_secs_f64());
        let cfg = learning_config();
        let mut seen = 0;
        let report = run(&cfg, Arc::clone(&sc), EncoderSource::Random { seed: 11 }, &mut |p| {
            seen += 1;
            eprintln!(
                "{:>6.1}s steps {:>7} updates {:>5} loss {:?} return {:?} eps {:?} lag {:?} ({:.0} upd/s, {:.0} steps/s)",
                p.elapsed_s,
                p.env_steps,
                p.updates,
                p.loss.map(|l| (l.mean_loss, l.mean_q)),
                p.returns.map(|r| r.mean_return),
                p.epsilon,
                p.policy_lag,
                p.updates_per_s,
                p.steps_per_s
            );
        })
        .unwrap();
        let st = &report.stats;
        eprintln!("train {:.1}s: {st:?}", t0.elapsed().as_secs_f64());
        assert!(seen > 0);

        let all = sc.episodes();
        let eps: Vec<u32> = all.iter().copied().step_by((all.len() / 200).max(1)).take(200).collect();
        let mut net = report.ddqn.inference_network().unwrap();
        let trained = episode_returns(&sc, &cfg.env, &eps, Some(300), EvalPolicy::Greedy(&mut net)).unwrap();
        {
            let mut hist = [0usize; 20];
            let mut probe = Env::new(Arc::clone(&sc), cfg.env.clone());
            let mut g = ContextGrid::new();
            for &ep in &eps {
                probe.reset(ep, &mut g).unwrap();
                let (mut e, mut a) = (Vec::new(), Vec::new());
                net.embed_and_act(std::iter::once(&g), &mut e, &mut a);
                hist[a[0] as usize] += 1;
            }
            eprintln!("greedy first actions: {hist:?}");
            let grids: Vec<ContextGrid> = eps.iter().map(|&ep| { let mut g = ContextGrid::new(); probe.reset(ep, &mut g).unwrap(); g }).collect();
            let (_, q) = net.forward(grids.iter());
            let qm = q.mean_dim(0, false, tch::Kind::Float);
            let qs = q.std_dim(0, true, false);
            let mut v = vec![0f32; 20];
            qm.copy_data(&mut v, 20);
            let mut sd = vec![0f32; 20];
            qs.copy_data(&mut sd, 20);
            eprintln!("mean Q at start states: {:?}", v.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>());
            eprintln!("sd   Q at start states: {:?}", sd.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>());
        }
        let random = episode_returns(&sc, &cfg.env, &eps, Some(300), EvalPolicy::Uniform { seed: 5 }).unwrap();
        let cruise = episode_returns(&sc, &cfg.env, &eps, Some(300), EvalPolicy::Fixed(Action::CRUISE)).unwrap();
        let (mt, set) = mean_se(&trained);
        let (mr, ser) = mean_se(&random);
        let (mc, sec) = mean_se(&cruise);
        let diff: Vec<f64> = trained.iter().zip(&random).map(|(a, b)| a - b).collect();
        let (md, sed) = mean_se(&diff);
        eprintln!(
            "returns over {} episodes: trained {mt:.1} ± {set:.1}, random {mr:.1} ± {ser:.1}, cruise {mc:.1} ± {sec:.1}; paired difference {md:.1} ± {sed:.1} ({:.1} s.e.)",
            eps.len(),
            md / sed
        );
        let first = st.loss_windows.first().unwrap();
        let last = st.loss_windows.last().unwrap();
        eprintln!("loss first window {:.4}, last window {:.4}; total {:.1}s", first.mean_loss, last.mean_loss, t0.elapsed().as_secs_f64());
        assert!(md > 5.0 * sed, "trained {mt:.1} vs random {mr:.1}: difference {md:.1} ± {sed:.1}");
        assert!(last.mean_loss < first.mean_loss, "loss {first:?} → {last:?}");
    }

    #[test]
    #[ignore = "exploration, run by hand"]
    fn explore_returns() {
        let sc = real_scenario();
        let eps: Vec<u32> = sc.episodes().into_iter().step_by(7).take(40).collect();
        let env = EnvConfig::default();
        for (name, p) in [
            ("uniform", EvalPolicy::Uniform { seed: 1 }),
            ("cruise", EvalPolicy::Fixed(Action::CRUISE)),
        ] {
            let t = Instant::now();
            let r = episode_returns(&sc, &env, &eps, Some(300), p).unwrap();
            let (m, se) = mean_se(&r);
            println!("{name}: mean {m:.1} ± {se:.1} ({:.2}s)", t.elapsed().as_secs_f64());
        }
    }
}
