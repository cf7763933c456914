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

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use tokio_stream::Stream;
use tonic::transport::Channel;
use tonic::{Request, Response, Status};

use pmp_common::action::{Action, Lateral, Longitudinal};
use pmp_common::env::{Env, EnvConfig};
use pmp_common::evaluate::evaluate_policy_on;
use pmp_common::grid::{ContextGrid, EGO_FEATURES};
use pmp_common::policy::{Hold, Policy};
use pmp_proto::metrics::{Counter, Gauge, Registry};
use pmp_proto::v1::learner_server::{Learner, LearnerServer};
use pmp_proto::v1::replay_client::ReplayClient;
use pmp_proto::v1::{
    ActRequest, ActResponse, ActResult, CheckpointFile, CheckpointInfo, CheckpointList,
    CheckpointMeta, CompleteLeaseRequest, CompleteLeaseResponse, DownloadRequest, FileChunk,
    GetCheckpointRequest, LearnerStatus, Lease, LeaseRequest, ListCheckpointsRequest, PhaseStatus,
    RegisterRequest, RegisterResponse, ResetRequest, SampleRequest, StatusRequest,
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

/// Bytes per chunk of streamed weights and checkpoint files.
pub const CHUNK_BYTES: usize = 1 << 20;
/// Most grids one `Act` call may send.
pub const MAX_ACT_GRIDS: usize = 4096;
/// Directory of the checkpoints under the learner's output directory.
pub const CHECKPOINTS_DIR: &str = "checkpoints";

/// Settings of a learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// gRPC listen address. Default `0.0.0.0:50052`.
    pub listen: String,
    /// Prometheus listen address (`None`: none). Default `0.0.0.0:9102`.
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
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            listen: "0.0.0.0:50052".into(),
            metrics_listen: Some("0.0.0.0:9102".into()),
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
    return_ema: f64,
    lag_sum: f64,
    lag_n: u64,
    rate: f64,
    rate_mark: Option<(Instant, u64)>,
    evaluations: HashMap<u32, serde_json::Value>,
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

fn publish(sh: &Shared, ddqn: &Ddqn) -> Result<()> {
    let head = wire::weights_to_safetensors(&ddqn.head_weights())?;
    let full = wire::weights_to_safetensors(&ddqn.weights())?;
    let version = ddqn.version();
    sh.weights.send_replace(Arc::new(Published { version, head, full }));
    sh.metrics.weights_version.set(version as f64);
    Ok(())
}

/// A batch ready for an update.
struct Prefetched {
    batch: Batch,
    keys: Vec<u64>,
    weights: Option<Vec<f32>>,
}

fn prefetch_loop(
    sh: Arc<Shared>,
    rt: tokio::runtime::Handle,
    mut replay: ReplayClient<Channel>,
    tx: crossbeam_channel::Sender<Prefetched>,
    dim: usize,
    prioritized: bool,
) {
    let n = sh.cfg.ddqn.batch_size as u32;
    let min = sh.cfg.ddqn.min_replay as u64;
    let beta = sh.cfg.importance_exponent;
    let mut failures = 0u32;
    while !sh.stop.load(Ordering::Acquire) && !sh.done.load(Ordering::Acquire) {
        let req = SampleRequest { batch_size: n, timeout_ms: sh.cfg.sample_timeout_ms };
        let r = rt.block_on(async {
            tokio::time::timeout(
                Duration::from_millis(u64::from(sh.cfg.sample_timeout_ms) + 5000),
                replay.sample(req),
            )
            .await
        });
        let sampled = match r {
            Ok(Ok(resp)) => {
                failures = 0;
                resp.into_inner()
            }
            Ok(Err(status)) => {
                sh.metrics.sample_waits.inc();
                if status.code() == tonic::Code::DeadlineExceeded {
                    tracing::debug!(status = %status.message(), "replay not ready to sample");
                } else {
                    failures += 1;
                    let wait = pmp_proto::client::Backoff::default().delay(failures.min(8));
                    tracing::warn!(code = ?status.code(), status = %status.message(), retry_in_ms = wait.as_millis() as u64, "sampling failed");
                    std::thread::sleep(wait);
                }
                continue;
            }
            Err(_) => {
                tracing::warn!("replay Sample call hung; retrying");
                continue;
            }
        };
        sh.metrics.replay_size.set(sampled.table_size as f64);
        if sampled.table_size < min {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        }
        let mut batch = Batch::new(dim);
        if let Err(e) = wire::push_transitions(&mut batch, &sampled.transitions) {
            tracing::error!(error = %e, "replay returned a batch the model cannot take");
            std::thread::sleep(Duration::from_millis(500));
            continue;
        }
        let weights = prioritized.then(|| {
            let size = sampled.table_size.max(1) as f64;
            let w: Vec<f64> =
                sampled.probabilities.iter().map(|&p| (size * p.max(1e-12)).powf(-beta)).collect();
            let max = w.iter().copied().fold(f64::MIN_POSITIVE, f64::max);
            w.iter().map(|x| (x / max) as f32).collect()
        });
        if tx.send(Prefetched { batch, keys: sampled.keys, weights }).is_err() {
            return;
        }
        sh.metrics.prefetch_depth.set(tx.len() as f64);
    }
}

/// Greedy actions of a shared network on rebuilt observations.
struct NetPolicy {
    net: Arc<Mutex<QNetwork>>,
    grid: ContextGrid,
    hold: Hold,
}

impl Policy for NetPolicy {
    fn name(&self) -> &str {
        "ddqn"
    }

    fn act(&mut self, env: &Env) -> Action {
        let (net, grid) = (&self.net, &mut self.grid);
        self.hold.act(env, || {
            env.observe(grid);
            let mut net = lock(net);
            let (_, q) = net.forward(std::iter::once(&*grid));
            let a = q.argmax(1, false).int64_value(&[0]);
            Action::from_index(a as usize).unwrap_or(Action::CRUISE)
        })
    }
}

/// Evaluates `weights` greedily on the test datasets; returns JSON by dataset.
fn evaluate(sh: &Shared, weights: &Weights) -> Result<serde_json::Value> {
    let net = Arc::new(Mutex::new(QNetwork::from_weights(
        &sh.settings.encoder,
        sh.settings.hidden,
        sh.settings.ego_state,
        weights,
    )?));
    let mut out = serde_json::Map::new();
    for name in &sh.cfg.curriculum.test {
        let dn = DatasetName::parse(name)?;
        let sc = sh.data.scenario(&dn)?;
        let all = dn.episodes(&sc);
        let k = sh.cfg.curriculum.eval_episodes.max(1);
        let step = all.len().div_ceil(k).max(1);
        let eps: Vec<u32> = all.iter().copied().step_by(step).collect();
        let t0 = Instant::now();
        let acc = evaluate_policy_on(&sc, &sh.cfg.env, &eps, || NetPolicy {
            net: Arc::clone(&net),
            grid: ContextGrid::new(),
            hold: Hold::new(sh.settings.decision_period),
        })?;
        let m = acc.finish();
        tracing::info!(dataset = %name, episodes = eps.len(), seconds = t0.elapsed().as_secs_f64(), "evaluation done");
        out.insert(
            name.clone(),
            serde_json::json!({ "window": sc.ds.name, "episodes": eps.len(), "metrics": m }),
        );
    }
    Ok(serde_json::Value::Object(out))
}

fn fingerprints(sh: &Shared, dataset: &str) -> Vec<DataFingerprint> {
    DatasetName::parse(dataset)
        .and_then(|n| sh.data.scenario(&n))
        .map(|sc| vec![DataFingerprint::of(&sc.ds)])
        .unwrap_or_default()
}

fn training_metrics(sh: &Shared, phase: u32) -> serde_json::Value {
    let p = lock(&sh.progress);
    serde_json::json!({
        "phase": phase,
        "updates": sh.updates.load(Ordering::Relaxed),
        "env_steps": sh.metrics.env_steps.get(),
        "transitions": sh.metrics.transitions.get(),
        "episodes": sh.metrics.episodes.get(),
        "loss": p.loss_ema,
        "mean_q": p.q_ema,
        "mean_return": p.return_ema,
        "policy_lag": if p.lag_n > 0 { p.lag_sum / p.lag_n as f64 } else { 0.0 },
    })
}

/// Deletes periodic checkpoints beyond the newest `keep`.
fn prune_periodic(dir: &Path, keep: usize) {
    let Ok(list) = checkpoint::list(dir) else { return };
    let periodic: Vec<&PathBuf> = list
        .iter()
        .map(|(p, _)| p)
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("ddqn-u")))
        .collect();
    if periodic.len() > keep {
        for p in &periodic[..periodic.len() - keep] {
            if let Err(e) = std::fs::remove_dir_all(p) {
                tracing::warn!(path = %p.display(), error = %e, "cannot delete an old checkpoint");
            }
        }
    }
}

