//! The `pmp.v1.Replay` gRPC service over a [`TransitionStore`] and a [`RateLimiter`].
//!
//! One mutex guards the table state; calls that the rate limiter holds back wait on a
//! [`Notify`] that every state change wakes, up to their timeout, and then fail with
//! `DEADLINE_EXCEEDED` and the limiter's state in the message. Insert streams are handled
//! batch by batch in order: a batch is validated whole before any of it is stored, and its
//! acknowledgement follows its storage.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::sync::Notify;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use pmp_proto::metrics::{Counter, Registry};
use pmp_proto::v1::replay_server::{Replay, ReplayServer};
use pmp_proto::v1::{
    ActorSequence, InsertAck, InsertBatch, RateLimiterStats, ReplayStats, ResetRequest,
    ResetResponse, SampleRequest, SampledBatch, StatsRequest, UpdatePrioritiesRequest,
    UpdatePrioritiesResponse,
};

use crate::limiter::{RateLimiter, RateLimiterConfig};
use crate::snapshot;
use crate::store::{SamplerKind, StoreError, TransitionStore};

/// Longest accepted actor id, bytes.
pub const MAX_ACTOR_ID: usize = 128;

/// Settings of a replay server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// gRPC listen address. Default `0.0.0.0:50051`.
    pub listen: String,
    /// Prometheus listen address (`None`: no endpoint). Default `0.0.0.0:9101`.
    pub metrics_listen: Option<String>,
    /// Maximum live transitions (FIFO eviction beyond). Default 1 000 000.
    pub capacity: usize,
    /// Embedding size; 0 takes it from the first insert. Default 0.
    pub embedding_dim: usize,
    /// Uniform or prioritized sampling. Default uniform.
    pub sampler: SamplerKind,
    /// α of prioritized sampling. Default 0.6.
    pub priority_exponent: f64,
    /// The samples-per-insert limiter.
    pub rate_limiter: RateLimiterConfig,
    /// Largest batch a Sample call may ask for. Default 8192.
    pub max_sample_batch: u32,
    /// Largest number of transitions in one InsertBatch. Default 8192.
    pub max_insert_batch: usize,
    /// Timeout of a blocked call that sets none, milliseconds. Default 30 000.
    pub default_timeout_ms: u32,
    /// Snapshot file: loaded at start when present, written at shutdown and every
    /// `snapshot_every_s` (so items and per-actor sequences survive a restart). Default none.
    pub snapshot: Option<PathBuf>,
    /// Seconds between periodic snapshots (0: only at shutdown). Default 60.
    pub snapshot_every_s: u64,
    /// Seed of the sampler. Default 0.
    pub seed: u64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            listen: "0.0.0.0:50051".into(),
            metrics_listen: Some("0.0.0.0:9101".into()),
            capacity: 1_000_000,
            embedding_dim: 0,
            sampler: SamplerKind::Uniform,
            priority_exponent: 0.6,
            rate_limiter: RateLimiterConfig::default(),
            max_sample_batch: 8192,
            max_insert_batch: 8192,
            default_timeout_ms: 30_000,
            snapshot: None,
            snapshot_every_s: 60,
            seed: 0,
        }
    }
}

