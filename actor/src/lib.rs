//! The actor service: the actor–learner core's actor step ([`pmp_model::core::Rollout`], the
//! same one the in-process trainer runs) plus gRPC. It drives episodes leased from the
//! learner, encodes their context grids in one batched forward pass, acts ε-greedily on the
//! run's one schedule (over all actors' environment steps, as the learner counts them in its
//! lease answers plus this actor's own since; Ape-X spread of the final ε), and streams
//! cruise-subsampled n-step transitions to the replay server.
//!
//! Three parts run concurrently:
//!
//! - the **environment thread** (libtorch runs here): leases episodes ahead of need, steps
//!   the rollout, completes leases with their episode returns, and hands full batches to the
//!   sender (a bounded channel: a replay that rate-limits slows the actor);
//! - the **sender** task: one `Insert` stream, batches numbered 1, 2, … per stream id, at most
//!   `max_in_flight` unacknowledged; when the stream breaks (replay restart) it reconnects
//!   with backoff and resends every unacknowledged batch with its sequence number, so the
//!   replay stores each batch exactly once;
//! - the **weights** task: a `SubscribeWeights` stream (the encoder once, then head-only
//!   versions), reassembled from chunks; it resubscribes with backoff after the learner
//!   restarts. The environment thread applies a newer version between steps; the policy lag
//!   (versions announced minus version acted with) is a metric.
//!
//! Rooms: this file (configuration, metrics, shared state, [`spawn`]), `env_loop.rs` (the
//! environment thread), `streams.rs` (the weights and insert streams).
//!
//! The stream id sent to the replay is `ID#START_MS`, so a restarted actor with the same
//! `--id` starts a fresh sequence instead of colliding with its predecessor's.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use pmp_proto::auth::Transport;
use serde::{Deserialize, Serialize};

use pmp_common::env::Scenario;
use pmp_model::core::{ActorSettings, Rollout};
use pmp_model::data::{DataSource, DatasetName};
use pmp_model::ddqn::{QNetwork, Weights};
use pmp_model::wire;
use pmp_proto::client::Backoff;
use pmp_proto::metrics::{Counter, Gauge, Registry};
use pmp_proto::v1::learner_client::LearnerClient;
use pmp_proto::v1::replay_client::ReplayClient;
use pmp_proto::v1::{
    CompleteLeaseRequest, EpisodeResult, InsertBatch, Lease, LeaseRequest, RegisterRequest,
    StatusRequest, Transition, WeightsRequest,
};

mod env_loop;
mod streams;

use env_loop::EnvLoop;
use streams::{sender_task, weights_task};

/// Errors of an actor.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// A setting is out of range.
    #[error("actor config: {0}")]
    Config(String),
    /// The learner or replay could not be reached or refused a call.
    #[error("{rpc}: {message}")]
    Rpc {
        /// The call.
        rpc: &'static str,
        /// What happened.
        message: String,
    },
    /// The model, data or environment failed.
    #[error(transparent)]
    Model(#[from] pmp_model::Error),
    /// The environment failed.
    #[error(transparent)]
    Common(#[from] pmp_common::Error),
    /// Binding the metrics endpoint failed.
    #[error(transparent)]
    Serve(#[from] pmp_proto::serve::ServeError),
}

type Result<T, E = ActorError> = std::result::Result<T, E>;

/// Settings of an actor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorConfig {
    /// Actor id (registration key). Default `HOSTNAME-PID`.
    pub id: String,
    /// Replay server address. Default `http://127.0.0.1:50051`.
    pub replay: String,
    /// Learner address. Default `http://127.0.0.1:50052`.
    pub learner: String,
    /// Environments stepped together. Default 16.
    pub envs: usize,
    /// Prometheus listen address (`None`: none). Default none.
    pub metrics_listen: Option<String>,
    /// Unacknowledged insert batches at most. Default 8.
    pub max_in_flight: usize,
    /// How long the replay's rate limiter may hold one batch, ms. Default 60 000.
    pub insert_timeout_ms: u32,
    /// Stop after this many environment steps (benchmarks, tests). Default none.
    pub max_env_steps: Option<u64>,
    /// libtorch threads. Default 1.
    pub threads: i32,
    /// Seed of exploration. Default 0 (mixed with the actor index).
    pub seed: u64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        ActorConfig {
            id: default_id(),
            replay: "http://127.0.0.1:50051".into(),
            learner: "http://127.0.0.1:50052".into(),
            envs: 16,
            metrics_listen: None,
            max_in_flight: 8,
            insert_timeout_ms: 60_000,
            max_env_steps: None,
            threads: 1,
            seed: 0,
        }
    }
}