fn update_loop(
    sh: Arc<Shared>,
    mut ddqn: Ddqn,
    rt: tokio::runtime::Handle,
    mut replay: ReplayClient<Channel>,
    rx: crossbeam_channel::Receiver<Prefetched>,
    prio_tx: tokio::sync::mpsc::UnboundedSender<(Vec<u64>, Vec<f32>)>,
) -> Result<()> {
    tch::set_num_threads(sh.cfg.threads.max(1));
    let mut evals: Vec<std::thread::JoinHandle<()>> = Vec::new();
    let mut log = TrainingLog::open(&sh.cfg.out.join(TRAINING_LOG));
    let result = (|| -> Result<()> {
        loop {
            if sh.stop.load(Ordering::Acquire) {
                return Ok(());
            }
            log.maybe_write(&sh);
            let updates = ddqn.version();
            let phase_end = {
                let mut c = lock(&sh.coord);
                c.phase_done(updates).then(|| (c.phase(), c.dataset().to_string()))
            };
            if let Some((phase, dataset)) = phase_end {
                let name = format!("ddqn-p{phase}-{updates:09}");
                let dir = sh.checkpoints.join(&name);
                ddqn.save(&dir, fingerprints(&sh, &dataset), training_metrics(&sh, phase))?;
                let finished = {
                    let mut c = lock(&sh.coord);
                    c.advance(updates);
                    c.finished()
                };
                tracing::info!(phase, updates, checkpoint = %name, finished, "curriculum phase done");
                if !finished {
                    sh.metrics.phase.set(f64::from(phase + 1));
                    if sh.cfg.curriculum.reset_replay {
                        let r = rt.block_on(replay.reset(ResetRequest { phase: phase + 1 }));
                        if let Err(e) = r {
                            tracing::error!(status = %e.message(), "replay reset failed");
                        }
                    }
                }
                let weights = ddqn.weights();
                let sh2 = Arc::clone(&sh);
                evals.push(std::thread::spawn(move || match evaluate(&sh2, &weights) {
                    Ok(v) => {
                        let path = dir.join("evaluation.json");
                        if let Err(e) = std::fs::write(&path, serde_json::to_vec_pretty(&v).unwrap_or_default()) {
                            tracing::error!(path = %path.display(), error = %e, "cannot write the evaluation");
                        }
                        lock(&sh2.progress).evaluations.insert(phase, v);
                    }
                    Err(e) => tracing::error!(phase, error = %e, "evaluation failed"),
                }));
                if finished {
                    publish(&sh, &ddqn)?;
                    return Ok(());
                }
                continue;
            }
            let b = match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(b) => b,
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => continue,
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => return Ok(()),
            };
            let (stats, td) = ddqn.update_weighted(&b.batch, b.weights.as_deref())?;
            if b.weights.is_some() {
                let prios: Vec<f32> = td.iter().map(|t| t + 1e-3).collect();
                let _ = prio_tx.send((b.keys, prios));
            }
            let v = ddqn.version();
            sh.updates.store(v, Ordering::Release);
            sh.metrics.updates.inc();
            {
                let mut p = lock(&sh.progress);
                let a = if v < 20 { 1.0 / v as f64 } else { 0.05 };
                p.loss_ema += a * (stats.loss - p.loss_ema);
                p.q_ema += a * (stats.mean_q - p.q_ema);
                sh.metrics.loss.set(p.loss_ema);
                sh.metrics.mean_q.set(p.q_ema);
                let now = Instant::now();
                match p.rate_mark {
                    Some((t, u)) if now.duration_since(t) >= Duration::from_secs(2) => {
                        p.rate = (v - u) as f64 / now.duration_since(t).as_secs_f64();
                        p.rate_mark = Some((now, v));
                        sh.metrics.updates_per_s.set(p.rate);
                    }
                    None => p.rate_mark = Some((now, v)),
                    _ => {}
                }
            }
            if v.is_multiple_of(sh.cfg.publish_every) {
                publish(&sh, &ddqn)?;
            }
            if v.is_multiple_of(sh.cfg.checkpoint_every) {
                let phase = lock(&sh.coord).phase();
                let dataset = lock(&sh.coord).dataset().to_string();
                let dir = sh.checkpoints.join(format!("ddqn-u{v:09}"));
                ddqn.save(&dir, fingerprints(&sh, &dataset), training_metrics(&sh, phase))?;
                prune_periodic(&sh.checkpoints, sh.cfg.keep_checkpoints);
            }
        }
    })();
    log.write(&sh);
    for e in evals {
        let _ = e.join();
    }
    sh.done.store(true, Ordering::Release);
    result
}