/// Errors of starting or stopping a replay server.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A setting is out of range.
    #[error("replay config: {0}")]
    Config(String),
    /// Binding or serving failed.
    #[error(transparent)]
    Serve(#[from] pmp_proto::serve::ServeError),
    /// The transport failed.
    #[error("replay server: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Reading or writing the snapshot failed.
    #[error(transparent)]
    Snapshot(#[from] snapshot::SnapshotError),
    /// The table rejected a setting.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Everything behind the mutex.
#[derive(Debug)]
pub(crate) struct State {
    pub(crate) store: TransitionStore,
    pub(crate) limiter: RateLimiter,
    pub(crate) actors: HashMap<String, u64>,
    pub(crate) phase: u32,
    pub(crate) duplicate_batches: u64,
    pub(crate) stale_dropped: u64,
    pub(crate) insert_timeouts: u64,
    pub(crate) sample_timeouts: u64,
    pub(crate) blocked_inserts: u64,
    pub(crate) blocked_samples: u64,
}

struct Metrics {
    inserted: Counter,
    sampled: Counter,
    insert_batches: Counter,
    sample_calls: Counter,
    duplicates: Counter,
}

/// The shared table state of a server.
pub struct Shared {
    state: Mutex<State>,
    changed: Notify,
    cfg: ReplayConfig,
    metrics: Metrics,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").finish_non_exhaustive()
    }
}

impl Shared {
    fn lock(&self) -> Result<MutexGuard<'_, State>, Status> {
        self.state.lock().map_err(|_| Status::internal("replay state lock poisoned"))
    }

    /// The stats message.
    pub fn stats(&self) -> Result<ReplayStats, Status> {
        let st = self.lock()?;
        Ok(stats_of(&st))
    }

    /// Writes the snapshot now (when configured).
    pub fn save_snapshot(&self) -> Result<(), ReplayError> {
        let Some(path) = &self.cfg.snapshot else { return Ok(()) };
        let bytes = {
            let st = self.state.lock().map_err(|_| ReplayError::Config("lock poisoned".into()))?;
            snapshot::encode(&st)
        };
        snapshot::write_atomic(path, &bytes)?;
        Ok(())
    }
}

fn stats_of(st: &State) -> ReplayStats {
    let c = st.store.counters();
    let size = st.store.len() as u64;
    let bytes = st.store.bytes() as u64;
    let mut actors: Vec<ActorSequence> = st
        .actors
        .iter()
        .map(|(a, s)| ActorSequence { actor_id: a.clone(), last_sequence: *s })
        .collect();
    actors.sort_by(|a, b| a.actor_id.cmp(&b.actor_id));
    ReplayStats {
        size,
        capacity: st.store.capacity() as u64,
        inserts: c.inserts,
        samples: c.samples,
        evictions: c.evictions,
        duplicate_batches: st.duplicate_batches,
        stale_dropped: st.stale_dropped,
        bytes,
        bytes_per_item: if size > 0 { bytes as f64 / size as f64 } else { 0.0 },
        phase: st.phase,
        embedding_dim: st.store.dim() as u32,
        sampler: st.store.sampler().name().into(),
        rate_limiter: Some(RateLimiterStats {
            samples_per_insert: st.limiter.cfg.samples_per_insert,
            min_size_to_sample: st.limiter.cfg.min_size_to_sample,
            error_buffer: st.limiter.cfg.error_buffer,
            blocked_inserts: st.blocked_inserts,
            blocked_samples: st.blocked_samples,
            insert_timeouts: st.insert_timeouts,
            sample_timeouts: st.sample_timeouts,
        }),
        actors,
    }
}

/// The gRPC service.
#[derive(Debug, Clone)]
pub struct ReplayService {
    shared: Arc<Shared>,
}

