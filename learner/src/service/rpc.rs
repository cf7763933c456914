//! The gRPC side: `pmp.v1.Learner`'s handlers (registration, leases, the weights stream, the
//! checkpoint API, status).

use super::rpc_error::RpcError;
use super::*;

/// Milliseconds an actor waits before asking again when no episode can be leased: the phase's
/// budget is made and its last episodes are out, so the next lease comes with the next phase
/// (the update loop moves it on within its 200 ms wait for a batch). Short, since every
/// environment of the actor may be idle meanwhile; a request is a few hundred bytes.
const WAIT_RETRY_MS: u64 = 100;

/// The gRPC service.
#[derive(Debug, Clone)]
pub struct LearnerService {
    pub(super) sh: Arc<Shared>,
}

type ChunkStream<T> = Pin<Box<dyn Stream<Item = std::result::Result<T, Status>> + Send>>;

fn checkpoint_name_ok(rpc: &'static str, name: &str) -> std::result::Result<(), RpcError> {
    if name.is_empty() || name.len() > 200 || name.contains(['/', '\\']) || name.starts_with('.') {
        return Err(RpcError::invalid(
            rpc,
            format!(
                "checkpoint name `{name}` must be a plain directory name as ListCheckpoints gives it"
            ),
        ));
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
    fn checkpoint_dir(
        &self,
        rpc: &'static str,
        name: &str,
    ) -> std::result::Result<PathBuf, RpcError> {
        checkpoint_name_ok(rpc, name)?;
        let dir = self.sh.checkpoints.join(name);
        if !dir.join(checkpoint::MANIFEST_FILE).exists() {
            return Err(RpcError::NoCheckpoint { rpc, name: name.to_string() });
        }
        Ok(dir)
    }

    fn network(&self, name: &str) -> std::result::Result<(u64, Arc<Mutex<QNetwork>>), RpcError> {
        const ACT: &str = "Act";
        let sh = &self.sh;
        if name.is_empty() {
            let cur = Arc::clone(&*sh.weights.borrow());
            if let Some((v, n)) = lock(&sh.nets).get("")
                && *v == cur.version
            {
                return Ok((*v, Arc::clone(n)));
            }
            let w = wire::weights_from_safetensors(&cur.full).map_err(|e| RpcError::Internal {
                rpc: ACT,
                message: format!("the learner's own weights: {e}"),
            })?;
            let net = QNetwork::from_weights(
                &sh.settings.encoder,
                sh.settings.hidden,
                sh.settings.ego_state,
                &w,
            )
            .map_err(|e| RpcError::Internal {
                rpc: ACT,
                message: format!("the learner's own weights: {e}"),
            })?;
            let net = Arc::new(Mutex::new(net));
            lock(&sh.nets).insert(String::new(), (cur.version, Arc::clone(&net)));
            return Ok((cur.version, net));
        }
        let dir = self.checkpoint_dir(ACT, name)?;
        if let Some((v, n)) = lock(&sh.nets).get(name) {
            return Ok((*v, Arc::clone(n)));
        }
        let m = checkpoint::load_manifest(&dir).map_err(RpcError::model(ACT))?;
        if m.kind != ModelKind::Ddqn {
            return Err(RpcError::WrongKind {
                rpc: ACT,
                name: name.to_string(),
                kind: m.kind.to_string(),
                needs: "ddqn",
            });
        }
        let d = Ddqn::load(&dir).map_err(RpcError::model(ACT))?;
        let net = Arc::new(Mutex::new(d.inference_network().map_err(RpcError::model(ACT))?));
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
        if req.actor_id.is_empty() || req.actor_id.len() > MAX_ACTOR_ID {
            return Err(RpcError::invalid(
                "Register",
                format!(
                    "RegisterRequest.actor_id must have 1..={MAX_ACTOR_ID} bytes, got {}",
                    req.actor_id.len()
                ),
            )
            .into());
        }
        if req.envs > MAX_ENVS {
            return Err(RpcError::invalid(
                "Register",
                format!("RegisterRequest.envs is {}, the limit is {MAX_ENVS}", req.envs),
            )
            .into());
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
            settings: Some(s.to_proto()),
            phase,
        }))
    }

    async fn lease_episodes(
        &self,
        request: Request<LeaseRequest>,
    ) -> std::result::Result<Response<Lease>, Status> {
        let req = request.into_inner();
        if req.max_episodes == 0 && req.renew.is_empty() {
            return Err(RpcError::invalid(
                "LeaseEpisodes",
                "LeaseRequest.max_episodes must be ≥ 1 unless it renews leases",
            )
            .into());
        }
        let now = Instant::now();
        let mut c = lock(&self.sh.coord);
        if !c.is_registered(&req.actor_id) {
            return Err(
                RpcError::NotRegistered { rpc: "LeaseEpisodes", actor: req.actor_id }.into()
            );
        }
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
        let updates = self.sh.updates.load(Ordering::Acquire);
        let answer = c.lease(&req.actor_id, req.request_id, req.max_episodes, updates, now);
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
            LeaseAnswer::Wait => Lease { retry_after_ms: WAIT_RETRY_MS, ..Lease::default() },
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
        check_completion(&req)?;
        let policy = req.results.iter().filter(|r| !r.demonstration);
        let returns: Vec<f64> = policy.clone().map(|r| r.episode_return).collect();
        // Per step, of the policy's episodes that drove at least one step.
        let terms: Vec<[f64; 3]> = policy
            .filter(|r| r.steps > 0)
            .map(|r| [r.r_dis, r.r_imit, r.r_off_road].map(|v| v / f64::from(r.steps)))
            .collect();
        let (outcome, phase) = {
            let mut c = lock(&self.sh.coord);
            (c.complete(&req.actor_id, req.lease_id, &returns, Instant::now()), c.phase())
        };
        if outcome == Completion::Unknown {
            return Err(RpcError::UnknownLease { lease: req.lease_id }.into());
        }
        if outcome == Completion::NotYours {
            return Err(RpcError::NotYourLease { lease: req.lease_id, actor: req.actor_id }.into());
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
            for t in &terms {
                for (ema, v) in p.terms_ema.iter_mut().zip(t) {
                    *ema += 0.05 * (v - *ema);
                }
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
        // A subscriber ahead of us saw a learner that restarted from an older checkpoint:
        // it gets the current weights at once instead of waiting for its version to come by.
        let mut behind = req.after_version > rx.borrow().version;
        if behind {
            tracing::warn!(
                actor = %req.actor_id,
                theirs = req.after_version,
                ours = rx.borrow().version,
                "a subscriber has newer weights than this learner (restarted from a checkpoint); sending ours"
            );
        }
        tokio::spawn(async move {
            let mut after = req.after_version;
            let mut need_encoder = req.include_encoder;
            loop {
                let cur = Arc::clone(&*rx.borrow_and_update());
                if cur.version > after || need_encoder || behind {
                    behind = false;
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
            checkpoint::list(&self.sh.checkpoints).map_err(RpcError::model("ListCheckpoints"))?;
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
        const RPC: &str = "GetCheckpoint";
        let dir = self.checkpoint_dir(RPC, &name)?;
        let m = checkpoint::load_manifest(&dir).map_err(RpcError::model(RPC))?;
        let path = dir.join(checkpoint::MANIFEST_FILE);
        let manifest_json = std::fs::read_to_string(&path).map_err(|source| RpcError::Io {
            rpc: RPC,
            path,
            source,
        })?;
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
        const RPC: &str = "DownloadCheckpoint";
        let dir = self.checkpoint_dir(RPC, &name)?;
        let files = dir_files(&dir);
        let (tx, out) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            for f in files {
                let path = dir.join(&f.path);
                let bytes = match tokio::fs::read(&path).await {
                    Ok(b) => b,
                    Err(source) => {
                        let _ = tx.send(Err(RpcError::Io { rpc: RPC, path, source }.into())).await;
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
        const ACT: &str = "Act";
        if req.grids.is_empty() || req.grids.len() > MAX_ACT_GRIDS {
            return Err(RpcError::invalid(
                ACT,
                format!(
                    "ActRequest.grids must hold 1..={MAX_ACT_GRIDS} grids, got {}",
                    req.grids.len()
                ),
            )
            .into());
        }
        let mut grids: Vec<ContextGrid> = req
            .grids
            .iter()
            .enumerate()
            .map(|(i, b)| wire::grid_from_bytes(b, i))
            .collect::<Result<_>>()
            .map_err(|e| RpcError::invalid(ACT, e.to_string()))?;
        let want = grids.len() * EGO_FEATURES;
        if !req.ego.is_empty() && req.ego.len() != want {
            return Err(RpcError::invalid(
                ACT,
                format!(
                    "ActRequest.ego must hold {EGO_FEATURES} values per grid ({want}), got {}",
                    req.ego.len()
                ),
            )
            .into());
        }
        if let Some(i) = req.ego.iter().position(|v| !v.is_finite() || v.abs() > MAX_ABS_EGO) {
            return Err(RpcError::invalid(
                ACT,
                format!(
                    "ActRequest.ego[{i}] is {}, not a finite number within ±{MAX_ABS_EGO}",
                    req.ego[i]
                ),
            )
            .into());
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
                return Err(RpcError::invalid(
                    ACT,
                    format!(
                        "ActRequest.ego is empty, but this network takes the ego state beside \
                         each grid ({EGO_FEATURES} values per grid)"
                    ),
                ));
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
        .map_err(|e| RpcError::Internal { rpc: ACT, message: format!("inference task: {e}") })?
        .map_err(Status::from)
    }

    async fn status(
        &self,
        _: Request<StatusRequest>,
    ) -> std::result::Result<Response<LearnerStatus>, Status> {
        Ok(Response::new(LearnerService::status(self)))
    }
}

/// Most environments an actor may announce.
pub const MAX_ENVS: u32 = 65_536;
/// Largest |value| of the ego state `Act` accepts (the ego state's values are O(1): offsets
/// in lane widths, tanh-squashed speeds, heading in units of 0.1 rad).
pub const MAX_ABS_EGO: f32 = 1e3;
/// Longest actor id accepted, bytes (the replay's limit too).
pub const MAX_ACTOR_ID: usize = 128;
/// Largest |return| of one episode the learner accepts.
pub const MAX_ABS_RETURN: f64 = 1e9;
/// Largest environment step count one lease may report.
pub const MAX_LEASE_ENV_STEPS: u64 = 100_000_000;

/// Checks the numbers of a completion before any of them is counted: a NaN or huge return
/// would poison the phase's mean for good, a huge step count the counters.
fn check_completion(req: &CompleteLeaseRequest) -> std::result::Result<(), RpcError> {
    let bad = |what: String| Err(RpcError::invalid("CompleteLease", what));
    if req.actor_id.is_empty() || req.actor_id.len() > MAX_ACTOR_ID {
        return bad(format!(
            "CompleteLeaseRequest.actor_id must have 1..={MAX_ACTOR_ID} bytes, got {}",
            req.actor_id.len()
        ));
    }
    for (i, r) in req.results.iter().enumerate() {
        for (field, v) in [
            ("episode_return", r.episode_return),
            ("r_dis", r.r_dis),
            ("r_imit", r.r_imit),
            ("r_off_road", r.r_off_road),
        ] {
            if !v.is_finite() || v.abs() > MAX_ABS_RETURN {
                return bad(format!("results[{i}].{field} is {v}, outside ±{MAX_ABS_RETURN:e}"));
            }
        }
    }
    if req.env_steps > MAX_LEASE_ENV_STEPS {
        return bad(format!(
            "CompleteLeaseRequest.env_steps is {}, more than {MAX_LEASE_ENV_STEPS} for one lease",
            req.env_steps
        ));
    }
    if req.transitions > req.env_steps || req.cruise_dropped > req.env_steps {
        return bad(format!(
            "CompleteLeaseRequest.transitions {} and cruise_dropped {} must not exceed env_steps {}",
            req.transitions, req.cruise_dropped, req.env_steps
        ));
    }
    Ok(())
}
