//! The two network tasks: the weights subscription and the insert stream with exactly-once
//! retries.

use super::*;

/// Follows the weights stream into the inbox until stopped.
pub(super) async fn weights_task(
    sh: Arc<Shared>,
    mut client: LearnerClient<Transport>,
    actor_id: String,
) {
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
                                // Versions only fall when the learner restarted from an older checkpoint.
                                sh.announced.store(c.version, Ordering::Release);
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
pub(super) async fn sender_task(
    sh: Arc<Shared>,
    mut client: ReplayClient<Transport>,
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
        if stop_waiting(&sh, input_open, &rx, &unacked, &mut drain_deadline) {
            return (acked, reconnects);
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
                // Always armed: a stop or the end of the input can come while this select
                // waits on acknowledgements alone (the input's branch is off while
                // `max_in_flight` batches are unacknowledged), and must still be seen.
                _ = tokio::time::sleep(Duration::from_millis(200)) => {
                    if stop_waiting(&sh, input_open, &rx, &unacked, &mut drain_deadline) {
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
                            // A batch the replay refuses would be refused forever. The ones
                            // behind it were not looked at: they move up one number.
                            tracing::error!(status = %e.message(), "replay refused a batch; dropping it");
                            if unacked.pop_front().is_some() {
                                renumber(&mut unacked, &mut next_seq, 1);
                            }
                        } else if let Some(expected) = expected_sequence(&e)
                            && let Some(front) = unacked.front().map(|b| b.sequence)
                            && expected < front
                        {
                            // The replay lost batches it had acknowledged (restarted from an
                            // old state without its log): they cannot be sent again, so the
                            // stream goes on from the number it expects.
                            tracing::error!(
                                lost_batches = front - expected,
                                expected,
                                "the replay lost acknowledged batches; renumbering the stream"
                            );
                            renumber(&mut unacked, &mut next_seq, front - expected);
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

/// How long a stopping sender waits for the acknowledgement of the batches in flight.
const DRAIN_LIMIT: Duration = Duration::from_secs(5);

/// Whether the sender stops waiting for acknowledgements. Only once its input is closed or
/// the actor stops; then at once when the curriculum is over (the batches in flight are of no
/// use, and a replay whose learner stopped sampling holds them back), otherwise after
/// [`DRAIN_LIMIT`]. Says what it leaves unacknowledged.
fn stop_waiting(
    sh: &Shared,
    input_open: bool,
    rx: &tokio::sync::mpsc::Receiver<(u32, Vec<Transition>)>,
    unacked: &VecDeque<InsertBatch>,
    deadline: &mut Option<Instant>,
) -> bool {
    let stopping = sh.stop.load(Ordering::Acquire);
    if input_open && !stopping && !rx.is_closed() {
        return false;
    }
    let (batches, transitions) =
        (unacked.len(), unacked.iter().map(|b| b.transitions.len()).sum::<usize>());
    if sh.finished.load(Ordering::Acquire) {
        if batches > 0 {
            tracing::info!(
                batches,
                transitions,
                "the curriculum is over: not waiting for the batches in flight"
            );
        }
        return true;
    }
    if input_open && !stopping {
        // The input is closed but still holds batches: they go out as acknowledgements come.
        return false;
    }
    let d = *deadline.get_or_insert_with(|| Instant::now() + DRAIN_LIMIT);
    if Instant::now() >= d {
        tracing::warn!(batches, transitions, "insert batches not acknowledged at shutdown");
        return true;
    }
    false
}

/// The sequence number a `FAILED_PRECONDITION` answer says the replay expects next.
fn expected_sequence(status: &tonic::Status) -> Option<u64> {
    if status.code() != tonic::Code::FailedPrecondition {
        return None;
    }
    status.metadata().get(pmp_proto::EXPECTED_SEQUENCE)?.to_str().ok()?.parse().ok()
}

/// Moves the unacknowledged batches (and the next number) `by` sequence numbers down.
fn renumber(unacked: &mut VecDeque<InsertBatch>, next_seq: &mut u64, by: u64) {
    for b in unacked.iter_mut() {
        b.sequence -= by;
    }
    *next_seq -= by;
}
