//! The training report: [`EpochStats`], [`PruningStats`], per head a [`HeadReport`], the
//! whole [`ImitationReport`], and [`confusion_table`] to print it.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::training::Evaluation;
use super::{ImitationConfig, LATERAL_CLASSES, LONGITUDINAL_CLASSES, SampleWindow};

/// What one epoch did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    /// 1-based epoch.
    pub epoch: usize,
    /// Samples trained on this epoch.
    pub samples: usize,
    /// Of them, "same lane & cruise" samples.
    pub cruise_samples: usize,
    /// Mean training loss over the epoch's batches (weighted by batch size).
    pub train_loss: f64,
    /// Loss on the validation samples after the epoch.
    pub val_loss: f64,
    /// Validation accuracy of the lateral head after the epoch.
    pub val_lateral_accuracy: f64,
    /// Validation accuracy of the longitudinal head after the epoch.
    pub val_longitudinal_accuracy: f64,
    /// Wall time of the epoch (training and validation), seconds.
    pub seconds: f64,
}

/// What the pruning after the first epoch removed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PruningStats {
    /// Training samples before.
    pub before: usize,
    /// Removed: predicted right by both heads after epoch 1 (0 when pruning is off).
    pub removed: usize,
    /// Remaining.
    pub after: usize,
    /// Of the remaining, "same lane & cruise" samples (of which 1 in
    /// `cruise_keep_every` is used per epoch).
    pub cruise_after: usize,
}

/// Accuracy, precision, recall and confusion of one head on the held-out vehicles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadReport {
    /// Class names, in index order.
    pub classes: Vec<String>,
    /// Held-out samples.
    pub samples: u64,
    /// Share of held-out samples predicted right.
    pub accuracy: f64,
    /// Mean recall over the classes present in the held-out samples.
    pub balanced_accuracy: f64,
    /// Most frequent class of the training samples.
    pub majority_class: String,
    /// Accuracy on the held-out samples of always predicting `majority_class`.
    pub majority_accuracy: f64,
    /// Per class: right / predicted as the class; `None` when never predicted.
    pub precision: Vec<Option<f64>>,
    /// Per class: right / held-out samples of the class; `None` when there are none.
    pub recall: Vec<Option<f64>>,
    /// Held-out samples per true class.
    pub support: Vec<u64>,
    /// Training samples per class (before pruning).
    pub train_support: Vec<u64>,
    /// `confusion[true][predicted]` counts.
    pub confusion: Vec<Vec<u64>>,
}

impl HeadReport {
    pub(super) fn new<const C: usize>(
        names: [&str; C],
        m: &[[u64; C]; C],
        train: &[u64; C],
    ) -> HeadReport {
        let support: Vec<u64> = m.iter().map(|r| r.iter().sum()).collect();
        let total: u64 = support.iter().sum();
        let predicted: Vec<u64> = (0..C).map(|j| m.iter().map(|r| r[j]).sum()).collect();
        let ratio = |a: u64, b: u64| (b > 0).then(|| a as f64 / b as f64);
        let recall: Vec<Option<f64>> = (0..C).map(|i| ratio(m[i][i], support[i])).collect();
        let present: Vec<f64> = recall.iter().flatten().copied().collect();
        // The first class with the largest count (ties to the lower index).
        let majority = (0..C).fold(0, |best, i| if train[i] > train[best] { i } else { best });
        HeadReport {
            classes: names.iter().map(|s| s.to_string()).collect(),
            samples: total,
            accuracy: Evaluation::accuracy(m),
            balanced_accuracy: if present.is_empty() {
                0.0
            } else {
                present.iter().sum::<f64>() / present.len() as f64
            },
            majority_class: names[majority].to_string(),
            majority_accuracy: ratio(support[majority], total).unwrap_or(0.0),
            precision: (0..C).map(|j| ratio(m[j][j], predicted[j])).collect(),
            recall,
            support,
            train_support: train.to_vec(),
            confusion: m.iter().map(|r| r.to_vec()).collect(),
        }
    }

    /// The head's confusion matrix, precision and recall as a text table.
    pub fn table(&self, title: &str) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{title}: {} held-out samples, accuracy {:.1} % (majority \"{}\" {:.1} %), balanced accuracy {:.1} %",
            self.samples,
            100.0 * self.accuracy,
            self.majority_class,
            100.0 * self.majority_accuracy,
            100.0 * self.balanced_accuracy
        );
        let w = self.classes.iter().map(|c| c.len()).max().unwrap_or(0).max(10);
        let _ = write!(s, "  {:<w$} |", "true \\ pred");
        for c in &self.classes {
            let _ = write!(s, " {c:>w$}");
        }
        let _ = writeln!(s, " | {:>8} {:>8}", "recall", "support");
        let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.1}%", 100.0 * v));
        for (i, c) in self.classes.iter().enumerate() {
            let _ = write!(s, "  {c:<w$} |");
            for v in self.confusion.get(i).into_iter().flatten() {
                let _ = write!(s, " {v:>w$}");
            }
            let rec = self.recall.get(i).copied().flatten();
            let sup = self.support.get(i).copied().unwrap_or(0);
            let _ = writeln!(s, " | {:>8} {sup:>8}", pct(rec));
        }
        let _ = write!(s, "  {:<w$} |", "precision");
        for p in &self.precision {
            let _ = write!(s, " {:>w$}", pct(*p));
        }
        let _ = writeln!(s, " |");
        s
    }
}

