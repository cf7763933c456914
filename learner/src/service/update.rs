//! The update side: prefetching batches from the replay, the update loop (updates, weights
//! publication, checkpoints, curriculum phases and their evaluation), the training log.

use super::*;
use pmp_model::core::{Cadence, LearnerStep, StepOutcome};
use pmp_model::ddqn::GreedyBatch;

fn publish(sh: &Shared, ddqn: &Ddqn) -> Result<()> {
    let head = wire::weights_to_safetensors(&ddqn.head_weights())?;
    let full = wire::weights_to_safetensors(&ddqn.weights())?;
    let version = ddqn.version();
    sh.weights.send_replace(Arc::new(Published { version, head, full }));
    sh.metrics.weights_version.set(version as f64);
    Ok(())
}

/// A batch ready for an update.
pub(super) struct Prefetched {
    batch: Batch,
    keys: Vec<u64>,
    weights: Option<Vec<f32>>,
}

pub(super) fn prefetch_loop(
    sh: Arc<Shared>,
    rt: tokio::runtime::Handle,
    mut replay: ReplayClient<Transport>,
    tx: crossbeam_channel::Sender<Prefetched>,
    dim: usize,
    prioritized: bool,
) {
    let n = sh.cfg.ddqn.batch_size as u32;
    let min = sh.cfg.ddqn.min_replay as u64;
    let beta = sh.cfg.importance_exponent;
    let mut failures = 0u32;
    announce_dim(&sh, &rt, &mut replay, dim);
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
                    // An empty table may be one that restarted without its state, behind
                    // the curriculum: the actors' batches are refused until it is moved on.
                    align_replay_phase(&sh, &rt, &mut replay, None);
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
        if align_replay_phase(&sh, &rt, &mut replay, Some(sampled.phase)) {
            // Items of an older phase.
            continue;
        }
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

/// Tells the replay the model's embedding size (retrying while it is unreachable): the size
/// comes from the learner, not from whichever insert arrives first.
fn announce_dim(
    sh: &Shared,
    rt: &tokio::runtime::Handle,
    replay: &mut ReplayClient<Transport>,
    dim: usize,
) {
    let mut n = 0u32;
    while !sh.stop.load(Ordering::Acquire) {
        let req = ResetRequest {
            phase: lock(&sh.coord).phase(),
            keep_items: true,
            embedding_dim: dim as u32,
        };
        match rt.block_on(replay.reset(req)) {
            Ok(r) => {
                let r = r.into_inner();
                if r.cleared > 0 {
                    tracing::warn!(
                        dim,
                        cleared = r.cleared,
                        "the replay held embeddings of another size; it cleared them"
                    );
                }
                return;
            }
            Err(s) if s.code() == tonic::Code::Unavailable || s.code() == tonic::Code::Unknown => {
                n += 1;
                std::thread::sleep(pmp_proto::client::Backoff::default().delay(n.min(8)));
            }
            Err(s) => {
                tracing::error!(code = ?s.code(), status = %s.message(), "the replay did not take the model's embedding size");
                return;
            }
        }
    }
}

/// Moves the replay to the learner's phase when it is behind (it restarted without its
/// snapshot and log); `table` is its phase when known, else it is asked. True when it was
/// behind.
fn align_replay_phase(
    sh: &Shared,
    rt: &tokio::runtime::Handle,
    replay: &mut ReplayClient<Transport>,
    table: Option<u32>,
) -> bool {
    let phase = lock(&sh.coord).phase();
    let table = match table {
        Some(t) => t,
        None => match rt.block_on(replay.stats(StatsRequest {})) {
            Ok(s) => s.into_inner().phase,
            Err(_) => return false,
        },
    };
    if table >= phase {
        return false;
    }
    tracing::warn!(
        table,
        phase,
        "the replay is behind the curriculum (restarted without its state); moving it on"
    );
    let req = ResetRequest { phase, keep_items: !sh.cfg.curriculum.reset_replay, embedding_dim: 0 };
    if let Err(e) = rt.block_on(replay.reset(req)) {
        tracing::error!(status = %e.message(), "replay reset failed");
    }
    true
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
        let k = match sh.cfg.curriculum.eval_episodes {
            0 => all.len().max(1),
            k => k,
        };
        let step = all.len().div_ceil(k).max(1);
        let eps: Vec<u32> = all.iter().copied().step_by(step).collect();
        let t0 = Instant::now();
        let lanes = |k| GreedyBatch::for_config(&net, &sh.cfg.ddqn, k);
        let acc = evaluate_batched_with_progress(&sc, &sh.cfg.env, &eps, lanes, &|| {})?;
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

/// Writes a training checkpoint: the model, and the coordinator's state for a restart.
fn save(sh: &Shared, ddqn: &Ddqn, dir: &Path, dataset: &str, phase: u32) -> Result<()> {
    let state = serde_json::to_value(lock(&sh.coord).state())
        .map_err(|e| Error::invalid("coordinator state", e.to_string()))?;
    let extra = serde_json::json!({ "coordinator": state });
    ddqn.save_training(dir, fingerprints(sh, dataset), training_metrics(sh, phase), extra)?;
    Ok(())
}

/// [`save`], and a failure (a full disk, an unwritable directory) is logged and counted
/// instead of ending the training: the previous checkpoints stay, the next one tries again.
fn save_or_log(sh: &Shared, ddqn: &Ddqn, dir: &Path, dataset: &str, phase: u32) {
    if let Err(e) = save(sh, ddqn, dir, dataset, phase) {
        sh.metrics.checkpoint_failures.inc();
        tracing::error!(checkpoint = %dir.display(), error = %e, "checkpoint failed; training goes on");
    }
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

/// Deletes periodic checkpoints beyond the newest `keep` (by update count, then by age: a run
/// started afresh in an old directory keeps its own).
fn prune_periodic(dir: &Path, keep: usize) {
    let Ok(list) = checkpoint::list(dir) else { return };
    let mut periodic: Vec<(std::time::SystemTime, u64, &PathBuf)> = list
        .iter()
        .filter(|(p, _)| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("ddqn-u")))
        .map(|(p, m)| {
            let t = std::fs::metadata(p.join(checkpoint::MANIFEST_FILE))
                .and_then(|md| md.modified())
                .unwrap_or(std::time::UNIX_EPOCH);
            (t, m.step, p)
        })
        .collect();
    periodic.sort();
    if periodic.len() > keep {
        for (_, _, p) in &periodic[..periodic.len() - keep] {
            if let Err(e) = std::fs::remove_dir_all(p) {
                tracing::warn!(path = %p.display(), error = %e, "cannot delete an old checkpoint");
            }
        }
    }
}

/// The checkpoint to resume from under `dir`: the training checkpoint with the most updates
/// (the newest among equals).
pub(super) fn latest_resumable(dir: &Path) -> Option<(PathBuf, u64)> {
    let list = checkpoint::list(dir).ok()?;
    list.into_iter()
        .filter(|(p, _)| Ddqn::has_training_state(p))
        .map(|(p, m)| {
            let t = std::fs::metadata(p.join(checkpoint::MANIFEST_FILE))
                .and_then(|md| md.modified())
                .unwrap_or(std::time::UNIX_EPOCH);
            (m.step, t, p)
        })
        .max()
        .map(|(step, _, p)| (p, step))
}

pub(super) fn update_loop(
    sh: Arc<Shared>,
    ddqn: Ddqn,
    rt: tokio::runtime::Handle,
    mut replay: ReplayClient<Transport>,
    rx: crossbeam_channel::Receiver<Prefetched>,
    prio_tx: tokio::sync::mpsc::Sender<(Vec<u64>, Vec<f32>)>,
) -> Result<()> {
    tch::set_num_threads(sh.cfg.threads.max(1));
    let mut evals: Vec<std::thread::JoinHandle<()>> = Vec::new();
    let mut log = TrainingLog::open(&sh.cfg.out.join(TRAINING_LOG));
    let cadence = Cadence {
        publish_every: sh.cfg.publish_every,
        checkpoint_every: Some(sh.cfg.checkpoint_every),
        ..Cadence::default()
    };
    let mut step = LearnerStep::new(ddqn, cadence)?;
    let result = (|| -> Result<()> {
        loop {
            if sh.stop.load(Ordering::Acquire) {
                return Ok(());
            }
            log.maybe_write(&sh);
            let updates = step.version();
            let phase_end = {
                let mut c = lock(&sh.coord);
                c.phase_done(updates).then(|| (c.phase(), c.dataset().to_string()))
            };
            if let Some((phase, dataset)) = phase_end {
                let name = format!("ddqn-p{phase}-{updates:09}");
                let dir = sh.checkpoints.join(&name);
                save_or_log(&sh, step.ddqn(), &dir, &dataset, phase);
                let finished = {
                    let mut c = lock(&sh.coord);
                    c.advance(updates);
                    c.finished()
                };
                tracing::info!(phase, updates, checkpoint = %name, finished, "curriculum phase done");
                if !finished {
                    sh.metrics.phase.set(f64::from(phase + 1));
                    // Phases move only by the learner: the replay drops batches of older
                    // phases and refuses newer ones.
                    let req = ResetRequest {
                        phase: phase + 1,
                        keep_items: !sh.cfg.curriculum.reset_replay,
                        embedding_dim: 0,
                    };
                    if let Err(e) = rt.block_on(replay.reset(req)) {
                        // The prefetcher moves the replay on when it sees it behind.
                        tracing::error!(status = %e.message(), "replay reset failed");
                    }
                }
                let weights = step.ddqn().policy_weights();
                let sh2 = Arc::clone(&sh);
                // Evaluations overlap (with the replay kept, phases follow each other at
                // once); their results land in phase order, as the training log, TensorBoard
                // (steps must grow) and the gauges read them.
                let before = evals.pop();
                evals.push(std::thread::spawn(move || {
                    let result = evaluate(&sh2, &weights);
                    if let Some(h) = before {
                        let _ = h.join();
                    }
                    match result {
                    Ok(v) => {
                        let path = dir.join("evaluation.json");
                        if let Err(e) = std::fs::write(&path, serde_json::to_vec_pretty(&v).unwrap_or_default()) {
                            tracing::error!(path = %path.display(), error = %e, "cannot write the evaluation");
                        }
                        sh2.metrics.eval.record(phase, &v);
                        let mut p = lock(&sh2.progress);
                        p.evaluations.insert(phase, v);
                        p.evaluation_updates.insert(phase, updates);
                    }
                    Err(e) => tracing::error!(phase, error = %e, "evaluation failed"),
                    }
                }));
                if finished {
                    publish(&sh, step.ddqn())?;
                    return Ok(());
                }
                continue;
            }
            let b = match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(b) => b,
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => continue,
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => return Ok(()),
            };
            let st = match step.step(&b.batch, b.weights.as_deref())? {
                StepOutcome::Updated(st) => st,
                StepOutcome::Skipped { error, in_a_row } => {
                    // The weights are untouched; a run of them means the data is poisoned
                    // (the step fails after `max_skipped_in_a_row`).
                    sh.metrics.skipped_batches.inc();
                    tracing::warn!(error = %error, in_a_row, "batch skipped");
                    continue;
                }
            };
            if b.weights.is_some() {
                let prios: Vec<f32> = st.td.iter().map(|t| t + 1e-3).collect();
                if prio_tx.try_send((b.keys, prios)).is_err() {
                    sh.metrics.dropped_priorities.inc();
                }
            }
            let v = st.version;
            sh.updates.store(v, Ordering::Release);
            sh.metrics.updates.inc();
            {
                let mut p = lock(&sh.progress);
                p.loss_ema = step.loss_ema();
                p.q_ema = step.q_ema();
                p.td_ema = step.td_ema();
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
            if st.publish {
                publish(&sh, step.ddqn())?;
            }
            if st.checkpoint {
                let phase = lock(&sh.coord).phase();
                let dataset = lock(&sh.coord).dataset().to_string();
                let dir = sh.checkpoints.join(format!("ddqn-u{v:09}"));
                save_or_log(&sh, step.ddqn(), &dir, &dataset, phase);
                prune_periodic(&sh.checkpoints, sh.cfg.keep_checkpoints);
            }
        }
    })();
    // The last phase's evaluation first, so that the final line's events include it.
    for e in evals {
        let _ = e.join();
    }
    log.write(&sh);
    sh.done.store(true, Ordering::Release);
    result
}

/// File name of the training log under the learner's output directory.
pub const TRAINING_LOG: &str = "training.jsonl";

/// The training-log fields written to TensorBoard: (tag, field of the log line).
const TENSORBOARD_SCALARS: [(&str, &str); 13] = [
    ("train/loss", "loss"),
    ("train/td_error", "td_error"),
    ("train/mean_q", "mean_q"),
    ("train/mean_return", "mean_return"),
    ("train/r_dis", "r_dis"),
    ("train/r_imit", "r_imit"),
    ("train/r_off_road", "r_off_road"),
    ("train/epsilon", "epsilon"),
    ("train/phase", "phase"),
    ("system/updates_per_s", "updates_per_s"),
    ("system/policy_lag", "policy_lag"),
    ("system/env_steps", "env_steps"),
    ("system/episodes", "episodes"),
];

/// The evaluation metrics written to TensorBoard after each phase (all steps).
const EVAL_SCALARS: [&str; 5] =
    ["mean_reward", "off_road_pct", "near_collision_pct", "uncomfortable_pct", "avg_accel"];

/// Directory of the TensorBoard event files under the learner's output directory.
pub const TENSORBOARD_DIR: &str = "tensorboard";

/// Seconds between two lines of the training log.
const TRAINING_LOG_EVERY: Duration = Duration::from_secs(1);

/// The training curves: one JSON object per line, every [`TRAINING_LOG_EVERY`], with the
/// seconds since the learner started (`t_s`), `phase`, `updates`, `env_steps`,
/// `transitions`, `episodes`, the moving averages `loss`, `mean_q`, `td_error` (mean
/// absolute TD error of the sampled batches), `mean_return` and Algorithm 2's terms per step
/// of the policy's episodes (`r_dis`, `r_imit`, `r_off_road`),
/// `updates_per_s`, the mean `policy_lag` (updates) since the previous line, and `epsilon`:
/// the actors' mean ε from the schedule at their mean step count. Appended across restarts.
///
/// The same values go to TensorBoard event files in [`TENSORBOARD_DIR`] (one file per learner
/// start), as scalars at the update count: `tensorboard --logdir <out>/tensorboard`.
struct TrainingLog {
    file: Option<std::io::BufWriter<std::fs::File>>,
    tensorboard: Option<crate::tensorboard::EventWriter>,
    /// Phases whose evaluation is in the event files already.
    evaluations_written: std::collections::BTreeSet<u32>,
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
        let tb_dir = path.parent().unwrap_or(Path::new(".")).join(TENSORBOARD_DIR);
        let tensorboard = crate::tensorboard::EventWriter::create(&tb_dir)
            .map_err(|e| {
                tracing::warn!(path = %tb_dir.display(), error = %e, "no TensorBoard events: cannot create them");
            })
            .ok();
        TrainingLog {
            file,
            tensorboard,
            evaluations_written: Default::default(),
            t0: Instant::now(),
            last: None,
            lag: (0.0, 0),
        }
    }

    fn maybe_write(&mut self, sh: &Shared) {
        if self.last.is_none_or(|t| t.elapsed() >= TRAINING_LOG_EVERY) {
            self.write(sh);
        }
    }

    fn write(&mut self, sh: &Shared) {
        use std::io::Write;
        self.last = Some(Instant::now());
        if self.file.is_none() && self.tensorboard.is_none() {
            return;
        }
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
                "td_error": p.td_ema,
                "mean_return": p.return_ema,
                "r_dis": p.terms_ema[0],
                "r_imit": p.terms_ema[1],
                "r_off_road": p.terms_ema[2],
                "updates_per_s": p.rate,
                "policy_lag": if n > 0 { sum / n as f64 } else { f64::NAN },
                "epsilon": epsilon,
            })
        };
        if let Some(f) = self.file.as_mut() {
            let ok = writeln!(f, "{line}").and_then(|()| f.flush());
            if let Err(e) = ok {
                tracing::warn!(error = %e, "training log write failed; no further lines");
                self.file = None;
            }
        }
        if let Some(tb) = self.tensorboard.as_mut() {
            let step = line["updates"].as_i64().unwrap_or(0);
            let values: Vec<(&str, f64)> = TENSORBOARD_SCALARS
                .iter()
                .filter_map(|&(tag, key)| line[key].as_f64().map(|v| (tag, v)))
                .collect();
            let evals = {
                let p = lock(&sh.progress);
                pending_evaluations(
                    &p.evaluations,
                    &p.evaluation_updates,
                    &mut self.evaluations_written,
                )
            };
            let mut ok = tb.scalars(step, &values);
            for (at, values) in &evals {
                let refs: Vec<(&str, f64)> = values.iter().map(|(t, v)| (t.as_str(), *v)).collect();
                ok = ok.and_then(|()| tb.scalars(*at, &refs));
            }
            if let Err(e) = ok {
                tracing::warn!(error = %e, "TensorBoard event write failed; no further events");
                self.tensorboard = None;
            }
        }
    }
}