/// `HOSTNAME-PID`.
pub fn default_id() -> String {
    let host = std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "actor".into());
    format!("{host}-{}", std::process::id())
}

/// What an actor did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ActorReport {
    /// Index the learner gave it.
    pub index: u32,
    /// Environment steps.
    pub env_steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Transitions acknowledged by the replay.
    pub transitions_acked: u64,
    /// Transitions dropped by cruise sub-sampling.
    pub cruise_dropped: u64,
    /// Weights versions applied.
    pub weights_applied: u64,
    /// Version acted with at the end.
    pub final_version: u64,
    /// Reconnections of the insert stream.
    pub insert_reconnects: u64,
    /// Resubscriptions of the weights stream.
    pub weights_reconnects: u64,
    /// Mean policy lag over steps (announced − acted-with version).
    pub mean_policy_lag: f64,
    /// Seconds of the run.
    pub elapsed_s: f64,
    /// Why it stopped: `finished`, `max_env_steps` or `shutdown`.
    pub stopped_by: String,
}

#[derive(Clone)]
struct Metrics {
    env_steps: Counter,
    episodes: Counter,
    sent: Counter,
    acked: Counter,
    cruise_dropped: Counter,
    weights_version: Gauge,
    announced_version: Gauge,
    policy_lag: Gauge,
    in_flight: Gauge,
    epsilon: Gauge,
    insert_reconnects: Counter,
    weights_reconnects: Counter,
    leases: Counter,
}

impl Metrics {
    fn new(r: &Registry) -> Metrics {
        Metrics {
            env_steps: r.counter("pmp_actor_env_steps_total", "Environment steps."),
            episodes: r.counter("pmp_actor_episodes_total", "Episodes finished."),
            sent: r.counter(
                "pmp_actor_transitions_sent_total",
                "Transitions handed to the insert stream.",
            ),
            acked: r.counter(
                "pmp_actor_transitions_acked_total",
                "Transitions acknowledged by the replay.",
            ),
            cruise_dropped: r.counter(
                "pmp_actor_cruise_dropped_total",
                "Cruise transitions dropped by sub-sampling.",
            ),
            weights_version: r.gauge("pmp_actor_weights_version", "Weights version acted with."),
            announced_version: r
                .gauge("pmp_actor_announced_version", "Newest weights version received."),
            policy_lag: r.gauge("pmp_actor_policy_lag", "Announced minus acted-with version."),
            in_flight: r.gauge("pmp_actor_insert_in_flight", "Unacknowledged insert batches."),
            epsilon: r.gauge("pmp_actor_epsilon", "Current ε."),
            insert_reconnects: r
                .counter("pmp_actor_insert_reconnects_total", "Insert stream reconnections."),
            weights_reconnects: r
                .counter("pmp_actor_weights_reconnects_total", "Weights stream resubscriptions."),
            leases: r.counter("pmp_actor_leases_total", "Leases granted."),
        }
    }
}

/// Weights received and not yet applied.
#[derive(Default)]
struct Inbox {
    full: Option<Weights>,
    head: Option<Weights>,
}

/// Longest a stopping actor takes before its watchdog ends the process.
pub const SHUTDOWN_LIMIT: Duration = Duration::from_secs(15);

