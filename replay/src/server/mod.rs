//! The `pmp.v1.Replay` gRPC service over a [`TransitionStore`] and a [`RateLimiter`].
//!
//! One mutex guards the table state; calls that the rate limiter holds back wait on a
//! [`Notify`] that every state change wakes, up to their timeout, and then fail with
//! `DEADLINE_EXCEEDED` and the limiter's state in the message. Insert streams are handled
//! batch by batch in order: a batch is validated whole before any of it is stored, and its
//! acknowledgement follows its storage.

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
pub use crate::state::ActorRecord;
use crate::state::{Admission, Applied, State};
use crate::store::{SamplerKind, StoreError, TransitionStore};
use crate::wal::{self, Record, Wal, WalError, WalSync};

/// Longest accepted actor id, bytes.
pub const MAX_ACTOR_ID: usize = 128;

pub use pmp_proto::EXPECTED_SEQUENCE;
pub use rpc_error::RpcError;

const INSERT: &str = "Insert";
const SAMPLE: &str = "Sample";
const PRIORITIES: &str = "UpdatePriorities";
const RESET: &str = "Reset";

/// Largest embedding size a Reset may set.
pub const MAX_EMBEDDING_DIM: usize = 1 << 16;

/// Settings of a replay server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// gRPC listen address. Default `127.0.0.1:50051` (loopback: serving other machines is a
    /// choice, `0.0.0.0:50051`).
    pub listen: String,
    /// Prometheus listen address (`None`: no endpoint). Default `127.0.0.1:9101`.
    pub metrics_listen: Option<String>,
    /// Maximum live transitions (FIFO eviction beyond). Default 1 000 000.
    pub capacity: usize,
    /// Embedding size; 0: set by the learner's first Reset (the size of its model), or by
    /// the first insert before that. Default 0.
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
    /// When an acknowledged change is durable, with `snapshot` set (the log lives beside the
    /// snapshot; [`crate::wal`] documents each policy): `write` (default) survives the process
    /// being killed, `fsync` also a power loss, `off` keeps only what the last snapshot holds.
    pub wal_sync: WalSync,
    /// Largest magnitude accepted for an embedding value, a reward or a priority: finite
    /// but huge values (3e38) would make every loss that samples them infinite. Default 1e6.
    pub max_abs_value: f32,
    /// Insert streams whose sequence numbers the table keeps; beyond, the least recently
    /// active is forgotten. Default 10,000.
    pub max_streams: usize,
    /// Token table (`ROLE TOKEN` lines, [`pmp_proto::auth`]): when set, every call but health
    /// and reflection needs a bearer token of a role that may make it. Default none (all
    /// calls let through: keep the port on loopback or a trusted network).
    pub auth_tokens: Option<PathBuf>,
    /// TLS certificate chain (PEM, [`pmp_proto::tls`]): with `tls_key`, the server speaks
    /// TLS only (clients use `https://` addresses). Default none (plain text).
    pub tls_cert: Option<PathBuf>,
    /// The private key of `tls_cert` (PEM). Default none.
    pub tls_key: Option<PathBuf>,
    /// CA of the clients' certificates (PEM): with it, only clients showing a certificate it
    /// signed get past the handshake (mutual TLS). Default none.
    #[serde(default)]
    pub tls_client_ca: Option<PathBuf>,
    /// Seed of the sampler. Default 0.
    pub seed: u64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            listen: "127.0.0.1:50051".into(),
            metrics_listen: Some("127.0.0.1:9101".into()),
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
            wal_sync: WalSync::Write,
            max_abs_value: crate::store::DEFAULT_MAX_ABS,
            auth_tokens: None,
            max_streams: crate::state::DEFAULT_MAX_STREAMS,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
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
    /// Reading or writing the log failed.
    #[error(transparent)]
    Wal(#[from] WalError),
    /// The table rejected a setting.
    #[error(transparent)]
    Store(#[from] StoreError),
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
    /// Becomes true when the server shuts down: streams end, waiting calls fail.
    closing: tokio::sync::watch::Sender<bool>,
    cfg: ReplayConfig,
    metrics: Metrics,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").finish_non_exhaustive()
    }
}