/// The training report: losses per epoch, pruning, and the held-out evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImitationReport {
    /// The configuration trained with.
    pub config: ImitationConfig,
    /// Where the training samples came from.
    pub data: Vec<SampleWindow>,
    /// Training samples (after `max_samples`).
    pub train_samples: usize,
    /// Validation samples (after `max_val_samples`).
    pub val_samples: usize,
    /// Distinct training vehicles.
    pub train_vehicles: usize,
    /// Distinct validation vehicles (none of them among the training vehicles).
    pub val_vehicles: usize,
    /// Validation loss of the initial weights (which predict about the class priors).
    pub initial_val_loss: f64,
    /// Validation loss of always predicting each class's share of the training samples: what
    /// a network that reads nothing in the grids reaches at best (up to the difference of the
    /// class shares between the two sets).
    pub prior_val_loss: f64,
    /// One entry per epoch.
    pub epochs: Vec<EpochStats>,
    /// The pruning after epoch 1 (`None` when there was a single epoch).
    pub pruning: Option<PruningStats>,
    /// Lateral head on the held-out vehicles.
    pub lateral: HeadReport,
    /// Longitudinal head on the held-out vehicles.
    pub longitudinal: HeadReport,
    /// Share of held-out samples with both heads right.
    pub joint_accuracy: f64,
    /// Wall time of the whole training, seconds.
    pub seconds: f64,
}

impl ImitationReport {
    /// The headline numbers for a checkpoint manifest's `metrics`.
    pub fn metrics(&self) -> serde_json::Value {
        serde_json::json!({
            "val_samples": self.val_samples,
            "val_vehicles": self.val_vehicles,
            "lateral_accuracy": self.lateral.accuracy,
            "lateral_majority_accuracy": self.lateral.majority_accuracy,
            "lateral_balanced_accuracy": self.lateral.balanced_accuracy,
            "longitudinal_accuracy": self.longitudinal.accuracy,
            "longitudinal_majority_accuracy": self.longitudinal.majority_accuracy,
            "longitudinal_balanced_accuracy": self.longitudinal.balanced_accuracy,
            "joint_accuracy": self.joint_accuracy,
            "final_train_loss": self.epochs.last().map(|e| e.train_loss),
            "final_val_loss": self.epochs.last().map(|e| e.val_loss),
            "predictors": self.data.iter().map(|w| w.predictor.clone()).collect::<Vec<_>>(),
        })
    }
}

pub(super) const LATERAL_NAMES: [&str; LATERAL_CLASSES] =
    ["hard left", "soft left", "same lane", "soft right", "hard right"];
pub(super) const LONGITUDINAL_NAMES: [&str; LONGITUDINAL_CLASSES] =
    ["accelerate", "cruise", "decelerate", "brake"];

/// The report as readable text: samples, losses per epoch, pruning, and per head the
/// accuracy against the majority baseline and the confusion matrix with precision and recall.
pub fn confusion_table(report: &ImitationReport) -> String {
    let mut s = String::new();
    let c = &report.config;
    let _ = writeln!(
        s,
        "imitation ({} grids, {} labels): {} training samples of {} vehicles, {} held-out samples of {} other vehicles",
        c.grid_mode,
        c.label_source,
        report.train_samples,
        report.train_vehicles,
        report.val_samples,
        report.val_vehicles
    );
    if let Some(p) = &report.pruning {
        let _ = writeln!(
            s,
            "pruning after epoch 1: {} → {} samples ({} predicted right removed; {} cruise left, 1 in {} used per epoch)",
            p.before, p.after, p.removed, p.cruise_after, c.cruise_keep_every
        );
    }
    let _ = writeln!(
        s,
        "val loss: initial {:.4}, class-prior baseline {:.4}",
        report.initial_val_loss, report.prior_val_loss
    );
    for e in &report.epochs {
        let _ = writeln!(
            s,
            "epoch {:>3}: {:>7} samples ({:>6} cruise), train loss {:.4}, val loss {:.4}, val accuracy lateral {:.1} % longitudinal {:.1} % ({:.1} s)",
            e.epoch,
            e.samples,
            e.cruise_samples,
            e.train_loss,
            e.val_loss,
            100.0 * e.val_lateral_accuracy,
            100.0 * e.val_longitudinal_accuracy,
            e.seconds
        );
    }
    s.push_str(&report.lateral.table("lateral"));
    s.push_str(&report.longitudinal.table("longitudinal"));
    let _ = writeln!(s, "joint (both heads right): {:.1} %", 100.0 * report.joint_accuracy);
    s
}