/// The phase evaluations not yet in the event files, in phase order, each at the update count
/// it was taken at, as `eval/<dataset>/<metric>` over all steps of its episodes; marks them
/// written.
fn pending_evaluations(
    evaluations: &std::collections::BTreeMap<u32, serde_json::Value>,
    at: &std::collections::BTreeMap<u32, u64>,
    written: &mut std::collections::BTreeSet<u32>,
) -> Vec<(i64, Vec<(String, f64)>)> {
    let mut out = Vec::new();
    for (phase, v) in evaluations {
        if !written.insert(*phase) {
            continue;
        }
        let step = at.get(phase).copied().unwrap_or(0) as i64;
        let mut values = Vec::new();
        for (dataset, e) in v.as_object().into_iter().flatten() {
            for metric in EVAL_SCALARS {
                if let Some(x) = e["metrics"]["all"][metric].as_f64() {
                    values.push((format!("eval/{dataset}/{metric}"), x));
                }
            }
        }
        out.push((step, values));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::{BTreeMap, BTreeSet};

    fn evaluation(reward: f64) -> serde_json::Value {
        serde_json::json!({"i-80:1700-1715": {"metrics": {"all": {"mean_reward": reward, "off_road_pct": 1.0}}}})
    }

    #[test]
    fn phase_evaluations_that_arrive_together_are_written_in_phase_order_once() {
        // Several phases finish between two log lines (the kept replay lets phases follow
        // each other at once): their events must come out with growing steps.
        let mut evaluations = BTreeMap::new();
        let mut at = BTreeMap::new();
        for phase in (0..16u32).rev() {
            evaluations.insert(phase, evaluation(-f64::from(phase)));
            at.insert(phase, 100 * u64::from(phase) + 7);
        }
        let mut written = BTreeSet::new();
        let first = pending_evaluations(&evaluations, &at, &mut written);
        let steps: Vec<i64> = first.iter().map(|(s, _)| *s).collect();
        assert_eq!(steps, (0..16).map(|p| 100 * p + 7).collect::<Vec<i64>>());
        assert_eq!(
            first[3].1,
            vec![
                ("eval/i-80:1700-1715/mean_reward".to_string(), -3.0),
                ("eval/i-80:1700-1715/off_road_pct".to_string(), 1.0)
            ]
        );
        // Written once: a later line adds only the new phase.
        evaluations.insert(16, evaluation(-16.0));
        at.insert(16, 1607);
        let second = pending_evaluations(&evaluations, &at, &mut written);
        assert_eq!(second.iter().map(|(s, _)| *s).collect::<Vec<_>>(), vec![1607]);
    }
}
