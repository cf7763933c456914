//! The imitation network (DST-CAN style): the paper's first, supervised stage, whose encoder
//! becomes the frozen state encoder of the DDQN.
//!
//! ```text
//! grid [N, 60, 13, 3] ─► Encoder (under `encoder`) ─► embedding ─┬─► lateral head      (5, sigmoid)
//!                                                               └─► longitudinal head (4, sigmoid)
//! ```
//!
//! - **Samples** ([`SampleSet`]): one per (vehicle, frame) of the recorded data, the grid the
//!   recorded vehicle itself saw ([`pmp_common::env::logged_observations`]) in a [`GridMode`]
//!   (P, PP or PMP), stored as a 441-byte [`CompactGrid`] and decoded into a batch tensor only
//!   when a batch is needed; the target is the rule-based decision (the paper's choice,
//!   [`LabelSource::Rule`]) or the human one. Train and validation sets are split **by vehicle**
//!   ([`SampleSet::split_by_vehicle`]), so no vehicle is in both.
//! - **Loss**: the paper's binary cross entropy (eq. "BCEloss") of each head's sigmoid outputs
//!   against the one-hot target, averaged over samples and classes (PyTorch's `BCELoss`), and
//!   summed over the two heads. It is computed from the logits
//!   (`binary_cross_entropy_with_logits`), which is the same function, numerically stable.
//!   Prediction is the argmax of each head.
//! - **Pruning** (Algorithm "Imitative and PMP-DRL training pseudo code", Part 1), as we read
//!   it:
//!   1. Epoch 1 trains on all training samples (shuffled, in batches).
//!   2. Then one pass (no gradients) with the weights after epoch 1 marks every training
//!      sample the network already predicts right, *both* heads equal to the target; those are
//!      removed from the training set for good (Steps 1–2 of the algorithm: the list 𝓛 of
//!      correctly predicted tensors). The pass runs after the epoch rather than reusing the
//!      predictions made while training, so every sample is judged by the same weights.
//!   3. Every later epoch shuffles the remaining samples and walks them in order with one
//!      cruise counter `k_cruise` that lives across epochs (initialised to 0 once, as the
//!      algorithm does): a *cruise* sample — its rule-based decision is "same lane & cruise",
//!      whatever the label source — is used only when `k_cruise % 5 == 0`, and `k_cruise` grows
//!      by one for every cruise sample met. So each epoch trains on every non-cruise sample and
//!      on 1 in 5 of the cruise samples (the paper's "only 20 % of cruise maneuvers"), a
//!      different fifth each epoch. The pseudo code's "rule-based lateral action = cruise" and
//!      its two branches that both go on to train are taken as this 1-in-5 rule.
//!   [`ImitationConfig::prune_correct`] and [`ImitationConfig::cruise_keep_every`] switch the
//!   two parts (`false` and `1` give plain training).
//! - **Report** ([`ImitationReport`]): loss per epoch, and on the held-out vehicles accuracy,
//!   per-class precision and recall and a confusion matrix per head, against the majority-class
//!   baseline (always predicting the most frequent class of the training samples);
//!   [`confusion_table`] prints it.
//! - **Model** ([`ImitationModel`]): saved as a [`ModelKind::Imitation`] checkpoint whose
//!   tensors are `encoder.conv1.weight`, …, `lateral.fc1.weight`, …, `longitudinal.fc2.bias`;
//!   the DDQN takes the `encoder.*` tensors with [`checkpoint::load_partial`], and the
//!   manifest's `config` is the [`ImitationConfig`] (its `encoder` and `grid_mode` fields
//!   included, see [`checkpoint_config`]). [`ImitationPolicy`] plays the model in an [`Env`].
//!
//! Initial weights come from a Rust RNG seeded by [`ImitationConfig::seed`] (not libtorch's
//! global generator), and the output biases start at the log-odds of each class's share of the
//! training samples, so the untrained network already predicts about the class priors and a
//! fall of the loss below [`ImitationReport::prior_val_loss`] comes from what it reads in the
//! grids.
//!
//! What the pruning does in practice (US-101 excerpt, PMP, every 5th frame, 23.9 k training
//! samples of 232 vehicles, 5.6 k held-out samples of 58 others, 6 epochs, release, one
//! core): after epoch 1 the network predicts "same lane & cruise" nearly everywhere, so the
//! pruning removes 16.2 k samples and leaves 7.7 k, of which only 68 are cruise samples; the
//! later epochs then train on the rare classes almost alone and the held-out accuracy falls
//! well below the majority baseline (lateral 71 % vs 87 %, longitudinal 52 % vs 83 %) while the
//! balanced accuracy rises a little (22 % and 31 %, against 20 % and 25 % for the baseline).
//! Plain training (`prune_correct = false`, `cruise_keep_every = 1`) stays near the baseline
//! (86 % / 81 %) and overfits the few vehicles after the first epoch.
//!
//! Rooms of this module (the class counts and [`REPORT_FILE`] are here):
//!
//! - `config`: [`LabelSource`] and [`ImitationConfig`];
//! - `samples`: [`SampleSpec`], [`Sample`], [`SampleSet`] and [`prepare`];
//! - `net`: [`ImitationNet`], its loss and seeded initial weights, [`encoder_throughput`];
//! - `training`: evaluation passes, the pruning and [`train`];
//! - `report`: the epoch, pruning and head reports, [`ImitationReport`], [`confusion_table`];
//! - `model`: [`ImitationModel`] (save, load, predict, act) and [`checkpoint_config`];
//! - `policy`: [`ImitationPolicy`];
//! - `tests`: the unit tests.
//!
//! [`GridMode`]: pmp_common::grid::GridMode
//! [`CompactGrid`]: pmp_common::grid::CompactGrid
//! [`ModelKind::Imitation`]: crate::checkpoint::ModelKind::Imitation
//! [`checkpoint::load_partial`]: crate::checkpoint::load_partial
//! [`Env`]: pmp_common::env::Env

mod config;
mod model;
mod net;
mod policy;
mod probe;
mod report;
mod samples;
mod training;

pub use config::{ImitationConfig, LabelSource};
pub use model::{ImitationModel, checkpoint_config};
pub use net::{ImitationNet, encoder_throughput};
pub use policy::ImitationPolicy;
pub use probe::{EmbeddingScale, ProbeReport, ProbeRow, probe};
pub use report::{EpochStats, HeadReport, ImitationReport, PruningStats, confusion_table};
pub use samples::{Sample, SampleSet, SampleSpec, SampleWindow, prepare};
pub use training::{TrainProgress, train};

/// Classes of the lateral head (hard left … hard right, [`Lateral`] order).
///
/// [`Lateral`]: pmp_common::action::Lateral
pub const LATERAL_CLASSES: usize = 5;
/// Classes of the longitudinal head (accelerate … brake, [`Longitudinal`] order).
///
/// [`Longitudinal`]: pmp_common::action::Longitudinal
pub const LONGITUDINAL_CLASSES: usize = 4;
/// File name of the training report written into a checkpoint directory by
/// [`ImitationModel::save`].
pub const REPORT_FILE: &str = "report.json";

#[cfg(test)]
mod tests;