/// File name of the training log under the learner's output directory.
pub const TRAINING_LOG: &str = "training.jsonl";

/// Seconds between two lines of the training log.
const TRAINING_LOG_EVERY: Duration = Duration::from_secs(1);

/// The training curves: one JSON object per line, every [`TRAINING_LOG_EVERY`], with the
/// seconds since the learner started (`t_s`), `phase`, `updates`, `env_steps`,
/// `transitions`, `episodes`, the moving averages `loss`, `mean_q` and `mean_return`,
/// `updates_per_s`, the mean `policy_lag` (updates) since the previous line, and `epsilon`:
/// the actors' mean ε from the schedule at their mean step count. Appended across restarts.
struct TrainingLog {
    file: Option<std::io::BufWriter<std::fs::File>>,
    t0: Instant,
    last: Option<Instant>,
    lag: (f64, u64),
}

impl TrainingLog {
    fn open(path: &Path) -> TrainingLog {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| {
                tracing::warn!(path = %path.display(), error = %e, "no training log: cannot open it");
            })
            .ok()
            .map(std::io::BufWriter::new);
        TrainingLog { file, t0: Instant::now(), last: None, lag: (0.0, 0) }
    }

    fn maybe_write(&mut self, sh: &Shared) {
        if self.last.is_none_or(|t| t.elapsed() >= TRAINING_LOG_EVERY) {
            self.write(sh);
        }
    }

    fn write(&mut self, sh: &Shared) {
        use std::io::Write;
        self.last = Some(Instant::now());
        let Some(f) = self.file.as_mut() else { return };
        let env_steps = sh.metrics.env_steps.get();
        let actors = sh.settings.expected_actors.max(1);
        // Every actor follows the one schedule over all actors' environment steps.
        let epsilon =
            (0..actors).map(|i| sh.settings.epsilon.epsilon(i, actors, env_steps)).sum::<f64>()
                / actors as f64;
        let phase = lock(&sh.coord).phase();
        let line = {
            let p = lock(&sh.progress);
            let (sum, n) = (p.lag_sum - self.lag.0, p.lag_n - self.lag.1);
            self.lag = (p.lag_sum, p.lag_n);
            serde_json::json!({
                "t_s": self.t0.elapsed().as_secs_f64(),
                "phase": phase,
                "updates": sh.updates.load(Ordering::Relaxed),
                "env_steps": env_steps,
                "transitions": sh.metrics.transitions.get(),
                "episodes": sh.metrics.episodes.get(),
                "loss": p.loss_ema,
                "mean_q": p.q_ema,
                "mean_return": p.return_ema,
                "updates_per_s": p.rate,
                "policy_lag": if n > 0 { sum / n as f64 } else { f64::NAN },
                "epsilon": epsilon,
            })
        };
        let ok = writeln!(f, "{line}").and_then(|()| f.flush());
        if let Err(e) = ok {
            tracing::warn!(error = %e, "training log write failed; no further lines");
            self.file = None;
        }
    }
}

