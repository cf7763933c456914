//! The in-process trainer's learner side: the core's [`LearnerStep`] over the in-process
//! [`ReplayTable`], fed by the actors' batches, with the run's counters, windows and
//! published weights.

use super::*;

/// The learner's side of a run.
pub(super) struct Learner {
    pub(super) cfg: LocalConfig,
    pub(super) step: LearnerStep,
    pub(super) replay: ReplayTable,
    pub(super) batch: Batch,
    pub(super) start: Instant,
    pub(super) learn_start: Option<(Instant, u64)>,
    pub(super) env_steps: u64,
    pub(super) transitions: u64,
    pub(super) cruise_dropped: u64,
    pub(super) episodes: u64,
    pub(super) epsilon: Vec<f64>,
    pub(super) lag_sum: f64,
    pub(super) lag_n: u64,
    pub(super) lag_max: u64,
    pub(super) loss_windows: Vec<LossWindow>,
    pub(super) open_returns: Vec<EpisodeEnd>,
    pub(super) return_windows: Vec<ReturnWindow>,
    pub(super) snapshots: Vec<Weights>,
}

impl Learner {
    pub(super) fn new(cfg: &LocalConfig, ddqn: Ddqn) -> Result<Learner> {
        let replay = ReplayTable::new(cfg.ddqn.replay_capacity, cfg.ddqn.seed)
            .map_err(|e| Error::invalid("ddqn.replay_capacity", e.to_string()))?;
        let batch = Batch::new(ddqn.embedding_dim());
        let cadence = Cadence {
            publish_every: cfg.publish_every,
            checkpoint_every: cfg.snapshot_every,
            loss_window: cfg.loss_window,
            ..Cadence::default()
        };
        Ok(Learner {
            cfg: cfg.clone(),
            step: LearnerStep::new(ddqn, cadence)?,
            replay,
            batch,
            start: Instant::now(),
            learn_start: None,
            env_steps: 0,
            transitions: 0,
            cruise_dropped: 0,
            episodes: 0,
            epsilon: vec![cfg.ddqn.epsilon.start; cfg.actors],
            lag_sum: 0.0,
            lag_n: 0,
            lag_max: 0,
            loss_windows: Vec::new(),
            open_returns: Vec::new(),
            return_windows: Vec::new(),
            snapshots: Vec::new(),
        })
    }