impl Shared {
    fn lock(&self, rpc: &'static str) -> Result<MutexGuard<'_, State>, RpcError> {
        self.state
            .lock()
            .map_err(|_| RpcError::Internal { rpc, message: "replay state lock poisoned".into() })
    }

    /// The stats message.
    pub fn stats(&self) -> Result<ReplayStats, RpcError> {
        let st = self.lock("Stats")?;
        Ok(stats_of(&st))
    }

    /// Writes the snapshot now (when configured) and deletes the log segments it holds.
    pub fn save_snapshot(&self) -> Result<(), ReplayError> {
        let Some(path) = &self.cfg.snapshot else { return Ok(()) };
        let (bytes, first) = {
            let mut st =
                self.state.lock().map_err(|_| ReplayError::Config("lock poisoned".into()))?;
            // Under the lock: the snapshot holds every record of the segments before `first`
            // and none after.
            let first = match &mut st.wal {
                Some(w) => w.rotate()?,
                None => st.wal_floor,
            };
            (snapshot::encode(&st, first), first)
        };
        snapshot::write_atomic(path, &bytes)?;
        if first > 0 {
            wal::remove_before(path, first)?;
        }
        Ok(())
    }

    /// Appends a record, refusing the change (`UNAVAILABLE`) when the log cannot be written;
    /// returns where to wait for durability (`fsync` only).
    fn log(
        &self,
        st: &mut State,
        rpc: &'static str,
        rec: &Record,
    ) -> Result<Option<(Arc<wal::Syncer>, u64)>, RpcError> {
        let Some(w) = &mut st.wal else { return Ok(None) };
        let pos = w.append(rec).map_err(|source| {
            tracing::error!(error = %source, "replay log write failed");
            RpcError::Log { rpc, what: "the change was not made".into(), source }
        })?;
        Ok((w.sync_policy() == WalSync::Fsync).then(|| (w.syncer(), pos)))
    }
}

fn stats_of(st: &State) -> ReplayStats {
    let c = st.store.counters();
    let size = st.store.len() as u64;
    let bytes = st.store.bytes() as u64;
    let mut actors: Vec<ActorSequence> = st
        .actors
        .iter()
        .map(|(a, r)| ActorSequence {
            actor_id: redact_stream_id(a),
            last_sequence: r.last_sequence,
            transitions: r.transitions,
        })
        .collect();
    // The most recently active streams only: a message that lists 50,000 would outgrow what
    // a client accepts.
    let streams = actors.len() as u64;
    if actors.len() > STATS_STREAMS {
        let mut by_age: Vec<(&String, &ActorRecord)> = st.actors.iter().collect();
        by_age.sort_by_key(|(_, r)| std::cmp::Reverse(r.last_active_ms));
        let keep: std::collections::HashSet<String> =
            by_age.iter().take(STATS_STREAMS).map(|(id, _)| redact_stream_id(id)).collect();
        actors.retain(|a| keep.contains(&a.actor_id));
        actors.truncate(STATS_STREAMS);
    }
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
        streams,
        streams_forgotten: st.streams_forgotten,
    }
}

/// Streams listed by Stats at most (the most recently active).
pub const STATS_STREAMS: usize = 1000;

