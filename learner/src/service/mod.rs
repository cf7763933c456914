//! The learner service (`pmp.v1.Learner`): coordinator, DDQN updates, weights stream and the
//! checkpoint API.
//!
//! Threads and tasks:
//!
//! - **prefetch** (a thread): samples batches from the replay server ahead of need (`prefetch`
//!   batches wait in a bounded channel), decodes them into [`Batch`]es with their importance
//!   weights; retries while the replay is starting, restarting or rate limiting.
//! - **updates** (a thread, never the async runtime): owns the [`Ddqn`], runs one update per
//!   batch, sends new priorities back (prioritized replay), publishes the head's weights every
//!   `publish_every` updates, checkpoints every `checkpoint_every` updates, and ends curriculum
//!   phases: checkpoint, replay reset, evaluation on the test datasets (in its own thread).
//! - **gRPC** (tokio): register, leases, weights subscriptions (server streaming, in chunks),
//!   checkpoint list / metadata / download / act, status; plus health, reflection and the
//!   Prometheus endpoint.
//!
//! Rooms: this file (configuration, shared state, [`spawn`]), `update.rs` (prefetch, the
//! update loop, evaluation, the training log), `rpc.rs` (the gRPC handlers).

use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use pmp_proto::auth::Transport;
use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use pmp_common::action::{Action, Lateral, Longitudinal};
use pmp_common::env::EnvConfig;
use pmp_common::evaluate::evaluate_batched_with_progress;
use pmp_common::grid::{ContextGrid, EGO_FEATURES};
use pmp_proto::metrics::{Counter, Gauge, Registry};
use pmp_proto::v1::learner_server::{Learner, LearnerServer};
use pmp_proto::v1::replay_client::ReplayClient;
use pmp_proto::v1::{
    ActRequest, ActResponse, ActResult, CheckpointFile, CheckpointInfo, CheckpointList,
    CheckpointMeta, CompleteLeaseRequest, CompleteLeaseResponse, DownloadRequest, FileChunk,
    GetCheckpointRequest, LearnerStatus, Lease, LeaseRequest, ListCheckpointsRequest, PhaseStatus,
    RegisterRequest, RegisterResponse, ResetRequest, SampleRequest, StatsRequest, StatusRequest,
    UpdatePrioritiesRequest, WeightsChunk, WeightsRequest,
};

use crate::coordinator::{Completion, Coordinator, CurriculumConfig, LeaseAnswer};
use crate::local::EncoderSource;
use crate::{Error, Result};
use pmp_model::checkpoint::{self, DataFingerprint, ModelKind};
use pmp_model::core::ActorSettings;
use pmp_model::data::{DataSource, DatasetName};
use pmp_model::ddqn::{Batch, Ddqn, DdqnConfig, QNetwork, Weights};
use pmp_model::encoder::EncoderConfig;
use pmp_model::wire;

mod rpc;
mod rpc_error;
mod update;

pub use rpc::LearnerService;
pub use rpc_error::RpcError;
use update::{Prefetched, prefetch_loop, update_loop};
pub use update::{TENSORBOARD_DIR, TRAINING_LOG};

/// Bytes per chunk of streamed weights and checkpoint files.
pub const CHUNK_BYTES: usize = 1 << 20;
/// Most grids one `Act` call may send.
pub const MAX_ACT_GRIDS: usize = 4096;
/// Priority updates queued for the replay at most (each one batch's keys and TD errors).
pub const PRIORITY_QUEUE: usize = 64;
/// Directory of the checkpoints under the learner's output directory.
pub const CHECKPOINTS_DIR: &str = "checkpoints";