impl ReplayService {
    /// A service over a new table (or the snapshot's, when configured and present).
    pub fn new(cfg: ReplayConfig, registry: &Registry) -> Result<ReplayService, ReplayError> {
        cfg.rate_limiter.validate().map_err(ReplayError::Config)?;
        if cfg.max_sample_batch == 0 || cfg.max_insert_batch == 0 {
            return Err(ReplayError::Config("max_sample_batch and max_insert_batch must be ≥ 1".into()));
        }
        let mut state = State {
            store: TransitionStore::new(
                cfg.capacity,
                cfg.embedding_dim,
                cfg.sampler,
                cfg.priority_exponent,
                cfg.seed,
            )?,
            limiter: RateLimiter::new(cfg.rate_limiter),
            actors: HashMap::new(),
            phase: 0,
            duplicate_batches: 0,
            stale_dropped: 0,
            insert_timeouts: 0,
            sample_timeouts: 0,
            blocked_inserts: 0,
            blocked_samples: 0,
        };
        if let Some(path) = &cfg.snapshot
            && path.exists()
        {
            let t0 = Instant::now();
            snapshot::load(path, &mut state)?;
            tracing::info!(
                path = %path.display(),
                items = state.store.len(),
                actors = state.actors.len(),
                phase = state.phase,
                ms = t0.elapsed().as_millis() as u64,
                "replay snapshot loaded"
            );
        }
        let metrics = Metrics {
            inserted: registry.counter("pmp_replay_inserted_total", "Transitions stored."),
            sampled: registry.counter("pmp_replay_sampled_total", "Transitions handed out by Sample."),
            insert_batches: registry.counter("pmp_replay_insert_batches_total", "Insert batches acknowledged."),
            sample_calls: registry.counter("pmp_replay_sample_calls_total", "Sample calls answered."),
            duplicates: registry.counter("pmp_replay_duplicate_batches_total", "Retried batches acknowledged without storing."),
        };
        let shared = Arc::new(Shared { state: Mutex::new(state), changed: Notify::new(), cfg, metrics });
        let gauges: [(&str, &str, fn(&ReplayStats) -> f64); 8] = [
            ("pmp_replay_size", "Live transitions.", |s| s.size as f64),
            ("pmp_replay_capacity", "Maximum live transitions.", |s| s.capacity as f64),
            ("pmp_replay_fill_ratio", "size / capacity.", |s| s.size as f64 / s.capacity.max(1) as f64),
            ("pmp_replay_bytes_per_item", "Bytes held per live transition.", |s| s.bytes_per_item),
            ("pmp_replay_phase", "Curriculum phase of the table.", |s| f64::from(s.phase)),
            ("pmp_replay_blocked_inserts", "Insert calls waiting on the rate limiter.", |s| {
                s.rate_limiter.as_ref().map_or(0.0, |r| r.blocked_inserts as f64)
            }),
            ("pmp_replay_blocked_samples", "Sample calls waiting on the rate limiter.", |s| {
                s.rate_limiter.as_ref().map_or(0.0, |r| r.blocked_samples as f64)
            }),
            ("pmp_replay_timeouts", "Calls that timed out on the rate limiter.", |s| {
                s.rate_limiter.as_ref().map_or(0.0, |r| (r.insert_timeouts + r.sample_timeouts) as f64)
            }),
        ];
        for (name, help, f) in gauges {
            let sh = Arc::clone(&shared);
            registry.gauge_fn(name, help, move || sh.stats().map_or(f64::NAN, |s| f(&s)));
        }
        Ok(ReplayService { shared })
    }

    /// The shared state (stats, snapshots).
    pub fn shared(&self) -> Arc<Shared> {
        Arc::clone(&self.shared)
    }

