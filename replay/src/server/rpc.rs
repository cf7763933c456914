//! The `pmp.v1.Replay` service: each RPC's handler over the [`ReplayService`]'s store,
//! rate limiter, write-ahead log and stream records.

use super::*;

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
        let mut closing = self.shared.closing.subscribe();
        tokio::spawn(async move {
            loop {
                let next = tokio::select! {
                    m = inbound.message() => m,
                    _ = async { let _ = closing.wait_for(|c| *c).await; } => {
                        let _ = tx.send(Err(RpcError::ShuttingDown { rpc: INSERT }.into())).await;
                        break;
                    }
                };
                let batch = match next {
                    Ok(Some(b)) => b,
                    Ok(None) => break,
                    Err(e) => {
                        // Most often a message over the size limit: the client must hear why
                        // its stream ended, not a clean close.
                        tracing::warn!(code = ?e.code(), error = %e.message(), "insert stream ended with an error");
                        let status = match e.code() {
                            tonic::Code::OutOfRange | tonic::Code::ResourceExhausted => {
                                RpcError::TooLarge {
                                    rpc: INSERT,
                                    message: format!(
                                        "an InsertBatch exceeds the message limit of {} bytes: {}",
                                        pmp_proto::MAX_MESSAGE_BYTES,
                                        e.message()
                                    ),
                                }
                                .into()
                            }
                            _ => e,
                        };
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let r = svc.insert_one(batch).await.map_err(|e| {
                    tracing::warn!(error = %e, "insert refused");
                    Status::from(e)
                });
                let failed = r.is_err();
                if tx.send(r).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn sample(
        &self,
        request: Request<SampleRequest>,
    ) -> Result<Response<SampledBatch>, Status> {
        let req = request.into_inner();
        if req.batch_size == 0 || req.batch_size > self.shared.cfg.max_sample_batch {
            return Err(RpcError::invalid(
                SAMPLE,
                format!(
                    "SampleRequest.batch_size must lie in 1..={}, got {}",
                    self.shared.cfg.max_sample_batch, req.batch_size
                ),
            )
            .into());
        }
        let timeout = self.timeout(req.timeout_ms);
        let deadline = Instant::now() + timeout;
        let mut counted_blocked = false;
        loop {
            let notified = self.shared.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut st = self.shared.lock(SAMPLE)?;
                let size = st.store.len() as u64;
                match st.limiter.sample_blocked(size) {
                    None => {
                        let n = req.batch_size as usize;
                        let drawn = st.store.sample(n).map_err(|e| RpcError::Internal {
                            rpc: SAMPLE,
                            message: e.to_string(),
                        })?;
                        st.note_samples(n as u64);
                        if let Err(e) = self.shared.log(&mut st, SAMPLE, &Record::Samples(n as u64))
                        {
                            // The draw happened; only the counters would be off after a crash.
                            tracing::warn!(error = %e, "sample not logged");
                        }
                        if counted_blocked {
                            st.blocked_samples -= 1;
                        }
                        let phase = st.phase;
                        drop(st);
                        self.shared.metrics.sampled.add(n as u64);
                        self.shared.metrics.sample_calls.inc();
                        self.shared.changed.notify_waiters();
                        return Ok(Response::new(drawn.into_batch(size, phase)));
                    }
                    Some(why) => {
                        if Instant::now() >= deadline {
                            st.sample_timeouts += 1;
                            if counted_blocked {
                                st.blocked_samples -= 1;
                            }
                            return Err(RpcError::Timeout {
                                rpc: SAMPLE,
                                message: format!(
                                    "rate limiter held the call for {} ms: {why}",
                                    timeout.as_millis()
                                ),
                            }
                            .into());
                        }
                        if !counted_blocked {
                            st.blocked_samples += 1;
                            counted_blocked = true;
                        }
                    }
                }
            }
            if *self.shared.closing.borrow() {
                if let Ok(mut st) = self.shared.lock(SAMPLE)
                    && counted_blocked
                {
                    st.blocked_samples -= 1;
                }
                return Err(RpcError::ShuttingDown { rpc: SAMPLE }.into());
            }
            let _ = tokio::time::timeout_at(deadline.into(), notified).await;
        }
    }

    async fn update_priorities(
        &self,
        request: Request<UpdatePrioritiesRequest>,
    ) -> Result<Response<UpdatePrioritiesResponse>, Status> {
        let req = request.into_inner();
        let mut st = self.shared.lock(PRIORITIES)?;
        let (updated, missing) =
            st.store.update_priorities(&req.keys, &req.priorities).map_err(|source| {
                RpcError::Store { rpc: PRIORITIES, context: String::new(), source }
            })?;
        if updated > 0
            && st.store.sampler() == SamplerKind::Prioritized
            && let Err(e) = self.shared.log(&mut st, PRIORITIES, &Record::Priorities(req))
        {
            tracing::warn!(error = %e, "priorities not logged");
        }
        Ok(Response::new(UpdatePrioritiesResponse { updated, missing }))
    }

    async fn reset(
        &self,
        request: Request<ResetRequest>,
    ) -> Result<Response<ResetResponse>, Status> {
        let req = request.into_inner();
        let configured = self.shared.cfg.embedding_dim;
        let dim = req.embedding_dim as usize;
        if dim > MAX_EMBEDDING_DIM {
            return Err(RpcError::invalid(
                RESET,
                format!("ResetRequest.embedding_dim {dim} exceeds {MAX_EMBEDDING_DIM}"),
            )
            .into());
        }
        if dim != 0 && configured != 0 && dim != configured {
            return Err(RpcError::Precondition {
                rpc: RESET,
                message: format!(
                    "this replay is configured for {configured}-value embeddings, the learner's model has {dim}"
                ),
            }
            .into());
        }
        let (cleared, durable) = {
            let mut st = self.shared.lock(RESET)?;
            let moves = st.check_reset(req.phase).map_err(|source| RpcError::Refused {
                rpc: RESET,
                context: String::new(),
                source,
            })?;
            let resizes = dim != 0 && dim != st.store.dim();
            if moves || resizes {
                let rec = Record::Reset(req.phase, req.keep_items, req.embedding_dim);
                let durable = self.shared.log(&mut st, RESET, &rec)?;
                let mut n = 0;
                if moves {
                    n += st.apply_reset(req.phase, req.keep_items);
                    tracing::info!(phase = req.phase, cleared = n, "replay reset for a new phase");
                }
                if resizes {
                    let from = st.store.dim();
                    let gone = st.apply_dim(dim);
                    if gone > 0 {
                        tracing::warn!(
                            from,
                            to = dim,
                            cleared = gone,
                            "the table held embeddings of another size than the learner's; cleared"
                        );
                    } else {
                        tracing::info!(dim, "embedding size set by the learner");
                    }
                    n += gone;
                }
                (n, durable)
            } else {
                (0, None)
            }
        };
        if let Some((syncer, pos)) = durable {
            tokio::task::spawn_blocking(move || syncer.sync_to(pos))
                .await
                .map_err(|e| RpcError::Internal {
                    rpc: RESET,
                    message: format!("log sync task: {e}"),
                })?
                .map_err(|source| RpcError::Log {
                    rpc: RESET,
                    what: "the reset may not be durable".into(),
                    source,
                })?;
        }
        let phase = self.shared.lock(RESET)?.phase;
        self.shared.changed.notify_waiters();
        Ok(Response::new(ResetResponse { phase, cleared }))
    }

    async fn stats(&self, _: Request<StatsRequest>) -> Result<Response<ReplayStats>, Status> {
        Ok(Response::new(self.shared.stats()?))
    }
}