/// The gRPC service.
#[derive(Debug, Clone)]
pub struct LearnerService {
    sh: Arc<Shared>,
}

type ChunkStream<T> = Pin<Box<dyn Stream<Item = std::result::Result<T, Status>> + Send>>;

fn checkpoint_name_ok(name: &str) -> std::result::Result<(), Status> {
    if name.is_empty() || name.len() > 200 || name.contains(['/', '\\']) || name.starts_with('.') {
        return Err(Status::invalid_argument(format!(
            "checkpoint name `{name}` must be a plain directory name as ListCheckpoints gives it"
        )));
    }
    Ok(())
}

fn dir_files(dir: &Path) -> Vec<CheckpointFile> {
    let mut files: Vec<CheckpointFile> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_file())
        .map(|e| CheckpointFile {
            path: e.file_name().to_string_lossy().into_owned(),
            size: e.metadata().map(|m| m.len()).unwrap_or(0),
        })
        .collect();
    files.sort_by(|a, b| a.path.cmp(&b.path));
    files
}

fn info_of(dir: &Path, m: &checkpoint::Manifest) -> CheckpointInfo {
    let mut metrics = m.metrics.clone();
    if let Ok(b) = std::fs::read(dir.join("evaluation.json"))
        && let Ok(ev) = serde_json::from_slice::<serde_json::Value>(&b)
    {
        if !metrics.is_object() {
            metrics = serde_json::json!({});
        }
        metrics["evaluation"] = ev;
    }
    let phase = m.metrics.get("phase").and_then(|p| p.as_u64()).unwrap_or(0) as u32;
    CheckpointInfo {
        name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        kind: m.kind.to_string(),
        step: m.step,
        phase,
        created_unix_ms: m.created_unix_ms,
        metrics_json: serde_json::to_string(&metrics).unwrap_or_else(|_| "{}".into()),
        bytes: dir_files(dir).iter().map(|f| f.size).sum(),
    }
}