/// Settings of a learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// gRPC listen address. Default `127.0.0.1:50052` (loopback: serving other machines is a
    /// choice, `0.0.0.0:50052`).
    pub listen: String,
    /// Prometheus listen address (`None`: none). Default `127.0.0.1:9102`.
    pub metrics_listen: Option<String>,
    /// Replay server address. Default `http://127.0.0.1:50051`.
    pub replay: String,
    /// Output directory (checkpoints under `checkpoints/`). Default `runs/learner`.
    pub out: PathBuf,
    /// DDQN hyper-parameters (its replay fields `min_replay` and `batch_size` apply here;
    /// capacity and ratio belong to the replay server).
    pub ddqn: DdqnConfig,
    /// Encoder architecture of a random encoder.
    pub encoder: EncoderConfig,
    /// Environment settings shared with the actors.
    pub env: EnvConfig,
    /// The curriculum and leases.
    pub curriculum: CurriculumConfig,
    /// Actors expected, for the Ape-X ε spread. Default 4.
    pub expected_actors: usize,
    /// Updates between weight publications. Default 50.
    pub publish_every: u64,
    /// Updates between periodic checkpoints. Default 1000.
    pub checkpoint_every: u64,
    /// Periodic checkpoints kept (older ones are deleted; phase checkpoints are kept). Default 3.
    pub keep_checkpoints: usize,
    /// Batches sampled ahead of need. Default 4.
    pub prefetch: usize,
    /// Timeout of one Sample call, milliseconds. Default 2000.
    pub sample_timeout_ms: u32,
    /// β of the importance weights under prioritized replay. Default 0.4.
    pub importance_exponent: f64,
    /// Stop serving once the curriculum is done and evaluated. Default false (keep
    /// answering checkpoint queries until SIGTERM).
    pub exit_when_done: bool,
    /// Keep 1 in this many same-lane-and-cruise transitions at the actors. Default 2.
    pub cruise_keep_every: u32,
    /// Transitions per insert batch at the actors. Default 64.
    pub send_batch: usize,
    /// libtorch threads of the update thread. Default 1.
    pub threads: i32,
    /// Token table (`ROLE TOKEN` lines, [`pmp_proto::auth`]): when set, every call but health
    /// and reflection needs a bearer token of a role that may make it. Default none.
    pub auth_tokens: Option<PathBuf>,
    /// TLS certificate chain (PEM, [`pmp_proto::tls`]): with `tls_key`, the learner speaks
    /// TLS only (clients use `https://` addresses). Default none (plain text).
    pub tls_cert: Option<PathBuf>,
    /// The private key of `tls_cert` (PEM). Default none.
    pub tls_key: Option<PathBuf>,
    /// CA of the clients' certificates (PEM): with it, only clients showing a certificate it
    /// signed get past the handshake (mutual TLS). Default none.
    #[serde(default)]
    pub tls_client_ca: Option<PathBuf>,
    /// Continue from the newest training checkpoint under `out` when there is one (weights,
    /// target head, optimizer, update count, curriculum progress and open leases). Default
    /// true; false starts afresh (old checkpoints stay until pruned).
    pub resume: bool,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            listen: "127.0.0.1:50052".into(),
            metrics_listen: Some("127.0.0.1:9102".into()),
            replay: "http://127.0.0.1:50051".into(),
            out: PathBuf::from("runs/learner"),
            ddqn: DdqnConfig::default(),
            encoder: EncoderConfig::default(),
            env: EnvConfig::default(),
            curriculum: CurriculumConfig::default(),
            expected_actors: 4,
            publish_every: 50,
            checkpoint_every: 1000,
            keep_checkpoints: 3,
            prefetch: 4,
            sample_timeout_ms: 2000,
            importance_exponent: 0.4,
            exit_when_done: false,
            cruise_keep_every: 2,
            send_batch: 64,
            threads: 1,
            auth_tokens: None,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            resume: true,
        }
    }
}

/// One published weights version, as safetensors files.
#[derive(Debug, Default)]
struct Published {
    version: u64,
    /// The head's tensors only.
    head: Vec<u8>,
    /// Encoder and head.
    full: Vec<u8>,
}

