//! The architecture and training settings: [`MnnConfig`], with its checks.

use serde::{Deserialize, Serialize};

use pmp_common::predict::HORIZON;

use crate::{Error, Result};

/// Architecture and training settings of the MNN.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MnnConfig {
    /// Neurons per hidden layer (each with its memory neuron). Default 32.
    pub hidden: usize,
    /// Number of hidden layers. Default 1.
    pub hidden_layers: usize,
    /// Start from a smoothed constant-velocity predictor (see the module documentation)
    /// instead of purely random weights. Default true.
    pub cv_init: bool,
    /// Observed increments fed before the rollout, over which the memories warm up
    /// (`history + 1` recorded positions). Default 20.
    pub history: usize,
    /// Passes over the training samples. Default 40.
    pub epochs: usize,
    /// Adam learning rate at the start. Default 0.01.
    pub learning_rate: f64,
    /// Learning rate at the end, as a fraction of `learning_rate`: the rate follows a cosine
    /// from `learning_rate` down to `learning_rate · final_lr_fraction` over the batches of
    /// all epochs. Default 0.01.
    pub final_lr_fraction: f64,
    /// Samples per gradient step. Default 512.
    pub batch_size: usize,
    /// Most training start points (vehicle, frame), drawn uniformly from all candidates; 0
    /// means all. Default 100000.
    pub max_samples: usize,
    /// Most validation start points for the per-epoch validation loss; 0 means all. The
    /// final report always evaluates every validation row. Default 5000.
    pub max_val_samples: usize,
    /// Fraction of the vehicles held out for validation (0 trains on every vehicle and reports
    /// no validation). Default 0.2.
    pub val_fraction: f64,
    /// Seed of the vehicle split, the sample draw, the shuffles and the initial weights.
    /// Default 7.
    pub seed: u64,
    /// Rollout frames in the loss (`1..=30`); the model always predicts all 30. Default 20:
    /// on the US-101 excerpt a 2 s loss gives lower held-out errors at 1, 2 *and* 3 s than
    /// the full 3 s (whose long-horizon errors dominate the loss), at less cost.
    pub loss_horizon: usize,
    /// Largest global gradient norm (clipped above it); 0 disables clipping. Default 1.
    pub grad_clip: f64,
}

impl Default for MnnConfig {
    fn default() -> Self {
        MnnConfig {
            hidden: 32,
            hidden_layers: 1,
            cv_init: true,
            history: 20,
            epochs: 40,
            learning_rate: 0.01,
            final_lr_fraction: 0.01,
            batch_size: 512,
            max_samples: 100_000,
            max_val_samples: 5_000,
            val_fraction: 0.2,
            seed: 7,
            loss_horizon: 20,
            grad_clip: 1.0,
        }
    }
}

impl MnnConfig {
    /// The network's shape (what inference needs of the configuration).
    pub fn shape(&self) -> pmp_common::predict::mnn::MnnShape {
        pmp_common::predict::mnn::MnnShape {
            hidden: self.hidden,
            hidden_layers: self.hidden_layers,
            history: self.history,
        }
    }

    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, msg: String| Err(Error::invalid(format!("mnn.{what}"), msg));
        if self.hidden == 0 || self.hidden > 4096 {
            return bad("hidden", format!("{} neurons; expected 1..=4096", self.hidden));
        }
        if self.hidden_layers == 0 || self.hidden_layers > 8 {
            return bad("hidden_layers", format!("{}; expected 1..=8", self.hidden_layers));
        }
        if self.history == 0 || self.history > 1000 {
            return bad("history", format!("{} frames; expected 1..=1000", self.history));
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1".into());
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad("learning_rate", format!("{}; expected > 0", self.learning_rate));
        }
        if !(self.final_lr_fraction.is_finite() && self.final_lr_fraction > 0.0) {
            return bad("final_lr_fraction", format!("{}; expected > 0", self.final_lr_fraction));
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return bad("val_fraction", format!("{}; expected 0 ≤ f < 1", self.val_fraction));
        }
        if !(1..=HORIZON).contains(&self.loss_horizon) {
            return bad("loss_horizon", format!("{}; expected 1..={HORIZON}", self.loss_horizon));
        }
        if !(self.grad_clip.is_finite() && self.grad_clip >= 0.0) {
            return bad("grad_clip", format!("{}; expected ≥ 0", self.grad_clip));
        }
        Ok(())
    }
}
