//! The environment thread: leases, the core's rollout, lease completion, batches handed to
//! the sender.

use super::*;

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

/// Lease requests in flight at most (renewals aside) near the learner: with the learner's
/// default cap of 8 episodes a lease, enough to keep 16 environments supplied by one round
/// trip.
const MAX_LEASE_REQUESTS: usize = 4;
/// Lease requests in flight at most for an actor whose episodes per round trip need more
/// ([`LeaseAhead`]).
const MAX_LEASE_REQUESTS_FAR: usize = 16;

/// A lease request on its way: its answer, whether it asked for episodes, whether it renews,
/// when it was sent.
struct Asking {
    rx: std::sync::mpsc::Receiver<Result<Lease>>,
    more: bool,
    renew: bool,
    sent: Instant,
}

/// How many episodes an actor holds ahead: two per environment, or, where more end during a
/// lease round trip (an actor far from its learner), twice the episodes that end in one round
/// trip at the recent rate. The factor two lets a supply-bound actor's ahead grow round trip
/// by round trip until the environments, not the leases, bound it.
#[derive(Debug, Clone)]
pub(crate) struct LeaseAhead {
    envs: usize,
    /// Lease round trip (request to answer), exponentially averaged; 0 before the first.
    rtt_s: f64,
    /// Episodes ended per second, averaged over windows of at least a second.
    rate: f64,
    window_start: Option<Instant>,
    window_ended: u64,
}

impl LeaseAhead {
    pub(crate) fn new(envs: usize) -> LeaseAhead {
        LeaseAhead { envs: envs.max(1), rtt_s: 0.0, rate: 0.0, window_start: None, window_ended: 0 }
    }

    /// A lease request sent at `sent` was answered at `now`.
    pub(crate) fn answered(&mut self, sent: Instant, now: Instant) {
        let s = now.saturating_duration_since(sent).as_secs_f64();
        self.rtt_s = if self.rtt_s == 0.0 { s } else { 0.8 * self.rtt_s + 0.2 * s };
    }

    /// `k` episodes ended at `now`.
    pub(crate) fn ended(&mut self, k: u64, now: Instant) {
        let start = *self.window_start.get_or_insert(now);
        self.window_ended += k;
        let w = now.saturating_duration_since(start).as_secs_f64();
        if w >= 1.0 {
            let r = self.window_ended as f64 / w;
            self.rate = if self.rate == 0.0 { r } else { 0.5 * self.rate + 0.5 * r };
            self.window_start = Some(now);
            self.window_ended = 0;
        }
    }

    /// Episodes to hold ahead (waiting in leases or asked for).
    pub(crate) fn target(&self) -> usize {
        let per_trip = (2.0 * self.rate * self.rtt_s).ceil();
        (2 * self.envs).max(if per_trip.is_finite() { per_trip as usize } else { 0 })
    }

    /// Lease requests in flight at most, for leases of `lease_size` episodes.
    pub(crate) fn max_requests(&self, lease_size: usize) -> usize {
        self.target().div_ceil(lease_size.max(1)).clamp(MAX_LEASE_REQUESTS, MAX_LEASE_REQUESTS_FAR)
    }
}

pub(super) struct EnvLoop {
    pub(super) sh: Arc<Shared>,
    pub(super) settings: ActorSettings,
    pub(super) index: u32,
    pub(super) data: Arc<DataSource>,
    pub(super) rt: tokio::runtime::Handle,
    pub(super) learner: LearnerClient<Transport>,
    pub(super) out: tokio::sync::mpsc::Sender<(u32, Vec<Transition>)>,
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