/// How Stats shows a stream id: the part before `#` (the actor's id) and the first four
/// characters after it. The rest is the stream's secret: whoever knows a stream's id can send
/// batches on it.
pub fn redact_stream_id(id: &str) -> String {
    match id.split_once('#') {
        Some((actor, secret)) => format!("{actor}#{}…", secret.chars().take(4).collect::<String>()),
        None => format!("{}…", id.chars().take(4).collect::<String>()),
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
            return Err(ReplayError::Config(
                "max_sample_batch and max_insert_batch must be ≥ 1".into(),
            ));
        }
        let mut state = State::new(
            TransitionStore::new(
                cfg.capacity,
                cfg.embedding_dim,
                cfg.sampler,
                cfg.priority_exponent,
                cfg.seed,
            )?
            .with_value_bound(cfg.max_abs_value)?,
            RateLimiter::new(cfg.rate_limiter),
        );
        state.max_streams = cfg.max_streams.max(1);
        if let Some(path) = &cfg.snapshot {
            let t0 = Instant::now();
            let first = if path.exists() {
                let first = snapshot::load(path, &mut state)?;
                tracing::info!(
                    path = %path.display(),
                    items = state.store.len(),
                    actors = state.actors.len(),
                    phase = state.phase,
                    ms = t0.elapsed().as_millis() as u64,
                    "replay snapshot loaded"
                );
                first
            } else {
                0
            };
            let rec = wal::recover(path, first, &mut state)?;
            if rec.segments > 0 {
                tracing::info!(
                    segments = rec.segments,
                    records = rec.records,
                    batches = rec.batches,
                    torn_bytes = rec.torn_bytes,
                    items = state.store.len(),
                    ms = t0.elapsed().as_millis() as u64,
                    "replay log replayed"
                );
            }
            state.wal_floor = rec.next_segment;
            if cfg.wal_sync != WalSync::Off {
                state.wal = Some(Wal::create(path, rec.next_segment, cfg.wal_sync)?);
            }
        }
        let metrics = Metrics {
            inserted: registry.counter("pmp_replay_inserted_total", "Transitions stored."),
            sampled: registry
                .counter("pmp_replay_sampled_total", "Transitions handed out by Sample."),
            insert_batches: registry
                .counter("pmp_replay_insert_batches_total", "Insert batches acknowledged."),
            sample_calls: registry
                .counter("pmp_replay_sample_calls_total", "Sample calls answered."),
            duplicates: registry.counter(
                "pmp_replay_duplicate_batches_total",
                "Retried batches acknowledged without storing.",
            ),
        };
        let shared = Arc::new(Shared {
            state: Mutex::new(state),
            changed: Notify::new(),
            closing: tokio::sync::watch::channel(false).0,
            cfg,
            metrics,
        });
        let gauges: [(&str, &str, fn(&ReplayStats) -> f64); 8] = [
            ("pmp_replay_size", "Live transitions.", |s| s.size as f64),
            ("pmp_replay_capacity", "Maximum live transitions.", |s| s.capacity as f64),
            ("pmp_replay_fill_ratio", "size / capacity.", |s| {
                s.size as f64 / s.capacity.max(1) as f64
            }),
            ("pmp_replay_bytes_per_item", "Bytes held per live transition.", |s| s.bytes_per_item),
            ("pmp_replay_phase", "Curriculum phase of the table.", |s| f64::from(s.phase)),
            ("pmp_replay_blocked_inserts", "Insert calls waiting on the rate limiter.", |s| {
                s.rate_limiter.as_ref().map_or(0.0, |r| r.blocked_inserts as f64)
            }),
            ("pmp_replay_blocked_samples", "Sample calls waiting on the rate limiter.", |s| {
                s.rate_limiter.as_ref().map_or(0.0, |r| r.blocked_samples as f64)
            }),
            ("pmp_replay_timeouts", "Calls that timed out on the rate limiter.", |s| {
                s.rate_limiter
                    .as_ref()
                    .map_or(0.0, |r| (r.insert_timeouts + r.sample_timeouts) as f64)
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
        Duration::from_millis(u64::from(if ms == 0 {
            self.shared.cfg.default_timeout_ms
        } else {
            ms
        }))
    }

    /// Stores one batch (or acknowledges a duplicate), waiting on the limiter.
    async fn insert_one(&self, batch: InsertBatch) -> Result<InsertAck, RpcError> {
        if batch.actor_id.is_empty() || batch.actor_id.len() > MAX_ACTOR_ID {
            return Err(RpcError::invalid(
                INSERT,
                format!(
                    "InsertBatch.actor_id must have 1..={MAX_ACTOR_ID} bytes, got {}",
                    batch.actor_id.len()
                ),
            ));
        }
        if batch.transitions.len() > self.shared.cfg.max_insert_batch {
            return Err(RpcError::invalid(
                INSERT,
                format!(
                    "InsertBatch.transitions has {} items, the limit is {}",
                    batch.transitions.len(),
                    self.shared.cfg.max_insert_batch
                ),
            ));
        }
        let deadline = Instant::now() + self.timeout(batch.timeout_ms);
        let mut counted_blocked = false;
        let result = loop {
            let notified = self.shared.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut st = self.shared.lock(INSERT)?;
                match st.admission(&batch) {
                    Admission::Duplicate => {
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
                    Admission::SkipsAhead { expected } => {
                        break Err(Pending::Refused(RpcError::SkipsAhead {
                            rpc: INSERT,
                            actor: batch.actor_id.clone(),
                            sequence: batch.sequence,
                            expected,
                        }));
                    }
                    Admission::Next => {}
                }
                // A stale batch is dropped without waiting on the limiter; an empty one only
                // moves the sequence on.
                let passes = batch.phase < st.phase
                    || batch.transitions.is_empty()
                    || st.limiter.insert_blocked().is_none();
                if passes {
                    if let Err(source) = st.check_insert(&batch) {
                        break Err(Pending::Refused(RpcError::Refused {
                            rpc: INSERT,
                            context: format!(
                                "actor `{}` batch {}: ",
                                batch.actor_id, batch.sequence
                            ),
                            source,
                        }));
                    }
                    let durable =
                        match self.shared.log(&mut st, INSERT, &Record::Insert(batch.clone())) {
                            Ok(d) => d,
                            Err(e) => break Err(Pending::Refused(e)),
                        };
                    let applied = st.apply_insert(&batch);
                    if counted_blocked {
                        st.blocked_inserts -= 1;
                        counted_blocked = false;
                    }
                    let phase = st.phase;
                    drop(st);
                    let stored = match applied {
                        Applied::Stored(n) => {
                            self.shared.metrics.inserted.add(n);
                            self.shared.metrics.insert_batches.inc();
                            self.shared.changed.notify_waiters();
                            n
                        }
                        Applied::Stale(_) => 0,
                    };
                    let ack = InsertAck {
                        actor_id: batch.actor_id.clone(),
                        sequence: batch.sequence,
                        stored: stored as u32,
                        duplicate: false,
                        phase,
                    };
                    break match durable {
                        Some(d) => Err(Pending::Sync(d, ack)),
                        None => Ok(ack),
                    };
                }
                let why = st.limiter.insert_blocked();
                if Instant::now() >= deadline {
                    st.insert_timeouts += 1;
                    if counted_blocked {
                        st.blocked_inserts -= 1;
                    }
                    return Err(RpcError::Timeout {
                        rpc: INSERT,
                        message: format!(
                            "rate limiter held batch {} of actor `{}` for {} ms: {}",
                            batch.sequence,
                            batch.actor_id,
                            self.timeout(batch.timeout_ms).as_millis(),
                            why.map_or_else(String::new, |w| w.to_string())
                        ),
                    });
                }
                if !counted_blocked {
                    st.blocked_inserts += 1;
                    counted_blocked = true;
                }
            }
            if *self.shared.closing.borrow() {
                break Err(Pending::Refused(RpcError::ShuttingDown { rpc: INSERT }));
            }
            let _ = tokio::time::timeout_at(deadline.into(), notified).await;
        };
        if counted_blocked && let Ok(mut st) = self.shared.lock(INSERT) {
            st.blocked_inserts -= 1;
        }
        match result {
            Ok(ack) => Ok(ack),
            Err(Pending::Refused(status)) => Err(status),
            Err(Pending::Sync((syncer, pos), ack)) => {
                match tokio::task::spawn_blocking(move || syncer.sync_to(pos)).await {
                    Ok(Ok(())) => Ok(ack),
                    Ok(Err(source)) => {
                        tracing::error!(error = %source, "replay log sync failed");
                        Err(RpcError::Log {
                            rpc: INSERT,
                            what: format!(
                                "batch {} of actor `{}` may not be durable",
                                ack.sequence, ack.actor_id
                            ),
                            source,
                        })
                    }
                    Err(e) => Err(RpcError::Internal {
                        rpc: INSERT,
                        message: format!("log sync task: {e}"),
                    }),
                }
            }
        }
    }
}

/// How an insert ends once the table's lock is released.
enum Pending {
    /// Refused (or failed) with this error.
    Refused(RpcError),
    /// Stored; the acknowledgement waits for the log to be synced up to the position.
    Sync((Arc<wal::Syncer>, u64), InsertAck),
}

mod rpc;
mod rpc_error;
mod run;
pub use run::{ReplayHandle, spawn};

#[cfg(test)]
mod tests;