impl LearnerService {
    fn checkpoint_dir(&self, name: &str) -> std::result::Result<PathBuf, Status> {
        checkpoint_name_ok(name)?;
        let dir = self.sh.checkpoints.join(name);
        if !dir.join(checkpoint::MANIFEST_FILE).exists() {
            return Err(Status::not_found(format!("no checkpoint named `{name}`")));
        }
        Ok(dir)
    }

    fn network(&self, name: &str) -> std::result::Result<(u64, Arc<Mutex<QNetwork>>), Status> {
        let sh = &self.sh;
        if name.is_empty() {
            let cur = Arc::clone(&*sh.weights.borrow());
            if let Some((v, n)) = lock(&sh.nets).get("")
                && *v == cur.version
            {
                return Ok((*v, Arc::clone(n)));
            }
            let w = wire::weights_from_safetensors(&cur.full)
                .map_err(|e| Status::internal(e.to_string()))?;
            let net = QNetwork::from_weights(
                &sh.settings.encoder,
                sh.settings.hidden,
                sh.settings.ego_state,
                &w,
            )
            .map_err(|e| Status::internal(e.to_string()))?;
            let net = Arc::new(Mutex::new(net));
            lock(&sh.nets).insert(String::new(), (cur.version, Arc::clone(&net)));
            return Ok((cur.version, net));
        }
        let dir = self.checkpoint_dir(name)?;
        if let Some((v, n)) = lock(&sh.nets).get(name) {
            return Ok((*v, Arc::clone(n)));
        }
        let m = checkpoint::load_manifest(&dir).map_err(|e| Status::internal(e.to_string()))?;
        if m.kind != ModelKind::Ddqn {
            return Err(Status::failed_precondition(format!(
                "Act: checkpoint `{name}` is a {} model; act needs a ddqn checkpoint",
                m.kind
            )));
        }
        let d = Ddqn::load(&dir).map_err(|e| Status::internal(e.to_string()))?;
        let net = Arc::new(Mutex::new(
            d.inference_network().map_err(|e| Status::internal(e.to_string()))?,
        ));
        let mut nets = lock(&sh.nets);
        if nets.len() > 8 {
            nets.retain(|k, _| k.is_empty());
        }
        nets.insert(name.to_string(), (m.step, Arc::clone(&net)));
        Ok((m.step, net))
    }