#[derive(Debug, Default)]
struct Progress {
    loss_ema: f64,
    q_ema: f64,
    td_ema: f64,
    return_ema: f64,
    /// Moving averages of the policy's episodes' `r_dis`, `r_imit` and `r_off_road` per step.
    terms_ema: [f64; 3],
    lag_sum: f64,
    lag_n: u64,
    rate: f64,
    rate_mark: Option<(Instant, u64)>,
    /// Each finished phase's evaluation, in phase order (TensorBoard's steps must grow, so
    /// the training log writes them in this order).
    evaluations: BTreeMap<u32, serde_json::Value>,
    /// The update count at which each phase's evaluation was taken.
    evaluation_updates: BTreeMap<u32, u64>,
}

struct Metrics {
    updates: Counter,
    weights_version: Gauge,
    updates_per_s: Gauge,
    loss: Gauge,
    mean_q: Gauge,
    env_steps: Counter,
    transitions: Counter,
    episodes: Counter,
    policy_lag: Gauge,
    prefetch_depth: Gauge,
    replay_size: Gauge,
    phase: Gauge,
    sample_waits: Counter,
    dropped_priorities: Counter,
    skipped_batches: Counter,
    checkpoint_failures: Counter,
    /// The last phase evaluation, mean over the test windows (all steps).
    eval: EvalGauges,
}

/// The learner's last phase evaluation as gauges: each the mean over the curriculum's test
/// windows of one metric over all steps of their episodes.
struct EvalGauges {
    phase: Gauge,
    mean_reward: Gauge,
    off_road_pct: Gauge,
    near_collision_pct: Gauge,
    uncomfortable_pct: Gauge,
}

impl EvalGauges {
    /// Sets the gauges from one phase's evaluation (`evaluation.json`'s layout: one entry per
    /// test window with its `metrics`).
    fn record(&self, phase: u32, evaluation: &serde_json::Value) {
        let mean = |metric: &str| -> Option<f64> {
            let v: Vec<f64> = evaluation
                .as_object()?
                .values()
                .filter_map(|e| e["metrics"]["all"][metric].as_f64())
                .filter(|x| x.is_finite())
                .collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        for (gauge, metric) in [
            (&self.mean_reward, "mean_reward"),
            (&self.off_road_pct, "off_road_pct"),
            (&self.near_collision_pct, "near_collision_pct"),
            (&self.uncomfortable_pct, "uncomfortable_pct"),
        ] {
            if let Some(x) = mean(metric) {
                gauge.set(x);
            }
        }
        self.phase.set(f64::from(phase));
    }
}

/// State shared by the gRPC handlers and the threads.
struct Shared {
    cfg: LearnerConfig,
    settings: ActorSettings,
    coord: Mutex<Coordinator>,
    weights: watch::Sender<Arc<Published>>,
    progress: Mutex<Progress>,
    updates: AtomicU64,
    stop: AtomicBool,
    done: AtomicBool,
    /// Why the update thread stopped on an error: the learner turns NOT_SERVING and exits
    /// with it (a supervisor restarts it).
    failed: Mutex<Option<String>>,
    metrics: Metrics,
    data: Arc<DataSource>,
    checkpoints: PathBuf,
    /// Networks loaded for `Act`, by checkpoint name (`""`: the current weights, with their
    /// version).
    nets: Mutex<HashMap<String, (u64, Arc<Mutex<QNetwork>>)>>,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").finish_non_exhaustive()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// A running learner.
#[derive(Debug)]
pub struct LearnerHandle {
    /// gRPC address.
    pub addr: SocketAddr,
    /// Metrics address.
    pub metrics_addr: Option<SocketAddr>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<()>>,
}

impl LearnerHandle {
    /// Stops the learner and waits for it.
    pub async fn shutdown(mut self) -> Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.wait().await
    }