struct Shared {
    cfg: ActorConfig,
    stop: AtomicBool,
    /// Set by the environment loop when the learner says the curriculum is over: batches
    /// still in flight are of no use then, and a replay whose learner stopped sampling may
    /// hold them back until their timeout, so the sender does not wait for them.
    finished: AtomicBool,
    /// Shutdown progress, for the watchdog's message.
    stage: std::sync::atomic::AtomicU8,
    inbox: Mutex<Inbox>,
    announced: AtomicU64,
    metrics: Metrics,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn rpc(rpc: &'static str) -> impl Fn(tonic::Status) -> ActorError {
    move |s| ActorError::Rpc { rpc, message: format!("{:?}: {}", s.code(), s.message()) }
}

/// Calls `f` until it succeeds, retrying UNAVAILABLE and transport errors with backoff (a
/// restarting server), at most `attempts` times.
async fn retry<T, F, Fut>(
    name: &'static str,
    attempts: u32,
    stop: &AtomicBool,
    mut f: F,
) -> Result<T>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = std::result::Result<T, tonic::Status>>,
{
    let b = Backoff::default();
    let mut n = 0;
    loop {
        match f().await {
            Ok(v) => return Ok(v),
            Err(s)
                if matches!(
                    s.code(),
                    tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Cancelled
                ) && n + 1 < attempts
                    && !stop.load(Ordering::Acquire) =>
            {
                n += 1;
                tracing::debug!(rpc = name, attempt = n, status = %s.message(), "retrying");
                tokio::time::sleep(b.delay(n)).await;
            }
            Err(s) => return Err(rpc(name)(s)),
        }
    }
}

fn learner_client(addr: &str) -> Result<LearnerClient<Transport>> {
    let ch = pmp_proto::client::endpoint(addr)
        .map_err(|e| ActorError::Config(e.to_string()))?
        .connect_lazy();
    Ok(LearnerClient::new(pmp_proto::auth::transport(ch))
        .max_decoding_message_size(pmp_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(pmp_proto::MAX_MESSAGE_BYTES))
}

fn replay_client(addr: &str) -> Result<ReplayClient<Transport>> {
    let ch = pmp_proto::client::endpoint(addr)
        .map_err(|e| ActorError::Config(e.to_string()))?
        .connect_lazy();
    Ok(ReplayClient::new(pmp_proto::auth::transport(ch))
        .max_decoding_message_size(pmp_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(pmp_proto::MAX_MESSAGE_BYTES))
}

/// A running actor's metrics address (when enabled) and its result.
#[derive(Debug)]
pub struct ActorHandle {
    /// Metrics endpoint.
    pub metrics_addr: Option<SocketAddr>,
    stop: Arc<AtomicBool>,
    task: tokio::task::JoinHandle<Result<ActorReport>>,
}

impl ActorHandle {
    /// Asks the actor to stop (it flushes what it has) and waits.
    pub async fn shutdown(self) -> Result<ActorReport> {
        self.stop.store(true, Ordering::Release);
        self.wait().await
    }

    /// Waits for the actor to end (curriculum finished, step budget, signal).
    pub async fn wait(self) -> Result<ActorReport> {
        self.task.await.map_err(|e| ActorError::Config(format!("actor task failed: {e}")))?
    }

    /// The stop flag (set it to stop the actor).
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.stop)
    }
}

/// Starts an actor on the current tokio runtime: registers with the learner (waiting for it
/// with backoff), then runs until the curriculum is finished, its step budget is spent, or
/// it is stopped (with `on_signal`, also on SIGTERM / Ctrl-C).
pub async fn spawn(
    cfg: ActorConfig,
    data: Arc<DataSource>,
    on_signal: bool,
) -> Result<ActorHandle> {
    if cfg.id.is_empty() || cfg.id.len() > 100 {
        return Err(ActorError::Config(format!("id must have 1..=100 bytes, got `{}`", cfg.id)));
    }
    if cfg.envs == 0 || cfg.envs > 4096 {
        return Err(ActorError::Config(format!("envs must lie in 1..=4096, got {}", cfg.envs)));
    }
    let registry = Registry::new();
    let metrics = Metrics::new(&registry);
    let metrics_addr = match &cfg.metrics_listen {
        Some(m) => {
            let (l, a) = pmp_proto::serve::bind(m).await?;
            tokio::spawn(pmp_proto::metrics::serve(l, registry.clone(), std::future::pending()));
            Some(a)
        }
        None => None,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let sh = Arc::new(Shared {
        cfg: cfg.clone(),
        stop: AtomicBool::new(false),
        finished: AtomicBool::new(false),
        stage: std::sync::atomic::AtomicU8::new(0),
        inbox: Mutex::new(Inbox::default()),
        announced: AtomicU64::new(0),
        metrics,
    });
    let learner = learner_client(&cfg.learner)?;
    let replay = replay_client(&cfg.replay)?;
    let stop_outer = Arc::clone(&stop);
    let task = tokio::spawn(async move {
        // Propagate the outer stop flag (and signals) into the shared one.
        {
            let (sh, stop) = (Arc::clone(&sh), Arc::clone(&stop_outer));
            let mut status_client = learner.clone();
            tokio::spawn(async move {
                let watch = async {
                    while !stop.load(Ordering::Acquire) && !sh.stop.load(Ordering::Acquire) {
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                };
                if on_signal {
                    tokio::select! { _ = watch => {}, _ = pmp_proto::serve::shutdown_signal() => {} }
                } else {
                    watch.await;
                }
                sh.stop.store(true, Ordering::Release);
                // Stopped after the learner ended the curriculum (`pmp local` stops its actors
                // then): the batches in flight are of no use, and the replay, no longer
                // sampled, may hold them back, so the sender need not wait for them.
                if !sh.finished.load(Ordering::Acquire) {
                    let ask = status_client.status(StatusRequest {});
                    if let Ok(Ok(s)) = tokio::time::timeout(Duration::from_secs(1), ask).await
                        && s.into_inner().finished
                    {
                        sh.finished.store(true, Ordering::Release);
                    }
                }
                // A watchdog for the process (`on_signal`: the `pmp actor` command): whatever
                // a peer does, a stopping actor is gone within SHUTDOWN_LIMIT (what was not
                // acknowledged by then is reported and dropped).
                let stage = Arc::clone(&sh);
                on_signal.then(|| std::thread::spawn(move || {
                    std::thread::sleep(SHUTDOWN_LIMIT);
                    tracing::warn!(
                        stage = stage.stage.load(Ordering::Acquire),
                        limit_s = SHUTDOWN_LIMIT.as_secs(),
                        "shutdown did not finish in time (stage 0: environments, 1: insert stream, 2: weights stream, 3: done); exiting"
                    );
                    std::process::exit(0);
                }));
            });
        }
        let reg = RegisterRequest { actor_id: cfg.id.clone(), envs: cfg.envs as u32 };
        let reg = retry("Register", 600, &sh.stop, || {
            let mut c = learner.clone();
            let r = reg.clone();
            async move { c.register(r).await }
        })
        .await?
        .into_inner();
        let settings = reg
            .settings
            .as_ref()
            .ok_or_else(|| "RegisterResponse.settings is missing".to_string())
            .and_then(|p| ActorSettings::from_proto(p).map_err(|e| e.to_string()))
            .map_err(|e| ActorError::Config(format!("the learner's settings: {e}")))?;
        tracing::info!(id = %cfg.id, index = reg.actor_index, epsilon = reg.epsilon, "registered with the learner");
        let stream_id = format!("{}#{}", cfg.id, stream_nonce());
        let weights = tokio::spawn(weights_task(Arc::clone(&sh), learner.clone(), cfg.id.clone()));
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let sender = tokio::spawn(sender_task(Arc::clone(&sh), replay, stream_id, rx));
        let env_loop = EnvLoop {
            sh: Arc::clone(&sh),
            settings,
            index: reg.actor_index,
            data,
            rt: tokio::runtime::Handle::current(),
            learner,
            out: tx,
        };
        let sh_env = Arc::clone(&sh);
        let report = tokio::task::spawn_blocking(move || {
            let r = env_loop.run();
            if r.is_err() {
                sh_env.stop.store(true, Ordering::Release);
            }
            r
        })
        .await
        .map_err(|e| ActorError::Config(format!("environment thread failed: {e}")))?;
        // The sender drains what is left (its input is closed now), then the weights task ends.
        sh.stage.store(1, Ordering::Release);
        tracing::debug!("environments stopped; draining the insert stream");
        let (acked, reconnects) = sender.await.unwrap_or((0, 0));
        sh.stop.store(true, Ordering::Release);
        sh.stage.store(2, Ordering::Release);
        tracing::debug!("insert stream closed; ending the weights stream");
        let _ = weights.await;
        sh.stage.store(3, Ordering::Release);
        let mut report = report?;
        report.transitions_acked = acked;
        report.insert_reconnects = reconnects;
        report.weights_reconnects = sh.metrics.weights_reconnects.get();
        tracing::info!(?report, "actor finished");
        Ok(report)
    });
    Ok(ActorHandle { metrics_addr, stop, task })
}

/// 128 unpredictable bits in hex: the secret part of the insert stream's id. The replay keeps
/// a stream's sequence by id and shows only the id's first characters, so another client
/// cannot send batches on this actor's stream and make its real ones look like duplicates.
fn stream_nonce() -> String {
    use std::hash::{BuildHasher, Hasher};
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    // RandomState is keyed from the operating system's random source.
    let word = |salt: u64| {
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u128(t);
        h.write_u64(salt);
        h.write_u32(std::process::id());
        h.finish()
    };
    format!("{:016x}{:016x}", word(1), word(2))
}