    fn status(&self) -> LearnerStatus {
        let sh = &self.sh;
        let updates = sh.updates.load(Ordering::Relaxed);
        let c = lock(&sh.coord);
        let p = lock(&sh.progress);
        let phases = c
            .progress(updates)
            .into_iter()
            .map(|ph| PhaseStatus {
                phase: ph.phase,
                dataset: ph.dataset,
                episodes: ph.required,
                episodes_done: ph.completed,
                updates: ph.updates,
                update_budget: ph.update_budget,
                evaluation_json: p
                    .evaluations
                    .get(&ph.phase)
                    .map(|v| v.to_string())
                    .unwrap_or_default(),
            })
            .collect();
        LearnerStatus {
            phase: c.phase(),
            finished: c.finished(),
            updates,
            weights_version: sh.weights.borrow().version,
            env_steps: sh.metrics.env_steps.get(),
            transitions: sh.metrics.transitions.get(),
            episodes: sh.metrics.episodes.get(),
            actors: c.actors() as u32,
            leases_outstanding: c.outstanding() as u32,
            leases_expired: c.expired(),
            updates_per_s: p.rate,
            mean_loss: p.loss_ema,
            mean_return: p.return_ema,
            policy_lag_mean: if p.lag_n > 0 { p.lag_sum / p.lag_n as f64 } else { 0.0 },
            phases,
        }
    }
}

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(
        &self,
        request: Request<RegisterRequest>,
    ) -> std::result::Result<Response<RegisterResponse>, Status> {
        let req = request.into_inner();
        if req.actor_id.is_empty() || req.actor_id.len() > 128 {
            return Err(Status::invalid_argument(format!(
                "Register: RegisterRequest.actor_id must have 1..=128 bytes, got {}",
                req.actor_id.len()
            )));
        }
        let (index, phase) = {
            let mut c = lock(&self.sh.coord);
            (c.register(&req.actor_id), c.phase())
        };
        let s = &self.sh.settings;
        let epsilon = s.epsilon.final_epsilon(index as usize, s.expected_actors);
        tracing::info!(actor = %req.actor_id, index, envs = req.envs, epsilon, "actor registered");
        Ok(Response::new(RegisterResponse {
            actor_index: index,
            epsilon,
            settings_json: serde_json::to_string(s).map_err(|e| Status::internal(e.to_string()))?,
            phase,
        }))
    }

    async fn lease_episodes(
        &self,
        request: Request<LeaseRequest>,
    ) -> std::result::Result<Response<Lease>, Status> {
        let req = request.into_inner();
        if req.max_episodes == 0 && req.renew.is_empty() {
            return Err(Status::invalid_argument(
                "LeaseEpisodes: LeaseRequest.max_episodes must be ≥ 1 unless it renews leases",
            ));
        }
        let now = Instant::now();
        let mut c = lock(&self.sh.coord);
        let renewed = c.renew(&req.actor_id, &req.renew, now);
        let timeout = c.config().lease_timeout_s;
        if req.max_episodes == 0 {
            return Ok(Response::new(Lease {
                renewed,
                lease_timeout_s: timeout,
                env_steps: self.sh.metrics.env_steps.get(),
                finished: c.finished(),
                ..Lease::default()
            }));
        }
        let answer = c.lease(&req.actor_id, req.request_id, req.max_episodes, now);
        drop(c);
        let mut lease = match answer {
            LeaseAnswer::Granted(g) => Lease {
                lease_id: g.id,
                phase: g.phase,
                dataset: g.dataset,
                episodes: g.episodes,
                deadline_ms: g.timeout.as_millis() as u64,
                finished: false,
                retry_after_ms: 0,
                ..Lease::default()
            },
            LeaseAnswer::Wait => Lease { retry_after_ms: 500, ..Lease::default() },
            LeaseAnswer::Finished => Lease { finished: true, ..Lease::default() },
        };
        lease.renewed = renewed;
        lease.lease_timeout_s = timeout;
        lease.env_steps = self.sh.metrics.env_steps.get();
        Ok(Response::new(lease))
    }

    async fn complete_lease(
        &self,
        request: Request<CompleteLeaseRequest>,
    ) -> std::result::Result<Response<CompleteLeaseResponse>, Status> {
        let req = request.into_inner();
        let returns: Vec<f64> = req.results.iter().map(|r| r.episode_return).collect();
        let (outcome, phase) = {
            let mut c = lock(&self.sh.coord);
            (c.complete(req.lease_id, &returns, Instant::now()), c.phase())
        };
        if outcome == Completion::Unknown {
            return Err(Status::not_found(format!(
                "CompleteLease: lease {} was never granted",
                req.lease_id
            )));
        }
        if outcome == Completion::Counted {
            let m = &self.sh.metrics;
            m.env_steps.add(req.env_steps);
            m.transitions.add(req.transitions);
            m.episodes.add(req.results.len() as u64);
            let updates = self.sh.updates.load(Ordering::Relaxed);
            let mut p = lock(&self.sh.progress);
            let lag = updates.saturating_sub(req.weights_version) as f64;
            p.lag_sum += lag;
            p.lag_n += 1;
            m.policy_lag.set(lag);
            for r in &returns {
                p.return_ema += 0.05 * (r - p.return_ema);
            }
        }
        Ok(Response::new(CompleteLeaseResponse {
            duplicate: outcome == Completion::Duplicate,
            expired: outcome == Completion::Expired,
            phase,
        }))
    }

    type SubscribeWeightsStream = ChunkStream<WeightsChunk>;

    async fn subscribe_weights(
        &self,
        request: Request<WeightsRequest>,
    ) -> std::result::Result<Response<Self::SubscribeWeightsStream>, Status> {
        let req = request.into_inner();
        let mut rx = self.sh.weights.subscribe();
        let (tx, out) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            let mut after = req.after_version;
            let mut need_encoder = req.include_encoder;
            loop {
                let cur = Arc::clone(&*rx.borrow_and_update());
                if cur.version > after || need_encoder {
                    let file = if need_encoder { &cur.full } else { &cur.head };
                    let total = file.len() as u64;
                    let chunks: Vec<&[u8]> = file.chunks(CHUNK_BYTES).collect();
                    let last = chunks.len().saturating_sub(1);
                    for (i, c) in chunks.iter().enumerate() {
                        let msg = WeightsChunk {
                            version: cur.version,
                            offset: (i * CHUNK_BYTES) as u64,
                            data: c.to_vec(),
                            total_size: total,
                            last: i == last,
                            includes_encoder: need_encoder,
                        };
                        if tx.send(Ok(msg)).await.is_err() {
                            return;
                        }
                    }
                    after = cur.version;
                    need_encoder = false;
                }
                if rx.changed().await.is_err() {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(out))))
    }

    async fn list_checkpoints(
        &self,
        _: Request<ListCheckpointsRequest>,
    ) -> std::result::Result<Response<CheckpointList>, Status> {
        let list =
            checkpoint::list(&self.sh.checkpoints).map_err(|e| Status::internal(e.to_string()))?;
        let mut checkpoints: Vec<CheckpointInfo> =
            list.iter().map(|(d, m)| info_of(d, m)).collect();
        checkpoints.sort_by_key(|c| (c.created_unix_ms, c.step));
        Ok(Response::new(CheckpointList { checkpoints }))
    }

    async fn get_checkpoint(
        &self,
        request: Request<GetCheckpointRequest>,
    ) -> std::result::Result<Response<CheckpointMeta>, Status> {
        let name = request.into_inner().name;
        let dir = self.checkpoint_dir(&name)?;
        let m = checkpoint::load_manifest(&dir).map_err(|e| Status::internal(e.to_string()))?;
        let manifest_json = std::fs::read_to_string(dir.join(checkpoint::MANIFEST_FILE))
            .map_err(|e| Status::internal(format!("reading the manifest: {e}")))?;
        Ok(Response::new(CheckpointMeta {
            info: Some(info_of(&dir, &m)),
            manifest_json,
            files: dir_files(&dir),
        }))
    }

    type DownloadCheckpointStream = ChunkStream<FileChunk>;

    async fn download_checkpoint(
        &self,
        request: Request<DownloadRequest>,
    ) -> std::result::Result<Response<Self::DownloadCheckpointStream>, Status> {
        let name = request.into_inner().name;
        let dir = self.checkpoint_dir(&name)?;
        let files = dir_files(&dir);
        let (tx, out) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            for f in files {
                let bytes = match tokio::fs::read(dir.join(&f.path)).await {
                    Ok(b) => b,
                    Err(e) => {
                        let _ = tx
                            .send(Err(Status::internal(format!("reading {}: {e}", f.path))))
                            .await;
                        return;
                    }
                };
                let n = bytes.len().div_ceil(CHUNK_BYTES).max(1);
                for i in 0..n {
                    let data =
                        bytes[i * CHUNK_BYTES..((i + 1) * CHUNK_BYTES).min(bytes.len())].to_vec();
                    let msg = FileChunk {
                        path: f.path.clone(),
                        offset: (i * CHUNK_BYTES) as u64,
                        data,
                        last: i + 1 == n,
                    };
                    if tx.send(Ok(msg)).await.is_err() {
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(out))))
    }

    async fn act(
        &self,
        request: Request<ActRequest>,
    ) -> std::result::Result<Response<ActResponse>, Status> {
        let req = request.into_inner();
        if req.grids.is_empty() || req.grids.len() > MAX_ACT_GRIDS {
            return Err(Status::invalid_argument(format!(
                "Act: ActRequest.grids must hold 1..={MAX_ACT_GRIDS} grids, got {}",
                req.grids.len()
            )));
        }
        let mut grids: Vec<ContextGrid> = req
            .grids
            .iter()
            .enumerate()
            .map(|(i, b)| wire::grid_from_bytes(b, i))
            .collect::<Result<_>>()
            .map_err(|e| Status::invalid_argument(format!("Act: {e}")))?;
        let want = grids.len() * EGO_FEATURES;
        if !req.ego.is_empty() && req.ego.len() != want {
            return Err(Status::invalid_argument(format!(
                "Act: ActRequest.ego must hold {EGO_FEATURES} values per grid ({want}), got {}",
                req.ego.len()
            )));
        }
        if let Some(i) = req.ego.iter().position(|v| !v.is_finite()) {
            return Err(Status::invalid_argument(format!(
                "Act: ActRequest.ego[{i}] is {}, not a finite number",
                req.ego[i]
            )));
        }
        for (g, e) in grids.iter_mut().zip(req.ego.chunks_exact(EGO_FEATURES)) {
            let mut ego = [0.0; EGO_FEATURES];
            ego.copy_from_slice(e);
            g.set_ego(ego);
        }
        let has_ego = !req.ego.is_empty();
        let svc = self.clone();
        let name = req.checkpoint;
        tokio::task::spawn_blocking(move || {
            let (version, net) = svc.network(&name)?;
            let mut net = lock(&net);
            if net.ego_state() && !has_ego {
                return Err(Status::invalid_argument(format!(
                    "Act: ActRequest.ego is empty, but this network takes the ego state beside \
                     each grid ({EGO_FEATURES} values per grid)"
                )));
            }
            let (_, q) = net.forward(grids.iter());
            let n = grids.len();
            let mut vals = vec![0f32; n * 20];
            q.to_kind(tch::Kind::Float).copy_data(&mut vals, n * 20);
            let results = vals
                .chunks_exact(20)
                .map(|qv| {
                    let (best, _) =
                        qv.iter().enumerate().fold((0, f32::NEG_INFINITY), |acc, (i, &v)| {
                            if v > acc.1 { (i, v) } else { acc }
                        });
                    let a = Action::from_index(best).unwrap_or(Action::CRUISE);
                    ActResult {
                        q_values: qv.to_vec(),
                        action: best as u32,
                        lateral: Lateral::label(a.lateral).into(),
                        longitudinal: Longitudinal::label(a.longitudinal).into(),
                    }
                })
                .collect();
            Ok(Response::new(ActResponse { results, version }))
        })
        .await
        .map_err(|e| Status::internal(format!("Act: {e}")))?
    }

    async fn status(
        &self,
        _: Request<StatusRequest>,
    ) -> std::result::Result<Response<LearnerStatus>, Status> {
        Ok(Response::new(LearnerService::status(self)))
    }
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
    let coord = Coordinator::new(cfg.curriculum.clone(), episodes)?;

    // The DDQN is made on its own thread (libtorch state stays there); it reports its
    // encoder and first weights back.
    let (init_tx, init_rx) =
        std::sync::mpsc::channel::<Result<(EncoderConfig, Published, usize)>>();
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
            let d = match made {
                Ok(d) => d,
                Err(e) => {
                    let _ = init_tx.send(Err(e));
                    return None;
                }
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
                    let _ = init_tx.send(Ok((d.encoder_config().clone(), p, d.embedding_dim())));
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
    let (encoder_cfg, first, dim) = tokio::task::spawn_blocking(move || init_rx.recv())
        .await
        .map_err(|e| Error::invalid("learner", e.to_string()))?
        .map_err(|_| Error::invalid("learner", "the DDQN thread ended early"))??;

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
    };
    metrics.weights_version.set(first.version as f64);
    let settings = ActorSettings {
        encoder: encoder_cfg,
        hidden: cfg.ddqn.hidden,
        ego_state: cfg.ddqn.ego_state,
        env: cfg.env.clone(),
        n_step: cfg.ddqn.n_step,
        decision_period: cfg.ddqn.decision_period,
        gamma: cfg.ddqn.gamma,
        epsilon: cfg.ddqn.epsilon.clone(),
        expected_actors: cfg.expected_actors,
        cruise_keep_every: cfg.cruise_keep_every,
        send_batch: cfg.send_batch,
        lease_timeout_s: cfg.curriculum.lease_timeout_s,
    };
    let checkpoints = cfg.out.join(CHECKPOINTS_DIR);
    std::fs::create_dir_all(&checkpoints).map_err(|e| Error::io(&checkpoints, e))?;
    let (wtx, _) = watch::channel(Arc::new(first));
    let sh = Arc::new(Shared {
        cfg: cfg.clone(),
        settings,
        coord: Mutex::new(coord),
        weights: wtx,
        progress: Mutex::new(Progress::default()),
        updates: AtomicU64::new(0),
        stop: AtomicBool::new(false),
        done: AtomicBool::new(false),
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
    let replay = ReplayClient::new(
        pmp_proto::client::endpoint(&cfg.replay)
            .map_err(|e| Error::invalid("learner.replay", e.to_string()))?
            .connect_lazy(),
    )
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

    let (prio_tx, mut prio_rx) = tokio::sync::mpsc::unbounded_channel::<(Vec<u64>, Vec<f32>)>();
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
                let r = update_loop(sh_u, d, rt, r, brx, prio_tx);
                if let Err(e) = &r {
                    tracing::error!(error = %e, "update thread failed");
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
    let (_reporter, health) = pmp_proto::serve::health(&["pmp.v1.Learner"]).await;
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
            tokio::select! {
                _ = stop_rx => {}
                _ = done => tracing::info!("curriculum done; learner exits"),
                _ = async { if on_signal { pmp_proto::serve::shutdown_signal().await } else { std::future::pending().await } } => {}
            }
            let _ = fired_tx.send(());
        };
        let serve = tonic::transport::Server::builder()
            .trace_fn(pmp_proto::serve::request_span)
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