    /// Completes a lease on the runtime, without waiting for the answer (the environments
    /// go on stepping for the round trip); the task is returned so that the loop can wait
    /// for every completion before it reports.
    fn complete(&mut self, l: OpenLease, version: u64) -> tokio::task::JoinHandle<()> {
        let req = CompleteLeaseRequest {
            actor_id: self.sh.cfg.id.clone(),
            lease_id: l.id,
            results: l.results,
            env_steps: l.env_steps,
            transitions: l.transitions,
            cruise_dropped: l.cruise_dropped,
            weights_version: version,
        };
        let (c, sh, id) = (self.learner.clone(), Arc::clone(&self.sh), l.id);
        self.rt.spawn(async move {
            let r = retry("CompleteLease", 20, &sh.stop, || {
                let mut c = c.clone();
                let req = req.clone();
                async move { c.complete_lease(req).await }
            })
            .await;
            if let Err(e) = r {
                tracing::warn!(lease = id, error = %e, "lease completion failed (it will expire)");
            }
        })
    }

    /// Asks the learner for episodes and renewals on the runtime; the answer comes on the
    /// returned channel while the environments step.
    fn ask_lease(&self, req: LeaseRequest) -> std::sync::mpsc::Receiver<Result<Lease>> {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let (lc, sh, envs) = (self.learner.clone(), Arc::clone(&self.sh), self.sh.cfg.envs as u32);
        self.rt.spawn(async move {
            let r = retry("LeaseEpisodes", 60, &sh.stop, || {
                let mut c = lc.clone();
                let req = req.clone();
                async move {
                    match c.lease_episodes(req.clone()).await {
                        // A learner restarted from a checkpoint older than this actor's
                        // registration: register again, then ask again.
                        Err(s)
                            if s.code() == tonic::Code::FailedPrecondition
                                && s.message().contains("not registered") =>
                        {
                            tracing::warn!(
                                "the learner does not know this actor; registering again"
                            );
                            let r = RegisterRequest { actor_id: req.actor_id.clone(), envs };
                            c.register(r).await?;
                            c.lease_episodes(req).await
                        }
                        other => other,
                    }
                }
            })
            .await;
            let _ = tx.send(r.map(tonic::Response::into_inner));
        });
        rx
    }

