//! The learner step: one DDQN update on a sampled batch and the cadence of what follows it.
//!
//! Both learners run it, the service (`pmp learner`, batches prefetched from the replay
//! server) and the in-process trainer (batches from its own [`super::ReplayTable`]); what
//! they do with its answer differs only in transport:
//!
//! - every `publish_every` updates the weights go to the actors ([`Stepped::publish`]);
//! - every `checkpoint_every` updates a training checkpoint is due ([`Stepped::checkpoint`]);
//! - every `loss_window` updates the mean loss and Q of the window close
//!   ([`Stepped::window`]), the points of the learning curves; the moving averages
//!   ([`LearnerStep::loss_ema`]) follow every update;
//! - a batch whose loss is not finite leaves the weights untouched and is skipped
//!   ([`StepOutcome::Skipped`]); `max_skipped_in_a_row` of them in a row end the training with
//!   an error, since the replay then holds poisoned data or the weights diverged.

use serde::{Deserialize, Serialize};

use crate::ddqn::{Batch, Ddqn, UpdateStats};
use crate::{Error, Result};

/// How often each consequence of an update comes due.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cadence {
    /// Updates between weight publications (≥ 1).
    pub publish_every: u64,
    /// Updates between periodic checkpoints (`None`: none).
    pub checkpoint_every: Option<u64>,
    /// Updates per loss window (≥ 1).
    pub loss_window: u64,
    /// Non-finite losses in a row after which [`LearnerStep::step`] fails (≥ 1).
    pub max_skipped_in_a_row: u32,
}

impl Default for Cadence {
    fn default() -> Self {
        Cadence {
            publish_every: 50,
            checkpoint_every: None,
            loss_window: 250,
            max_skipped_in_a_row: MAX_SKIPPED_IN_A_ROW,
        }
    }
}

/// Non-finite losses in a row after which a learner gives up, by default.
pub const MAX_SKIPPED_IN_A_ROW: u32 = 100;

/// Mean loss and Q over one window of updates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossWindow {
    /// Updates done at the end of the window.
    pub end_update: u64,
    /// Mean Huber loss.
    pub mean_loss: f64,
    /// Mean `Q_online(s, a)` of the sampled transitions.
    pub mean_q: f64,
}

/// One update made, and what is due after it.
#[derive(Debug, Clone)]
pub struct Stepped {
    /// Updates made, this one included (the weights' version).
    pub version: u64,
    /// The update's loss and Q.
    pub stats: UpdateStats,
    /// Absolute TD error of each transition of the batch (new priorities).
    pub td: Vec<f32>,
    /// Publish the weights to the actors now.
    pub publish: bool,
    /// Write a periodic checkpoint now.
    pub checkpoint: bool,
    /// The loss window this update closed.
    pub window: Option<LossWindow>,
}

/// What [`LearnerStep::step`] did with a batch.
#[derive(Debug)]
pub enum StepOutcome {
    /// The update was made.
    Updated(Stepped),
    /// The loss was not finite; the weights are untouched.
    Skipped {
        /// The update's error ([`Error::NonFiniteLoss`]).
        error: Error,
        /// Batches skipped in a row, this one included.
        in_a_row: u32,
    },
}

/// The DDQN with its update cadence; see the module docs.
pub struct LearnerStep {
    ddqn: Ddqn,
    cadence: Cadence,
    skipped_in_a_row: u32,
    window: (f64, f64, u64),
    loss_ema: f64,
    q_ema: f64,
    td_ema: f64,
}

impl std::fmt::Debug for LearnerStep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LearnerStep")
            .field("version", &self.ddqn.version())
            .field("cadence", &self.cadence)
            .finish_non_exhaustive()
    }
}

impl LearnerStep {
    /// The step of `ddqn` (fresh or restored: the cadence counts its version).
    pub fn new(ddqn: Ddqn, cadence: Cadence) -> Result<LearnerStep> {
        for (what, v) in [
            ("publish_every", cadence.publish_every),
            ("loss_window", cadence.loss_window),
            ("checkpoint_every", cadence.checkpoint_every.unwrap_or(1)),
            ("max_skipped_in_a_row", u64::from(cadence.max_skipped_in_a_row)),
        ] {
            if v == 0 {
                return Err(Error::invalid(what, "must be at least 1"));
            }
        }
        Ok(LearnerStep {
            ddqn,
            cadence,
            skipped_in_a_row: 0,
            window: (0.0, 0.0, 0),
            loss_ema: 0.0,
            q_ema: 0.0,
            td_ema: 0.0,
        })
    }

    /// The model.
    pub fn ddqn(&self) -> &Ddqn {
        &self.ddqn
    }

    /// The model, mutably (to restore or save training state).
    pub fn ddqn_mut(&mut self) -> &mut Ddqn {
        &mut self.ddqn
    }

    /// The model, giving the step up.
    pub fn into_ddqn(self) -> Ddqn {
        self.ddqn
    }

    /// Updates made.
    pub fn version(&self) -> u64 {
        self.ddqn.version()
    }

    /// Moving average of the loss (weight 1/n over the first 20 updates, then 0.05).
    pub fn loss_ema(&self) -> f64 {
        self.loss_ema
    }

    /// Moving average of the mean Q, as [`loss_ema`](Self::loss_ema).
    pub fn q_ema(&self) -> f64 {
        self.q_ema
    }

    /// Moving average of the batches' mean absolute TD error `|y − Q(s, a)|`, as
    /// [`loss_ema`](Self::loss_ema).
    pub fn td_ema(&self) -> f64 {
        self.td_ema
    }