    /// Waits until the learner stops by itself (signal, or the curriculum done with
    /// `exit_when_done`).
    pub async fn wait(self) -> Result<()> {
        self.task.await.map_err(|e| Error::invalid("learner", format!("task failed: {e}")))?
    }
}

/// Starts a learner on the current tokio runtime (multi-threaded). `data` resolves dataset
/// names; `encoder` gives the frozen encoder.
pub async fn spawn(
    cfg: LearnerConfig,
    data: Arc<DataSource>,
    encoder: EncoderSource,
    on_signal: bool,
) -> Result<LearnerHandle> {
    cfg.ddqn.validate()?;
    cfg.curriculum.validate()?;
    let auth = pmp_proto::auth::AuthLayer::from_file(cfg.auth_tokens.as_deref())
        .map_err(|e| Error::invalid("learner.auth_tokens", e.to_string()))?;
    let grpc = pmp_proto::tls::server_builder(
        cfg.tls_cert.as_deref(),
        cfg.tls_key.as_deref(),
        cfg.tls_client_ca.as_deref(),
    )
    .map_err(|e| Error::invalid("learner.tls", e.to_string()))?;
    for (what, v) in [
        ("learner.publish_every", cfg.publish_every),
        ("learner.checkpoint_every", cfg.checkpoint_every),
        ("learner.prefetch", cfg.prefetch as u64),
        ("learner.send_batch", cfg.send_batch as u64),
        ("learner.cruise_keep_every", u64::from(cfg.cruise_keep_every)),
        ("learner.expected_actors", cfg.expected_actors as u64),
    ] {
        if v == 0 {
            return Err(Error::invalid(what, "must be at least 1"));
        }
    }
    // The phases' episodes (loading each dataset once: parse, predictions, labels).
    let mut episodes = Vec::new();
    for p in &cfg.curriculum.phases {
        let n = DatasetName::parse(&p.dataset)?;
        let d = Arc::clone(&data);
        let sc = tokio::task::spawn_blocking(move || d.scenario(&n).map(|s| (n, s)))
            .await
            .map_err(|e| Error::invalid("learner", e.to_string()))??;
        episodes.push(sc.0.episodes(&sc.1));
    }
    let mut coord = Coordinator::new(cfg.curriculum.clone(), episodes)?;
    let checkpoints = cfg.out.join(CHECKPOINTS_DIR);
    let resume_from = if cfg.resume { update::latest_resumable(&checkpoints) } else { None };

    // The DDQN is made on its own thread (libtorch state stays there); it reports its
    // encoder and first weights back.
    type Init = (EncoderConfig, Published, usize, Option<serde_json::Value>);
    let (init_tx, init_rx) = std::sync::mpsc::channel::<Result<Init>>();
    let resume_dir = resume_from.as_ref().map(|(p, _)| p.clone());
    let (ddqn_tx, ddqn_rx) = std::sync::mpsc::channel::<Arc<Shared>>();
    let ddqn_cfg = cfg.ddqn.clone();
    let enc_cfg = cfg.encoder.clone();
    let threads = cfg.threads;
    type Spawned = (Arc<Shared>, Ddqn);
    let (run_tx, run_rx) = std::sync::mpsc::channel::<Spawned>();
    let builder = std::thread::Builder::new().name("pmp-learner-init".into());
    let init = builder
        .spawn(move || {
            tch::set_num_threads(threads.max(1));
            let made = match &encoder {
                EncoderSource::Random { seed } => Ddqn::new(&ddqn_cfg, &enc_cfg, *seed),
                EncoderSource::Checkpoint(dir) => {
                    Ddqn::with_imitation_encoder(&ddqn_cfg, dir, &enc_cfg)
                }
            };
            let mut d = match made {
                Ok(d) => d,
                Err(e) => {
                    let _ = init_tx.send(Err(e));
                    return None;
                }
            };
            let resumed = match &resume_dir {
                Some(dir) => match d.restore_training(dir) {
                    Ok(extra) => Some(extra),
                    Err(e) => {
                        let _ = init_tx.send(Err(e));
                        return None;
                    }
                },
                None => None,
            };
            let first = (|| -> Result<Published> {
                Ok(Published {
                    version: d.version(),
                    head: wire::weights_to_safetensors(&d.head_weights())?,
                    full: wire::weights_to_safetensors(&d.weights())?,
                })
            })();
            match first {
                Ok(p) => {
                    let _ = init_tx.send(Ok((
                        d.encoder_config().clone(),
                        p,
                        d.embedding_dim(),
                        resumed,
                    )));
                }
                Err(e) => {
                    let _ = init_tx.send(Err(e));
                    return None;
                }
            }
            let sh = ddqn_rx.recv().ok()?;
            let _ = run_tx.send((sh, d));
            Some(())
        })
        .map_err(|e| Error::io("thread", e))?;
    let (encoder_cfg, first, dim, resumed) = tokio::task::spawn_blocking(move || init_rx.recv())
        .await
        .map_err(|e| Error::invalid("learner", e.to_string()))?
        .map_err(|_| Error::invalid("learner", "the DDQN thread ended early"))??;
    if let (Some((dir, step)), Some(extra)) = (&resume_from, resumed) {
        let state: crate::coordinator::CoordinatorState =
            serde_json::from_value(extra["coordinator"].clone()).map_err(|e| {
                Error::invalid("learner", format!("{}: coordinator state: {e}", dir.display()))
            })?;
        coord.restore(state, Instant::now())?;
        tracing::info!(
            checkpoint = %dir.display(),
            updates = step,
            phase = coord.phase(),
            leases = coord.outstanding(),
            "learner resumed from its checkpoint"
        );
    }

    let registry = Registry::new();
    let metrics = Metrics {
        updates: registry.counter("pmp_learner_updates_total", "DDQN updates."),
        weights_version: registry
            .gauge("pmp_learner_weights_version", "Version of the published weights."),
        updates_per_s: registry
            .gauge("pmp_learner_updates_per_second", "Updates per second (last 2 s)."),
        loss: registry.gauge("pmp_learner_loss", "Huber loss (moving average)."),
        mean_q: registry
            .gauge("pmp_learner_mean_q", "Mean Q(s, a) of sampled batches (moving average)."),
        env_steps: registry.counter(
            "pmp_learner_env_steps_total",
            "Environment steps reported by completed leases.",
        ),
        transitions: registry.counter(
            "pmp_learner_transitions_total",
            "Transitions actors sent for completed leases.",
        ),
        episodes: registry.counter("pmp_learner_episodes_total", "Episodes completed."),
        policy_lag: registry.gauge(
            "pmp_learner_policy_lag",
            "Updates between the learner and the weights of the last completed lease.",
        ),
        prefetch_depth: registry
            .gauge("pmp_learner_prefetch_depth", "Sampled batches waiting for an update."),
        replay_size: registry
            .gauge("pmp_learner_replay_size", "Replay size seen by the last sample."),
        phase: registry.gauge("pmp_learner_phase", "Curriculum phase."),
        sample_waits: registry.counter(
            "pmp_learner_sample_waits_total",
            "Sample calls that returned no batch (rate limited, replay down).",
        ),
        dropped_priorities: registry.counter(
            "pmp_learner_dropped_priority_updates_total",
            "Priority updates dropped because the queue to the replay was full.",
        ),
        checkpoint_failures: registry.counter(
            "pmp_learner_checkpoint_failures_total",
            "Checkpoints that could not be written (the previous ones are kept).",
        ),
        eval: EvalGauges {
            phase: registry.gauge(
                "pmp_learner_eval_phase",
                "Curriculum phase of the last evaluation (the gauges pmp_learner_eval_*).",
            ),
            mean_reward: registry.gauge(
                "pmp_learner_eval_mean_reward",
                "Last phase evaluation: mean reward per step, mean over the test windows.",
            ),
            off_road_pct: registry.gauge(
                "pmp_learner_eval_off_road_pct",
                "Last phase evaluation: off-road steps, percent, mean over the test windows.",
            ),
            near_collision_pct: registry.gauge(
                "pmp_learner_eval_near_collision_pct",
                "Last phase evaluation: near-collision steps, percent, mean over the test windows.",
            ),
            uncomfortable_pct: registry.gauge(
                "pmp_learner_eval_uncomfortable_pct",
                "Last phase evaluation: uncomfortable (jerk) steps, percent, mean over the test windows.",
            ),
        },
        skipped_batches: registry.counter(
            "pmp_learner_skipped_batches_total",
            "Sampled batches whose loss was not finite (not applied).",
        ),
    };
    metrics.weights_version.set(first.version as f64);
    metrics.phase.set(f64::from(coord.phase()));
    let first_version = first.version;
    let settings = ActorSettings::of_run(
        &cfg.ddqn,
        encoder_cfg,
        cfg.env.clone(),
        cfg.expected_actors,
        cfg.cruise_keep_every,
        cfg.send_batch,
        cfg.curriculum.lease_timeout_s,
    );
    std::fs::create_dir_all(&checkpoints).map_err(|e| Error::io(&checkpoints, e))?;
    let (wtx, _) = watch::channel(Arc::new(first));
    let sh = Arc::new(Shared {
        cfg: cfg.clone(),
        settings,
        coord: Mutex::new(coord),
        weights: wtx,
        progress: Mutex::new(Progress::default()),
        updates: AtomicU64::new(first_version),
        stop: AtomicBool::new(false),
        done: AtomicBool::new(false),
        failed: Mutex::new(None),
        metrics,
        data,
        checkpoints,
        nets: Mutex::new(HashMap::new()),
    });
    {
        let s = Arc::clone(&sh);
        registry.gauge_fn("pmp_learner_actors", "Registered actors.", move || {
            lock(&s.coord).actors() as f64
        });
        let s = Arc::clone(&sh);
        registry.gauge_fn(
            "pmp_learner_leases_outstanding",
            "Leases granted and not completed.",
            move || lock(&s.coord).outstanding() as f64,
        );
    }

    // The replay: connected lazily (it may start after us); calls retry.
    let replay = ReplayClient::new(pmp_proto::auth::transport(
        pmp_proto::client::endpoint(&cfg.replay)
            .map_err(|e| Error::invalid("learner.replay", e.to_string()))?
            .connect_lazy(),
    ))
    .max_decoding_message_size(pmp_proto::MAX_MESSAGE_BYTES)
    .max_encoding_message_size(pmp_proto::MAX_MESSAGE_BYTES);
    let prioritized = match tokio::time::timeout(
        Duration::from_secs(2),
        replay.clone().stats(pmp_proto::v1::StatsRequest {}),
    )
    .await
    {
        Ok(Ok(s)) => s.into_inner().sampler == "prioritized",
        _ => false,
    };
    tracing::info!(prioritized, "replay sampler");

    // Bounded: while the replay is slow or away the update thread drops priority updates (the
    // items keep their old priorities) instead of queueing them without limit.
    let (prio_tx, mut prio_rx) = tokio::sync::mpsc::channel::<(Vec<u64>, Vec<f32>)>(PRIORITY_QUEUE);
    {
        let mut r = replay.clone();
        tokio::spawn(async move {
            while let Some((keys, priorities)) = prio_rx.recv().await {
                if let Err(e) =
                    r.update_priorities(UpdatePrioritiesRequest { keys, priorities }).await
                {
                    tracing::debug!(status = %e.message(), "priority update failed");
                }
            }
        });
    }

    let rt = tokio::runtime::Handle::current();
    let (btx, brx) = crossbeam_channel::bounded::<Prefetched>(cfg.prefetch);
    let prefetch = {
        let (sh, rt, r) = (Arc::clone(&sh), rt.clone(), replay.clone());
        std::thread::Builder::new()
            .name("pmp-prefetch".into())
            .spawn(move || prefetch_loop(sh, rt, r, btx, dim, prioritized))
            .map_err(|e| Error::io("thread", e))?
    };
    ddqn_tx
        .send(Arc::clone(&sh))
        .map_err(|_| Error::invalid("learner", "the DDQN thread ended"))?;
    let (sh_u, d) = tokio::task::spawn_blocking(move || run_rx.recv())
        .await
        .map_err(|e| Error::invalid("learner", e.to_string()))?
        .map_err(|_| Error::invalid("learner", "the DDQN thread ended"))?;
    let _ = init.join();
    let updates = {
        let (rt, r) = (rt.clone(), replay.clone());
        std::thread::Builder::new()
            .name("pmp-updates".into())
            .spawn(move || {
                let sh_f = Arc::clone(&sh_u);
                let r = update_loop(sh_u, d, rt, r, brx, prio_tx);
                if let Err(e) = &r {
                    tracing::error!(error = %e, "update thread failed; the learner stops");
                    *lock(&sh_f.failed) = Some(e.to_string());
                }
                r
            })
            .map_err(|e| Error::io("thread", e))?
    };

    let (listener, addr) = pmp_proto::serve::bind(&cfg.listen)
        .await
        .map_err(|e| Error::invalid("learner.listen", e.to_string()))?;
    let (mstop_tx, mstop_rx) = tokio::sync::oneshot::channel::<()>();
    let metrics_addr = match &cfg.metrics_listen {
        Some(m) => {
            let (ml, maddr) = pmp_proto::serve::bind(m)
                .await
                .map_err(|e| Error::invalid("learner.metrics_listen", e.to_string()))?;
            tokio::spawn(pmp_proto::metrics::serve(ml, registry, async move {
                let _ = mstop_rx.await;
            }));
            Some(maddr)
        }
        None => None,
    };
    let (reporter, health) = pmp_proto::serve::health(&["pmp.v1.Learner"]).await;
    let reflection =
        pmp_proto::serve::reflection().map_err(|e| Error::invalid("learner", e.to_string()))?;
    let svc = LearnerService { sh: Arc::clone(&sh) };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    tracing::info!(%addr, metrics = ?metrics_addr, out = %cfg.out.display(), "learner listening");
    let sh_task = Arc::clone(&sh);
    let exit_when_done = cfg.exit_when_done;
    let task = tokio::spawn(async move {
        let (fired_tx, fired_rx) = tokio::sync::oneshot::channel::<()>();
        let sh_wait = Arc::clone(&sh_task);
        let stop = async move {
            let done = async {
                loop {
                    if exit_when_done && sh_wait.done.load(Ordering::Acquire) {
                        return;
                    }
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
            };
            let failed = async {
                loop {
                    if lock(&sh_wait.failed).is_some() {
                        return;
                    }
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
            };
            tokio::select! {
                _ = stop_rx => {}
                _ = done => tracing::info!("curriculum done; learner exits"),
                _ = failed => {
                    // Health checks see it before the port closes.
                    pmp_proto::serve::set_not_serving(&reporter, &["pmp.v1.Learner"]).await;
                }
                _ = async { if on_signal { pmp_proto::serve::shutdown_signal().await } else { std::future::pending().await } } => {}
            }
            let _ = fired_tx.send(());
        };
        let serve = grpc
            .trace_fn(pmp_proto::serve::request_span)
            .layer(auth)
            .add_service(health)
            .add_service(reflection)
            .add_service(
                LearnerServer::new(svc)
                    .max_decoding_message_size(pmp_proto::MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(pmp_proto::MAX_MESSAGE_BYTES),
            )
            .serve_with_incoming_shutdown(pmp_proto::serve::incoming(listener), stop);
        let served = pmp_proto::serve::with_grace(serve, fired_rx).await;
        let _ = mstop_tx.send(());
        sh_task.stop.store(true, Ordering::Release);
        let joined = tokio::task::spawn_blocking(move || {
            let u = updates.join();
            let _ = prefetch.join();
            u
        })
        .await
        .map_err(|e| Error::invalid("learner", e.to_string()))?;
        served.map_err(|e| Error::invalid("learner server", e.to_string()))?;
        match joined {
            Ok(r) => r?,
            Err(_) => return Err(Error::invalid("learner", "the update thread panicked")),
        }
        tracing::info!("learner stopped");
        Ok(())
    });
    Ok(LearnerHandle { addr, metrics_addr, stop: Some(stop_tx), task })
}
