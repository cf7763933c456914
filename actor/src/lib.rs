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
//! The stream id sent to the replay is `ID#START_MS`, so a restarted actor with the same
//! `--id` starts a fresh sequence instead of colliding with its predecessor's.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tonic::transport::Channel;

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
    CompleteLeaseRequest, EpisodeResult, InsertBatch, LeaseRequest, RegisterRequest, Transition,
    WeightsRequest,
};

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

fn learner_client(addr: &str) -> Result<LearnerClient<Channel>> {
    let ch = pmp_proto::client::endpoint(addr)
        .map_err(|e| ActorError::Config(e.to_string()))?
        .connect_lazy();
    Ok(LearnerClient::new(ch)
        .max_decoding_message_size(pmp_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(pmp_proto::MAX_MESSAGE_BYTES))
}

fn replay_client(addr: &str) -> Result<ReplayClient<Channel>> {
    let ch = pmp_proto::client::endpoint(addr)
        .map_err(|e| ActorError::Config(e.to_string()))?
        .connect_lazy();
    Ok(ReplayClient::new(ch)
        .max_decoding_message_size(pmp_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(pmp_proto::MAX_MESSAGE_BYTES))
}

/// Follows the weights stream into the inbox until stopped.
async fn weights_task(sh: Arc<Shared>, mut client: LearnerClient<Channel>, actor_id: String) {
    let b = Backoff::default();
    let mut failures = 0u32;
    let mut have_encoder = false;
    while !sh.stop.load(Ordering::Acquire) {
        let req = WeightsRequest {
            after_version: sh.announced.load(Ordering::Acquire),
            include_encoder: !have_encoder,
            actor_id: actor_id.clone(),
        };
        let mut stream = match client.subscribe_weights(req).await {
            Ok(s) => s.into_inner(),
            Err(e) => {
                failures += 1;
                tracing::debug!(status = %e.message(), "weights subscription failed; retrying");
                tokio::time::sleep(b.delay(failures.min(8))).await;
                continue;
            }
        };
        let mut buf: Vec<u8> = Vec::new();
        loop {
            // Checked on every message too: while the learner publishes faster than the
            // tick below, the tick never fires.
            if sh.stop.load(Ordering::Acquire) {
                return;
            }
            let msg = tokio::select! {
                m = stream.message() => m,
                _ = tokio::time::sleep(Duration::from_millis(500)) => continue,
            };
            match msg {
                Ok(Some(c)) => {
                    failures = 0;
                    if c.offset == 0 {
                        buf.clear();
                    }
                    if c.offset as usize != buf.len() {
                        tracing::warn!(
                            offset = c.offset,
                            have = buf.len(),
                            "weights chunk out of order; resubscribing"
                        );
                        break;
                    }
                    buf.extend_from_slice(&c.data);
                    if c.last {
                        match wire::weights_from_safetensors(&buf) {
                            Ok(mut w) => {
                                w.version = c.version;
                                sh.announced.fetch_max(c.version, Ordering::AcqRel);
                                sh.metrics.announced_version.set(c.version as f64);
                                let mut inbox = lock(&sh.inbox);
                                if c.includes_encoder {
                                    have_encoder = true;
                                    inbox.full = Some(w);
                                    inbox.head = None;
                                } else {
                                    inbox.head = Some(w);
                                }
                            }
                            Err(e) => tracing::error!(error = %e, "undecodable weights"),
                        }
                        buf.clear();
                    }
                }
                Ok(None) | Err(_) => break,
            }
        }
        if sh.stop.load(Ordering::Acquire) {
            return;
        }
        sh.metrics.weights_reconnects.inc();
        failures += 1;
        tokio::time::sleep(b.delay(failures.min(8))).await;
    }
}

/// Streams batches to the replay with exactly-once retries; returns transitions acknowledged
/// and reconnections.
async fn sender_task(
    sh: Arc<Shared>,
    mut client: ReplayClient<Channel>,
    stream_id: String,
    mut rx: tokio::sync::mpsc::Receiver<(u32, Vec<Transition>)>,
) -> (u64, u64) {
    let b = Backoff::default();
    let mut unacked: VecDeque<InsertBatch> = VecDeque::new();
    let mut next_seq = 1u64;
    let (mut acked, mut reconnects, mut failures) = (0u64, 0u64, 0u32);
    let mut input_open = true;
    let max_in_flight = sh.cfg.max_in_flight.max(1);
    let mut drain_deadline: Option<Instant> = None;
    loop {
        if !input_open && unacked.is_empty() {
            return (acked, reconnects);
        }
        if !input_open || sh.stop.load(Ordering::Acquire) {
            // Shutting down: a few seconds to deliver what is in flight, then give up.
            let d = *drain_deadline.get_or_insert_with(|| Instant::now() + Duration::from_secs(5));
            if Instant::now() >= d {
                tracing::warn!(
                    unacked = unacked.len(),
                    "insert batches not acknowledged at shutdown"
                );
                return (acked, reconnects);
            }
        }
        let (req_tx, req_rx) = tokio::sync::mpsc::channel::<InsertBatch>(max_in_flight + 1);
        let mut acks = match client
            .insert(tokio_stream::wrappers::ReceiverStream::new(req_rx))
            .await
        {
            Ok(r) => r.into_inner(),
            Err(e) => {
                failures += 1;
                tracing::debug!(status = %e.message(), "insert stream failed to open; retrying");
                tokio::time::sleep(b.delay(failures.min(8))).await;
                continue;
            }
        };
        for batch in &unacked {
            if req_tx.send(batch.clone()).await.is_err() {
                break;
            }
        }
        let broken = loop {
            sh.metrics.in_flight.set(unacked.len() as f64);
            if !input_open && unacked.is_empty() {
                return (acked, reconnects);
            }
            tokio::select! {
                next = rx.recv(), if input_open && unacked.len() < max_in_flight => match next {
                    Some((phase, transitions)) => {
                        let batch = InsertBatch {
                            actor_id: stream_id.clone(),
                            sequence: next_seq,
                            phase,
                            transitions,
                            timeout_ms: sh.cfg.insert_timeout_ms,
                        };
                        next_seq += 1;
                        unacked.push_back(batch.clone());
                        if req_tx.send(batch).await.is_err() {
                            break true;
                        }
                    }
                    None => input_open = false,
                },
                _ = tokio::time::sleep(Duration::from_millis(200)), if !input_open || sh.stop.load(Ordering::Acquire) => {
                    let d = *drain_deadline.get_or_insert_with(|| Instant::now() + Duration::from_secs(5));
                    if Instant::now() >= d {
                        tracing::warn!(unacked = unacked.len(), "insert batches not acknowledged at shutdown");
                        return (acked, reconnects);
                    }
                },
                ack = acks.message() => match ack {
                    Ok(Some(a)) => {
                        failures = 0;
                        while unacked.front().is_some_and(|b| b.sequence <= a.sequence) {
                            if let Some(b) = unacked.pop_front() {
                                let n = b.transitions.len() as u64;
                                acked += n;
                                sh.metrics.acked.add(n);
                            }
                        }
                    }
                    Ok(None) => break true,
                    Err(e) => {
                        if e.code() == tonic::Code::InvalidArgument {
                            // A batch the replay refuses would be refused forever.
                            tracing::error!(status = %e.message(), "replay refused a batch; dropping it");
                            unacked.pop_front();
                        } else {
                            tracing::warn!(code = ?e.code(), status = %e.message(), "insert stream broke; reconnecting");
                        }
                        break true;
                    }
                },
            }
        };
        if broken {
            reconnects += 1;
            sh.metrics.insert_reconnects.inc();
            failures += 1;
            tokio::time::sleep(b.delay(failures.min(8))).await;
        }
    }
}

/// The lease and phase each rollout slot drives.
#[derive(Debug, Clone, Copy, Default)]
struct SlotLease {
    lease: u64,
    phase: u32,
}

/// A lease's progress.
struct OpenLease {
    id: u64,
    phase: u32,
    dataset: String,
    pending: VecDeque<u32>,
    running: usize,
    results: Vec<EpisodeResult>,
    env_steps: u64,
    transitions: u64,
    cruise_dropped: u64,
}

struct EnvLoop {
    sh: Arc<Shared>,
    settings: ActorSettings,
    index: u32,
    data: Arc<DataSource>,
    rt: tokio::runtime::Handle,
    learner: LearnerClient<Channel>,
    out: tokio::sync::mpsc::Sender<(u32, Vec<Transition>)>,
}

impl EnvLoop {
    fn scenario(&self, dataset: &str) -> Result<Arc<Scenario>> {
        Ok(self.data.scenario(&DatasetName::parse(dataset)?)?)
    }

    /// Hands a batch to the sender, waiting while its queue is full (the replay's rate
    /// limiter holds the actor back); `false` when the actor is stopping.
    fn hand_over(&self, phase: u32, batch: Vec<Transition>) -> Result<bool> {
        let mut item = (phase, batch);
        loop {
            match self.out.try_send(item) {
                Ok(()) => return Ok(true),
                Err(tokio::sync::mpsc::error::TrySendError::Full(back)) => {
                    if self.sh.stop.load(Ordering::Acquire) {
                        return Ok(false);
                    }
                    item = back;
                    std::thread::sleep(Duration::from_millis(2));
                }
                Err(tokio::sync::mpsc::error::TrySendError::Closed(_)) => {
                    return Err(ActorError::Config("the insert sender stopped".into()));
                }
            }
        }
    }

    fn complete(&mut self, l: OpenLease, version: u64) {
        let req = CompleteLeaseRequest {
            actor_id: self.sh.cfg.id.clone(),
            lease_id: l.id,
            results: l.results,
            env_steps: l.env_steps,
            transitions: l.transitions,
            cruise_dropped: l.cruise_dropped,
            weights_version: version,
        };
        let c = self.learner.clone();
        let r = self.rt.block_on(retry("CompleteLease", 20, &self.sh.stop, || {
            let mut c = c.clone();
            let req = req.clone();
            async move { c.complete_lease(req).await }
        }));
        if let Err(e) = r {
            tracing::warn!(lease = l.id, error = %e, "lease completion failed (it will expire)");
        }
    }

    fn run(mut self) -> Result<ActorReport> {
        let t0 = Instant::now();
        let cfg = self.sh.cfg.clone();
        tch::set_num_threads(cfg.threads.max(1));
        let s = self.settings.clone();
        // Wait for the first, full weights.
        let mut net: QNetwork = loop {
            if self.sh.stop.load(Ordering::Acquire) {
                return Ok(ActorReport {
                    index: self.index,
                    stopped_by: "shutdown".into(),
                    ..Default::default()
                });
            }
            if let Some(w) = lock(&self.sh.inbox).full.take() {
                break QNetwork::from_weights(&s.encoder, s.hidden, s.ego_state, &w)?;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut applied = 1u64;
        let n = cfg.envs.max(1);
        let seed = cfg.seed ^ (0x9E37_79B9 * (u64::from(self.index) + 1));
        let mut rollout = Rollout::new(s.rollout(self.index as usize, seed), s.env.clone(), n);
        let mut slot_lease = vec![SlotLease::default(); n];
        let mut leases: Vec<OpenLease> = Vec::new();
        let mut out: Vec<Transition> = Vec::with_capacity(s.send_batch * 2);
        let mut out_phase = 0u32;
        let mut request_id = 0u64;
        let renew_every = Duration::from_secs_f64((s.lease_timeout_s / 3.0).max(0.2));
        let mut last_renewal = Instant::now();
        let mut next_lease_at = Instant::now();
        let mut env_steps = 0u64;
        // The exploration clock: all actors' environment steps as the learner last counted
        // them, plus this actor's own since that answer.
        let (mut clock_base, mut clock_own_at) = (0u64, 0u64);
        let (mut episodes, mut cruise_dropped) = (0u64, 0u64);
        let (mut lag_sum, mut lag_n) = (0f64, 0u64);
        let stopped_by = 'run: loop {
            if self.sh.stop.load(Ordering::Acquire) {
                break "shutdown";
            }
            if cfg.max_env_steps.is_some_and(|m| env_steps >= m) {
                break "max_env_steps";
            }
            // Newer weights.
            {
                let mut inbox = lock(&self.sh.inbox);
                if let Some(w) = inbox.full.take() {
                    net.apply(&w)?;
                    applied += 1;
                }
                if let Some(w) = inbox.head.take()
                    && w.version > net.version()
                {
                    net.apply(&w)?;
                    applied += 1;
                }
            }
            self.sh.metrics.weights_version.set(net.version() as f64);
            // Lease ahead (keep at least one episode waiting per environment), and renew the
            // open leases every third of their timeout.
            let waiting: usize = leases.iter().map(|l| l.pending.len()).sum();
            let renew_due = !leases.is_empty() && last_renewal.elapsed() >= renew_every;
            if renew_due || (waiting < n && Instant::now() >= next_lease_at) {
                request_id += 1;
                let want =
                    if waiting < n && Instant::now() >= next_lease_at { n as u32 } else { 0 };
                let req = LeaseRequest {
                    actor_id: cfg.id.clone(),
                    request_id,
                    max_episodes: want,
                    renew: if renew_due {
                        leases.iter().map(|l| l.id).collect()
                    } else {
                        Vec::new()
                    },
                };
                if renew_due {
                    last_renewal = Instant::now();
                }
                let lc = self.learner.clone();
                let lease = self
                    .rt
                    .block_on(retry("LeaseEpisodes", 60, &self.sh.stop, || {
                        let mut c = lc.clone();
                        let req = req.clone();
                        async move { c.lease_episodes(req).await }
                    }))?
                    .into_inner();
                if lease.env_steps > clock_base {
                    clock_base = lease.env_steps;
                    clock_own_at = env_steps;
                }
                if lease.finished {
                    // The curriculum is over: running episodes are of no use any more.
                    break "finished";
                } else if want == 0 {
                    // A renewal only.
                } else if lease.lease_id == 0 {
                    next_lease_at =
                        Instant::now() + Duration::from_millis(lease.retry_after_ms.max(50));
                } else {
                    self.sh.metrics.leases.inc();
                    leases.push(OpenLease {
                        id: lease.lease_id,
                        phase: lease.phase,
                        dataset: lease.dataset,
                        pending: lease.episodes.into(),
                        running: 0,
                        results: Vec::new(),
                        env_steps: 0,
                        transitions: 0,
                        cruise_dropped: 0,
                    });
                }
            }
            // Start episodes on idle slots.
            while let Some(slot) = rollout.idle_slot() {
                let Some(l) = leases.iter_mut().find(|l| !l.pending.is_empty()) else { break };
                let Some(ep) = l.pending.pop_front() else { break };
                let sc = self.scenario(&l.dataset)?;
                rollout.start(slot, &sc, ep)?;
                slot_lease[slot] = SlotLease { lease: l.id, phase: l.phase };
                l.running += 1;
            }
            if rollout.active() == 0 {
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            let clock = clock_base + (env_steps - clock_own_at);
            let version = net.version();
            let step = rollout.step(&mut net, clock)?;
            self.sh.metrics.epsilon.set(step.epsilon);
            let announced = self.sh.announced.load(Ordering::Acquire);
            let lag = announced.saturating_sub(version);
            lag_sum += lag as f64 * step.stepped.len() as f64;
            lag_n += step.stepped.len() as u64;
            self.sh.metrics.policy_lag.set(lag as f64);
            for &slot in &step.stepped {
                env_steps += 1;
                let sl = slot_lease[slot];
                if let Some(l) = leases.iter_mut().find(|l| l.id == sl.lease) {
                    l.env_steps += 1;
                }
            }
            for &slot in &step.dropped {
                let sl = slot_lease[slot];
                if let Some(l) = leases.iter_mut().find(|l| l.id == sl.lease) {
                    l.cruise_dropped += 1;
                }
                cruise_dropped += 1;
                self.sh.metrics.cruise_dropped.inc();
            }
            self.sh.metrics.env_steps.add(step.stepped.len() as u64);
            for end in &step.ended {
                episodes += 1;
                self.sh.metrics.episodes.inc();
                let sl = slot_lease[end.slot];
                if let Some(l) = leases.iter_mut().find(|l| l.id == sl.lease) {
                    l.running -= 1;
                    l.results.push(EpisodeResult {
                        episode: end.episode,
                        episode_return: end.ret,
                        steps: end.steps,
                    });
                }
            }
            // Transitions into the outgoing batch (one phase per batch).
            for (slot, it) in step.items.drain(..) {
                let sl = slot_lease[slot];
                if sl.phase != out_phase && !out.is_empty() {
                    let full = std::mem::take(&mut out);
                    self.sh.metrics.sent.add(full.len() as u64);
                    if !self.hand_over(out_phase, full)? {
                        break 'run "shutdown";
                    }
                }
                out_phase = sl.phase;
                if let Some(l) = leases.iter_mut().find(|l| l.id == sl.lease) {
                    l.transitions += 1;
                }
                out.push(wire::item_to_transition(&it));
            }
            if out.len() >= s.send_batch {
                let full = std::mem::replace(&mut out, Vec::with_capacity(s.send_batch * 2));
                self.sh.metrics.sent.add(full.len() as u64);
                if !self.hand_over(out_phase, full)? {
                    break "shutdown";
                }
            }
            // Completed leases.
            let mut k = 0;
            while k < leases.len() {
                if leases[k].pending.is_empty() && leases[k].running == 0 {
                    let l = leases.remove(k);
                    self.complete(l, net.version());
                } else {
                    k += 1;
                }
            }
        };
        // What is left goes to the replay unless the curriculum is over (it would be of no
        // use, and a replay whose learner stopped sampling may hold it back forever).
        if !out.is_empty() && stopped_by != "finished" {
            self.sh.metrics.sent.add(out.len() as u64);
            let _ = self.hand_over(out_phase, std::mem::take(&mut out));
        }
        Ok(ActorReport {
            index: self.index,
            env_steps,
            episodes,
            transitions_acked: 0,
            cruise_dropped,
            weights_applied: applied,
            final_version: net.version(),
            insert_reconnects: 0,
            weights_reconnects: 0,
            mean_policy_lag: if lag_n > 0 { lag_sum / lag_n as f64 } else { 0.0 },
            elapsed_s: t0.elapsed().as_secs_f64(),
            stopped_by: stopped_by.into(),
        })
    }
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
        let settings: ActorSettings = serde_json::from_str(&reg.settings_json).map_err(|e| {
            ActorError::Config(format!("learner sent settings that do not parse: {e}"))
        })?;
        tracing::info!(id = %cfg.id, index = reg.actor_index, epsilon = reg.epsilon, "registered with the learner");
        let start_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis())
            .unwrap_or(0);
        let stream_id = format!("{}#{start_ms}", cfg.id);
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