    /// One update on `batch` (importance `weights` of prioritized replay, or `None`).
    /// An error other than a skipped batch is the model's (a batch of the wrong size), or
    /// the `max_skipped_in_a_row`-th non-finite loss in a row.
    pub fn step(&mut self, batch: &Batch, weights: Option<&[f32]>) -> Result<StepOutcome> {
        let (stats, td) = match self.ddqn.update_weighted(batch, weights) {
            Ok(r) => r,
            Err(e @ Error::NonFiniteLoss { .. }) => {
                self.skipped_in_a_row += 1;
                if self.skipped_in_a_row >= self.cadence.max_skipped_in_a_row {
                    return Err(Error::invalid(
                        "learner",
                        format!(
                            "{} batches in a row gave a non-finite loss: {e}",
                            self.skipped_in_a_row
                        ),
                    ));
                }
                return Ok(StepOutcome::Skipped { error: e, in_a_row: self.skipped_in_a_row });
            }
            Err(e) => return Err(e),
        };
        self.skipped_in_a_row = 0;
        let v = self.ddqn.version();
        let a = if v < 20 { 1.0 / v.max(1) as f64 } else { 0.05 };
        self.loss_ema += a * (stats.loss - self.loss_ema);
        self.q_ema += a * (stats.mean_q - self.q_ema);
        if !td.is_empty() {
            let mean_td = td.iter().map(|&t| f64::from(t.abs())).sum::<f64>() / td.len() as f64;
            self.td_ema += a * (mean_td - self.td_ema);
        }
        self.window.0 += stats.loss;
        self.window.1 += stats.mean_q;
        self.window.2 += 1;
        let window = (self.window.2 >= self.cadence.loss_window).then(|| {
            let n = self.window.2 as f64;
            let w = LossWindow {
                end_update: v,
                mean_loss: self.window.0 / n,
                mean_q: self.window.1 / n,
            };
            self.window = (0.0, 0.0, 0);
            w
        });
        Ok(StepOutcome::Updated(Stepped {
            version: v,
            stats,
            td,
            publish: v.is_multiple_of(self.cadence.publish_every),
            checkpoint: self.cadence.checkpoint_every.is_some_and(|k| v.is_multiple_of(k)),
            window,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ddqn::DdqnConfig;
    use crate::encoder::EncoderConfig;

    fn ddqn() -> Ddqn {
        let cfg = DdqnConfig {
            hidden: [4, 4],
            n_step: 1,
            decision_period: 1,
            ego_state: false,
            ..DdqnConfig::default()
        };
        let enc = EncoderConfig {
            conv1_channels: 2,
            conv2_channels: 2,
            embedding: 2,
            ..EncoderConfig::default()
        };
        Ddqn::new(&cfg, &enc, 1).unwrap()
    }

    /// Rewards of 3e38 are finite, but their Huber losses sum past f32's range.
    fn batch(dim: usize, reward: f32) -> Batch {
        let mut b = Batch::new(dim);
        for i in 0..16u8 {
            let s = vec![0.1 * f32::from(i % 4); dim];
            b.push_parts(&s, i % 20, reward, &vec![0.2; dim], i % 3 == 0).unwrap();
        }
        b
    }

    #[test]
    fn publication_checkpoints_and_windows_come_due_on_their_cadence() {
        let d = ddqn();
        let dim = d.embedding_dim();
        let cadence = Cadence {
            publish_every: 2,
            checkpoint_every: Some(3),
            loss_window: 4,
            max_skipped_in_a_row: 5,
        };
        let mut s = LearnerStep::new(d, cadence).unwrap();
        let b = batch(dim, 1.0);
        let mut due = Vec::new();
        for _ in 0..6 {
            match s.step(&b, None).unwrap() {
                StepOutcome::Updated(st) => {
                    due.push((st.version, st.publish, st.checkpoint, st.window.is_some()))
                }
                StepOutcome::Skipped { error, .. } => panic!("skipped: {error}"),
            }
        }
        assert_eq!(
            due,
            vec![
                (1, false, false, false),
                (2, true, false, false),
                (3, false, true, false),
                (4, true, false, true),
                (5, false, false, false),
                (6, true, true, false),
            ]
        );
        assert!(s.loss_ema().is_finite() && s.loss_ema() > 0.0);
        assert!(s.td_ema().is_finite() && s.td_ema() > 0.0);
    }

    #[test]
    fn non_finite_losses_are_skipped_then_end_the_training() {
        let d = ddqn();
        let dim = d.embedding_dim();
        let cadence = Cadence { max_skipped_in_a_row: 3, ..Cadence::default() };
        let mut s = LearnerStep::new(d, cadence).unwrap();
        let poisoned = batch(dim, 3e38);
        let good = batch(dim, 1.0);
        for n in 1..=2 {
            match s.step(&poisoned, None).unwrap() {
                StepOutcome::Skipped { in_a_row, .. } => assert_eq!(in_a_row, n),
                StepOutcome::Updated(_) => panic!("a loss of 3e38 rewards was finite"),
            }
        }
        assert_eq!(s.version(), 0, "a skipped batch changed the weights' version");
        // A good batch resets the count.
        assert!(matches!(s.step(&good, None).unwrap(), StepOutcome::Updated(_)));
        for _ in 0..2 {
            assert!(matches!(s.step(&poisoned, None).unwrap(), StepOutcome::Skipped { .. }));
        }
        let e = s.step(&poisoned, None).unwrap_err().to_string();
        assert!(e.contains("3 batches in a row"), "{e}");
    }

    #[test]
    fn a_zero_cadence_is_refused() {
        let c = Cadence { publish_every: 0, ..Cadence::default() };
        assert!(LearnerStep::new(ddqn(), c).unwrap_err().to_string().contains("publish_every"));
    }
}