    pub(super) fn budget_reached(&self) -> Option<&'static str> {
        if self.cfg.max_env_steps.is_some_and(|m| self.env_steps >= m) {
            Some("env_steps")
        } else if self.cfg.max_updates.is_some_and(|m| self.step.version() >= m) {
            Some("updates")
        } else if self.cfg.max_seconds.is_some_and(|s| self.start.elapsed().as_secs_f64() >= s) {
            Some("seconds")
        } else {
            None
        }
    }

    /// Runs until a budget is reached; returns which, or an error (an actor failed, all
    /// actors ended, or an update failed).
    pub(super) fn run(
        &mut self,
        rx: &crossbeam_channel::Receiver<ActorBatch>,
        published: &Published,
        failed: &AtomicBool,
        progress: &mut dyn FnMut(&LocalProgress),
    ) -> Result<String> {
        let min_replay = self.cfg.ddqn.min_replay.max(1);
        loop {
            if failed.load(Ordering::Acquire) {
                // The actor's own error is returned by the join.
                return Ok("actor_failed".into());
            }
            if let Some(why) = self.budget_reached() {
                return Ok(why.into());
            }
            if self.learn_start.is_none() && self.replay.len() >= min_replay {
                self.learn_start = Some((Instant::now(), self.env_steps));
                tracing::info!(
                    env_steps = self.env_steps,
                    replay = self.replay.len(),
                    "learning starts"
                );
            }
            let owed = self.learn_start.is_some_and(|(_, s0)| {
                (self.step.version() as f64)
                    < self.cfg.ddqn.updates_per_step * (self.env_steps - s0) as f64
            });
            if owed {
                self.update_once(published, progress)?;
                continue;
            }
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(msg) => self.ingest(msg)?,
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return Ok("actors_finished".into()),
            }
        }
    }

    pub(super) fn ingest(&mut self, msg: ActorBatch) -> Result<()> {
        let dim = self.step.ddqn().embedding_dim();
        for item in msg.items {
            if item.embedding.len() != dim || item.next_embedding.len() != dim {
                return Err(Error::invalid(
                    format!("actor {}", msg.actor),
                    format!(
                        "sent an embedding of {} values, the model takes {dim}",
                        item.embedding.len()
                    ),
                ));
            }
            self.replay.insert(item);
            self.transitions += 1;
        }
        self.env_steps += msg.env_steps;
        self.cruise_dropped += msg.cruise_dropped;
        if let Some(e) = self.epsilon.get_mut(msg.actor) {
            *e = msg.epsilon;
        }
        let lag = self.step.version().saturating_sub(msg.version);
        self.lag_sum += lag as f64;
        self.lag_n += 1;
        self.lag_max = self.lag_max.max(lag);
        for r in msg.returns {
            self.episodes += 1;
            self.open_returns.push(r);
            if self.open_returns.len() >= self.cfg.return_window {
                let n = self.open_returns.len();
                let mean_return = self.open_returns.iter().map(|e| e.ret).sum::<f64>() / n as f64;
                let steps = self.open_returns.iter().map(|e| f64::from(e.steps)).sum::<f64>();
                let terms = std::array::from_fn(|k| {
                    let sum = self.open_returns.iter().map(|e| e.terms[k]).sum::<f64>();
                    if steps > 0.0 { sum / steps } else { 0.0 }
                });
                self.return_windows.push(ReturnWindow {
                    end_env_steps: self.env_steps,
                    episodes: n,
                    mean_return,
                    terms,
                });
                self.open_returns.clear();
            }
        }
        Ok(())
    }

    pub(super) fn update_once(
        &mut self,
        published: &Published,
        progress: &mut dyn FnMut(&LocalProgress),
    ) -> Result<()> {
        self.batch.clear();
        let mut bad = None;
        let batch = &mut self.batch;
        self.replay
            .sample_with(self.cfg.ddqn.batch_size, |_, it| {
                if let Err(e) = batch.push(it) {
                    bad.get_or_insert(e);
                }
            })
            .map_err(|e| Error::invalid("replay", e.to_string()))?;
        if let Some(e) = bad {
            return Err(e);
        }
        let st = match self.step.step(&self.batch, None)? {
            StepOutcome::Updated(st) => st,
            StepOutcome::Skipped { error, in_a_row } => {
                tracing::warn!(error = %error, in_a_row, "batch skipped");
                return Ok(());
            }
        };
        if st.publish {
            published.publish(self.step.ddqn().head_weights())?;
        }
        if st.checkpoint {
            self.snapshots.push(self.step.ddqn().head_weights());
        }
        if let Some(w) = st.window {
            self.loss_windows.push(w);
            let p = self.progress();
            tracing::debug!(
                updates = p.updates,
                env_steps = p.env_steps,
                loss = p.loss.map(|l| l.mean_loss),
                mean_return = p.returns.map(|r| r.mean_return),
                "local training progress"
            );
            progress(&p);
        }
        Ok(())
    }

    pub(super) fn updates_per_s(&self) -> f64 {
        match self.learn_start {
            Some((t0, _)) => {
                let dt = t0.elapsed().as_secs_f64();
                if dt > 0.0 { self.step.version() as f64 / dt } else { 0.0 }
            }
            None => 0.0,
        }
    }

    pub(super) fn lag(&self) -> LagStats {
        LagStats {
            mean: if self.lag_n == 0 { 0.0 } else { self.lag_sum / self.lag_n as f64 },
            max: self.lag_max,
        }
    }

    pub(super) fn progress(&self) -> LocalProgress {
        let elapsed_s = self.start.elapsed().as_secs_f64();
        LocalProgress {
            elapsed_s,
            env_steps: self.env_steps,
            transitions: self.transitions,
            updates: self.step.version(),
            episodes: self.episodes,
            replay_size: self.replay.len(),
            updates_per_s: self.updates_per_s(),
            steps_per_s: if elapsed_s > 0.0 { self.env_steps as f64 / elapsed_s } else { 0.0 },
            loss: self.loss_windows.last().copied(),
            returns: self.return_windows.last().copied(),
            epsilon: self.epsilon.clone(),
            policy_lag: self.lag(),
        }
    }

    pub(super) fn finish(&mut self, stopped_by: String) -> LocalStats {
        let elapsed_s = self.start.elapsed().as_secs_f64();
        let rs = self.replay.stats();
        LocalStats {
            env_steps: self.env_steps,
            transitions: self.transitions,
            cruise_dropped: self.cruise_dropped,
            updates: self.step.version(),
            episodes: self.episodes,
            elapsed_s,
            learning_started_at: self.learn_start.map(|(_, s)| s),
            updates_per_s: self.updates_per_s(),
            steps_per_s: if elapsed_s > 0.0 { self.env_steps as f64 / elapsed_s } else { 0.0 },
            loss_windows: self.loss_windows.clone(),
            return_windows: self.return_windows.clone(),
            epsilon: self.epsilon.clone(),
            policy_lag: self.lag(),
            replay_size: rs.size,
            replay_samples: rs.samples,
            stopped_by,
        }
    }
}