    pub(super) fn run(mut self) -> Result<ActorReport> {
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
        let rollout_cfg = s.actor_rollout(self.index as usize, cfg.seed);
        let mut rollout = Rollout::new(rollout_cfg, s.env.clone(), n);
        let mut slot_lease = vec![SlotLease::default(); n];
        let mut leases: Vec<OpenLease> = Vec::new();
        let mut out: Vec<Transition> = Vec::with_capacity(s.send_batch * 2);
        let mut out_phase = 0u32;
        let mut request_id = 0u64;
        let renew_every = Duration::from_secs_f64((s.lease_timeout_s / 3.0).max(0.2));
        let mut last_renewal = Instant::now();
        let mut next_lease_at = Instant::now();
        // The lease requests on their way, the episodes the last lease brought (the first
        // request flies alone), and the lease completions not yet answered.
        let mut asking: Vec<Asking> = Vec::new();
        let mut lease_size = 2 * n;
        let mut ahead = LeaseAhead::new(n);
        let mut completing: Vec<tokio::task::JoinHandle<()>> = Vec::new();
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
                // The stream delivers versions in order; a lower one comes from a learner that
                // restarted from an older checkpoint, and is the one to follow.
                if let Some(w) = inbox.head.take()
                    && w.version != net.version()
                {
                    net.apply(&w)?;
                    applied += 1;
                }
            }
            self.sh.metrics.weights_version.set(net.version() as f64);
            // Lease ahead (keep two episodes waiting per environment, more when more end
            // in a round trip: LeaseAhead), and renew the open leases every third of their
            // timeout. The requests run on the runtime while the environments step; the loop
            // waits for an answer only when it has nothing to step (an actor far from its
            // learner loses no time to the round trip). As many requests fly at once as it
            // takes to hold that many at the size of the last lease (the learner caps a
            // lease at its `lease_episodes`): a far actor is not held to one lease per
            // round trip.
            let waiting: usize = leases.iter().map(|l| l.pending.len()).sum();
            let flying = asking.iter().filter(|a| a.more).count();
            let renew_due = !leases.is_empty()
                && last_renewal.elapsed() >= renew_every
                && !asking.iter().any(|a| a.renew);
            let more = flying < ahead.max_requests(lease_size)
                && waiting + flying * lease_size < ahead.target()
                && Instant::now() >= next_lease_at;
            if renew_due || more {
                request_id += 1;
                let req = LeaseRequest {
                    actor_id: cfg.id.clone(),
                    request_id,
                    max_episodes: if more { 2 * n as u32 } else { 0 },
                    renew: if renew_due {
                        leases.iter().map(|l| l.id).collect()
                    } else {
                        Vec::new()
                    },
                };
                if renew_due {
                    last_renewal = Instant::now();
                }
                asking.push(Asking {
                    rx: self.ask_lease(req),
                    more,
                    renew: renew_due,
                    sent: Instant::now(),
                });
            }
            let mut k = 0;
            while k < asking.len() {
                use std::sync::mpsc::{RecvTimeoutError, TryRecvError};
                let dropped = || ActorError::Config("the lease request was dropped".into());
                let rx = &asking[k].rx;
                let answer = if k == 0 && waiting == 0 && rollout.active() == 0 {
                    match rx.recv_timeout(Duration::from_millis(20)) {
                        Ok(a) => Some(a),
                        Err(RecvTimeoutError::Timeout) => None,
                        Err(RecvTimeoutError::Disconnected) => return Err(dropped()),
                    }
                } else {
                    match rx.try_recv() {
                        Ok(a) => Some(a),
                        Err(TryRecvError::Empty) => None,
                        Err(TryRecvError::Disconnected) => return Err(dropped()),
                    }
                };
                let Some(lease) = answer else {
                    k += 1;
                    continue;
                };
                let answered = asking.remove(k);
                let more = answered.more;
                if more {
                    ahead.answered(answered.sent, Instant::now());
                }
                let lease = lease?;
                if lease.env_steps > clock_base {
                    clock_base = lease.env_steps;
                    clock_own_at = env_steps;
                }
                if lease.finished {
                    // The curriculum is over: running episodes are of no use any more.
                    self.sh.finished.store(true, Ordering::Release);
                    break 'run "finished";
                } else if !more {
                    // A renewal only.
                } else if lease.lease_id == 0 {
                    next_lease_at =
                        Instant::now() + Duration::from_millis(lease.retry_after_ms.max(50));
                } else {
                    self.sh.metrics.leases.inc();
                    lease_size = lease.episodes.len().max(1);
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
                if asking.is_empty() {
                    std::thread::sleep(Duration::from_millis(20));
                }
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
            ahead.ended(step.ended.len() as u64, Instant::now());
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
                        demonstration: end.demonstration,
                        r_dis: end.terms[0],
                        r_imit: end.terms[1],
                        r_off_road: end.terms[2],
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
                    completing.retain(|h| !h.is_finished());
                    completing.push(self.complete(l, net.version()));
                } else {
                    k += 1;
                }
            }
        };
        // Every completed lease's answer before the report (each retries for a bounded time).
        for h in completing {
            let _ = self.rt.block_on(h);
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_far_actor_holds_the_episodes_of_two_round_trips_ahead() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut a = LeaseAhead::new(16);
        // Before any measurement: two per environment, in at most 4 leases of 8.
        assert_eq!((a.target(), a.max_requests(8)), (32, MAX_LEASE_REQUESTS));
        // Near the learner (5 ms round trip, 100 episodes/s): still two per environment.
        a.answered(t0, at(5));
        for k in 0..=20 {
            a.ended(10, at(100 * k));
        }
        assert_eq!(a.target(), 32);
        // 500 ms round trip at about 100 episodes/s (the first window counts its first
        // call too): about 100 episodes ahead, in 13 or 14 leases of 8.
        let mut far = LeaseAhead::new(16);
        far.answered(t0, at(500));
        for k in 0..=20 {
            far.ended(10, at(100 * k));
        }
        assert!((100..=110).contains(&far.target()), "{far:?}");
        assert!((13..=14).contains(&far.max_requests(8)), "{far:?}");
        // Farther still: capped.
        far.answered(t0, at(5_000));
        assert_eq!(far.max_requests(8), MAX_LEASE_REQUESTS_FAR);
    }
}