    /// The tonic server wrapper with the message size limits set.
    pub fn into_server(self) -> ReplayServer<ReplayService> {
        ReplayServer::new(self)
            .max_decoding_message_size(pmp_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(pmp_proto::MAX_MESSAGE_BYTES)
    }

    fn timeout(&self, ms: u32) -> Duration {
        Duration::from_millis(u64::from(if ms == 0 { self.shared.cfg.default_timeout_ms } else { ms }))
    }

    /// Stores one batch (or acknowledges a duplicate), waiting on the limiter.
    async fn insert_one(&self, batch: InsertBatch) -> Result<InsertAck, Status> {
        if batch.actor_id.is_empty() || batch.actor_id.len() > MAX_ACTOR_ID {
            return Err(Status::invalid_argument(format!(
                "Insert: InsertBatch.actor_id must have 1..={MAX_ACTOR_ID} bytes, got {}",
                batch.actor_id.len()
            )));
        }
        if batch.transitions.len() > self.shared.cfg.max_insert_batch {
            return Err(Status::invalid_argument(format!(
                "Insert: InsertBatch.transitions has {} items, the limit is {}",
                batch.transitions.len(),
                self.shared.cfg.max_insert_batch
            )));
        }
        let deadline = Instant::now() + self.timeout(batch.timeout_ms);
        let mut counted_blocked = false;
        let result = loop {
            let notified = self.shared.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut st = self.shared.lock()?;
                let last = st.actors.get(&batch.actor_id).copied();
                if let Some(last) = last {
                    if batch.sequence <= last {
                        st.duplicate_batches += 1;
                        self.shared.metrics.duplicates.inc();
                        break Ok(InsertAck {
                            actor_id: batch.actor_id.clone(),
                            sequence: batch.sequence,
                            stored: 0,
                            duplicate: true,
                            phase: st.phase,
                        });
                    }
                    if batch.sequence != last + 1 {
                        break Err(Status::failed_precondition(format!(
                            "Insert: InsertBatch.sequence {} of actor `{}` skips ahead; expected {}",
                            batch.sequence,
                            batch.actor_id,
                            last + 1
                        )));
                    }
                }
                if batch.phase < st.phase {
                    st.actors.insert(batch.actor_id.clone(), batch.sequence);
                    st.stale_dropped += batch.transitions.len() as u64;
                    break Ok(InsertAck {
                        actor_id: batch.actor_id.clone(),
                        sequence: batch.sequence,
                        stored: 0,
                        duplicate: false,
                        phase: st.phase,
                    });
                }
                if st.limiter.insert_blocked().is_none() || batch.transitions.is_empty() {
                    if let Err(e) = st.store.validate(&batch.transitions) {
                        break Err(Status::invalid_argument(format!(
                            "Insert: actor `{}` batch {}: {e}",
                            batch.actor_id, batch.sequence
                        )));
                    }
                    if batch.phase > st.phase {
                        // The actor is in a newer phase than the table (this server restarted
                        // without a snapshot): follow it.
                        tracing::info!(from = st.phase, to = batch.phase, "phase advanced by an insert");
                        st.store.clear();
                        st.limiter.reset();
                        st.phase = batch.phase;
                    }
                    st.store.insert_validated(&batch.transitions);
                    let n = batch.transitions.len() as u64;
                    st.limiter.inserts += n;
                    st.actors.insert(batch.actor_id.clone(), batch.sequence);
                    if counted_blocked {
                        st.blocked_inserts -= 1;
                    }
                    self.shared.metrics.inserted.add(n);
                    self.shared.metrics.insert_batches.inc();
                    let phase = st.phase;
                    drop(st);
                    self.shared.changed.notify_waiters();
                    return Ok(InsertAck {
                        actor_id: batch.actor_id,
                        sequence: batch.sequence,
                        stored: n as u32,
                        duplicate: false,
                        phase,
                    });
                }
                let why = st.limiter.insert_blocked();
                if Instant::now() >= deadline {
                    st.insert_timeouts += 1;
                    if counted_blocked {
                        st.blocked_inserts -= 1;
                    }
                    return Err(Status::deadline_exceeded(format!(
                        "Insert: rate limiter held batch {} of actor `{}` for {} ms: {}",
                        batch.sequence,
                        batch.actor_id,
                        self.timeout(batch.timeout_ms).as_millis(),
                        why.map_or_else(String::new, |w| w.to_string())
                    )));
                }
                if !counted_blocked {
                    st.blocked_inserts += 1;
                    counted_blocked = true;
                }
            }
            let _ = tokio::time::timeout_at(deadline.into(), notified).await;
        };
        if counted_blocked && let Ok(mut st) = self.shared.lock() {
            st.blocked_inserts -= 1;
        }
        result
    }
}

type AckStream = Pin<Box<dyn Stream<Item = Result<InsertAck, Status>> + Send>>;

#[tonic::async_trait]
impl Replay for ReplayService {
    type InsertStream = AckStream;

    async fn insert(
        &self,
        request: Request<Streaming<InsertBatch>>,
    ) -> Result<Response<Self::InsertStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(64);
        let svc = self.clone();
        tokio::spawn(async move {
            loop {
                let batch = match inbound.message().await {
                    Ok(Some(b)) => b,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::debug!(error = %e, "insert stream ended with an error");
                        break;
                    }
                };
                let r = svc.insert_one(batch).await;
                let failed = r.is_err();
                if let Err(e) = &r {
                    tracing::warn!(error = %e.message(), "insert refused");
                }
                if tx.send(r).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn sample(&self, request: Request<SampleRequest>) -> Result<Response<SampledBatch>, Status> {
        let req = request.into_inner();
        if req.batch_size == 0 || req.batch_size > self.shared.cfg.max_sample_batch {
            return Err(Status::invalid_argument(format!(
                "Sample: SampleRequest.batch_size must lie in 1..={}, got {}",
                self.shared.cfg.max_sample_batch, req.batch_size
            )));
        }
        let timeout = self.timeout(req.timeout_ms);
        let deadline = Instant::now() + timeout;
        let mut counted_blocked = false;
        loop {
            let notified = self.shared.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut st = self.shared.lock()?;
                let size = st.store.len() as u64;
                match st.limiter.sample_blocked(size) {
                    None => {
                        let n = req.batch_size as usize;
                        let drawn = st.store.sample(n).map_err(|e| Status::internal(format!("Sample: {e}")))?;
                        st.limiter.samples += n as u64;
                        if counted_blocked {
                            st.blocked_samples -= 1;
                        }
                        let phase = st.phase;
                        drop(st);
                        self.shared.metrics.sampled.add(n as u64);
                        self.shared.metrics.sample_calls.inc();
                        self.shared.changed.notify_waiters();
                        return Ok(Response::new(SampledBatch {
                            transitions: drawn.transitions,
                            keys: drawn.keys,
                            probabilities: drawn.probabilities,
                            table_size: size,
                            phase,
                        }));
                    }
                    Some(why) => {
                        if Instant::now() >= deadline {
                            st.sample_timeouts += 1;
                            if counted_blocked {
                                st.blocked_samples -= 1;
                            }
                            return Err(Status::deadline_exceeded(format!(
                                "Sample: rate limiter held the call for {} ms: {why}",
                                timeout.as_millis()
                            )));
                        }
                        if !counted_blocked {
                            st.blocked_samples += 1;
                            counted_blocked = true;
                        }
                    }
                }
            }
            let _ = tokio::time::timeout_at(deadline.into(), notified).await;
        }
    }

    async fn update_priorities(
        &self,
        request: Request<UpdatePrioritiesRequest>,
    ) -> Result<Response<UpdatePrioritiesResponse>, Status> {
        let req = request.into_inner();
        let mut st = self.shared.lock()?;
        let (updated, missing) = st
            .store
            .update_priorities(&req.keys, &req.priorities)
            .map_err(|e| Status::invalid_argument(format!("UpdatePriorities: {e}")))?;
        Ok(Response::new(UpdatePrioritiesResponse { updated, missing }))
    }

    async fn reset(&self, request: Request<ResetRequest>) -> Result<Response<ResetResponse>, Status> {
        let req = request.into_inner();
        let mut st = self.shared.lock()?;
        if req.phase < st.phase {
            return Err(Status::failed_precondition(format!(
                "Reset: ResetRequest.phase {} is older than the table's phase {}",
                req.phase, st.phase
            )));
        }
        let cleared = if req.phase > st.phase {
            let n = st.store.clear();
            st.limiter.reset();
            st.phase = req.phase;
            tracing::info!(phase = req.phase, cleared = n, "replay reset for a new phase");
            n
        } else {
            0
        };
        let phase = st.phase;
        drop(st);
        self.shared.changed.notify_waiters();
        Ok(Response::new(ResetResponse { phase, cleared }))
    }

    async fn stats(&self, _: Request<StatsRequest>) -> Result<Response<ReplayStats>, Status> {
        Ok(Response::new(self.shared.stats()?))
    }
}

/// A running replay server.
#[derive(Debug)]
pub struct ReplayHandle {
    /// The gRPC address it listens on.
    pub addr: SocketAddr,
    /// The metrics address, when enabled.
    pub metrics_addr: Option<SocketAddr>,
    /// The table state.
    pub shared: Arc<Shared>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), ReplayError>>,
}

impl ReplayHandle {
    /// Stops the server (snapshot written when configured) and waits for it.
    pub async fn shutdown(mut self) -> Result<(), ReplayError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.wait().await
    }

    /// Waits for the server to end by itself (e.g. on a signal).
    pub async fn wait(self) -> Result<(), ReplayError> {
        match self.task.await {
            Ok(r) => r,
            Err(e) => Err(ReplayError::Config(format!("server task failed: {e}"))),
        }
    }
}

/// Starts a replay server on the current tokio runtime. It stops on [`ReplayHandle::shutdown`]
/// or, with `on_signal`, on SIGTERM / Ctrl-C.
pub async fn spawn(cfg: ReplayConfig, on_signal: bool) -> Result<ReplayHandle, ReplayError> {
    let registry = Registry::new();
    let svc = ReplayService::new(cfg.clone(), &registry)?;
    let shared = svc.shared();
    let (listener, addr) = pmp_proto::serve::bind(&cfg.listen).await?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let (mstop_tx, mstop_rx) = tokio::sync::oneshot::channel::<()>();
    let metrics_addr = match &cfg.metrics_listen {
        Some(m) => {
            let (ml, maddr) = pmp_proto::serve::bind(m).await?;
            tokio::spawn(pmp_proto::metrics::serve(ml, registry.clone(), async move {
                let _ = mstop_rx.await;
            }));
            Some(maddr)
        }
        None => None,
    };
    let (_reporter, health) = pmp_proto::serve::health(&["pmp.v1.Replay"]).await;
    let reflection = pmp_proto::serve::reflection()?;
    let snap_shared = Arc::clone(&shared);
    let every = cfg.snapshot_every_s;
    let periodic = (cfg.snapshot.is_some() && every > 0).then(|| {
        let sh = Arc::clone(&shared);
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(every));
            tick.tick().await;
            loop {
                tick.tick().await;
                let sh = Arc::clone(&sh);
                match tokio::task::spawn_blocking(move || sh.save_snapshot()).await {
                    Ok(Err(e)) => tracing::error!(error = %e, "periodic snapshot failed"),
                    Err(e) => tracing::error!(error = %e, "periodic snapshot task failed"),
                    Ok(Ok(())) => tracing::debug!("periodic snapshot written"),
                }
            }
        })
    });
    tracing::info!(%addr, metrics = ?metrics_addr, capacity = cfg.capacity, sampler = cfg.sampler.name(), "replay server listening");
    let task = tokio::spawn(async move {
        let stop = async move {
            if on_signal {
                tokio::select! {
                    _ = stop_rx => {}
                    _ = pmp_proto::serve::shutdown_signal() => {}
                }
            } else {
                let _ = stop_rx.await;
            }
        };
        let served = tonic::transport::Server::builder()
            .add_service(health)
            .add_service(reflection)
            .add_service(svc.into_server())
            .serve_with_incoming_shutdown(pmp_proto::serve::incoming(listener), stop)
            .await;
        let _ = mstop_tx.send(());
        if let Some(p) = periodic {
            p.abort();
        }
        // Blocked calls end with the server; the snapshot records what was stored.
        let saved = tokio::task::spawn_blocking(move || snap_shared.save_snapshot())
            .await
            .map_err(|e| ReplayError::Config(format!("snapshot task failed: {e}")))?;
        if let Err(e) = &saved {
            tracing::error!(error = %e, "final snapshot failed");
        }
        served?;
        saved?;
        tracing::info!("replay server stopped");
        Ok(())
    });
    Ok(ReplayHandle { addr, metrics_addr, shared, stop: Some(stop_tx), task })
}
