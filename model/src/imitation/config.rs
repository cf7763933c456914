//! What to train: the label source ([`LabelSource`]) and the configuration of the network
//! and its training ([`ImitationConfig`]), with its checks.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use pmp_common::grid::{CHANNELS, GridGeometry, GridMode};

use super::SampleSpec;
use crate::encoder::EncoderConfig;
use crate::{Error, Result};

/// Which decision of the recorded vehicle the network imitates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LabelSource {
    /// The rule-based decision (the paper's choice, the default).
    #[default]
    Rule,
    /// The logged driver's own action.
    Human,
}

impl LabelSource {
    /// The name used in configuration and on the command line: `rule` or `human`.
    pub fn name(self) -> &'static str {
        match self {
            LabelSource::Rule => "rule",
            LabelSource::Human => "human",
        }
    }
}

impl std::fmt::Display for LabelSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for LabelSource {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "rule" => Ok(LabelSource::Rule),
            "human" => Ok(LabelSource::Human),
            _ => Err(Error::invalid(
                "label source",
                format!("`{s}` is not a label source; expected `rule` or `human`"),
            )),
        }
    }
}

/// Configuration of the imitation network and its training. Every field has a default
/// (`#[serde(default)]`), so a config file names only what it changes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImitationConfig {
    /// Architecture of the state encoder (shared with the DDQN).
    pub encoder: EncoderConfig,
    /// Hidden units of the one hidden layer of each decision head. Default 64.
    pub head_hidden: i64,
    /// Training epochs, the first over all samples (then pruning). Default 10.
    pub epochs: usize,
    /// Adam learning rate. Default 1e-3.
    pub lr: f64,
    /// Samples per gradient step. Default 256.
    pub batch_size: usize,
    /// Which channels the grids fill: `p`, `pp` or `pmp` (the default).
    pub grid_mode: GridMode,
    /// The decisions imitated: `rule` (the default, the paper's) or `human`.
    pub label_source: LabelSource,
    /// Cell sizes of the grids (must match the environment's for [`ImitationPolicy`]).
    ///
    /// [`ImitationPolicy`]: super::ImitationPolicy
    pub grid: GridGeometry,
    /// Share of the vehicles held out for validation by [`prepare`] (`0 ≤ f < 1`).
    /// Default 0.2.
    ///
    /// [`prepare`]: super::prepare
    pub val_fraction: f64,
    /// Seed of the split, the initial weights and the sample order. Default 0.
    pub seed: u64,
    /// Keep every `n`-th frame of each vehicle when building samples (1 = every frame;
    /// consecutive frames are nearly identical). Default 1.
    pub sample_stride: usize,
    /// At most this many training samples (a seeded random subset, taken before the first
    /// epoch); `None` (the default) uses all.
    pub max_samples: Option<usize>,
    /// At most this many validation samples (a seeded random subset); `None` (the default)
    /// uses all.
    pub max_val_samples: Option<usize>,
    /// After the first epoch, remove the training samples the network already predicts right
    /// (both heads). Default true (the paper's pruning).
    pub prune_correct: bool,
    /// From the second epoch on, use 1 in this many "same lane & cruise" samples (by the
    /// rule-based decision). Default 5 (the paper's 20 %); 1 keeps them all.
    pub cruise_keep_every: usize,
}

impl Default for ImitationConfig {
    fn default() -> Self {
        ImitationConfig {
            encoder: EncoderConfig::default(),
            head_hidden: 64,
            epochs: 10,
            lr: 1e-3,
            batch_size: 256,
            grid_mode: GridMode::PMP,
            label_source: LabelSource::Rule,
            grid: GridGeometry::default(),
            val_fraction: 0.2,
            seed: 0,
            sample_stride: 1,
            max_samples: None,
            max_val_samples: None,
            prune_correct: true,
            cruise_keep_every: 5,
        }
    }
}

impl ImitationConfig {
    /// Checks every field's range (and that the encoder's convolutions fit 60 channels).
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, msg: String| Err(Error::invalid(format!("imitation {what}"), msg));
        let e = &self.encoder;
        for (what, v) in [
            ("encoder.conv1_channels", e.conv1_channels),
            ("encoder.conv1_time kernel", e.conv1_time.0),
            ("encoder.conv1_time stride", e.conv1_time.1),
            ("encoder.conv2_channels", e.conv2_channels),
            ("encoder.conv2_time kernel", e.conv2_time.0),
            ("encoder.conv2_time stride", e.conv2_time.1),
            ("encoder.embedding", e.embedding),
            ("head_hidden", self.head_hidden),
        ] {
            if v < 1 {
                return bad(what, format!("{v} must be at least 1"));
            }
        }
        let t1 = CHANNELS as i64 - e.conv1_time.0;
        if t1 < 0 || t1 / e.conv1_time.1 + 1 < e.conv2_time.0 {
            return bad(
                "encoder",
                format!(
                    "time kernels {:?} and {:?} do not fit {CHANNELS} channels",
                    e.conv1_time, e.conv2_time
                ),
            );
        }
        if self.epochs == 0 {
            return bad("epochs", "must be at least 1".into());
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1".into());
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", format!("{} is not a positive learning rate", self.lr));
        }
        if !(self.val_fraction.is_finite() && (0.0..1.0).contains(&self.val_fraction)) {
            return bad("val_fraction", format!("{} is not in [0, 1)", self.val_fraction));
        }
        if self.sample_stride == 0 {
            return bad("sample_stride", "must be at least 1".into());
        }
        if self.cruise_keep_every == 0 {
            return bad(
                "cruise_keep_every",
                "must be at least 1 (1 keeps every cruise sample)".into(),
            );
        }
        if self.max_samples == Some(0) || self.max_val_samples == Some(0) {
            return bad(
                "max_samples",
                "a cap of 0 samples leaves nothing to train or test on".into(),
            );
        }
        self.grid.validate()?;
        Ok(())
    }

    /// How [`SampleSet::from_scenario`] builds samples for this configuration.
    ///
    /// [`SampleSet::from_scenario`]: super::SampleSet::from_scenario
    pub fn sample_spec(&self) -> SampleSpec {
        SampleSpec {
            mode: self.grid_mode,
            source: self.label_source,
            grid: self.grid,
            stride: self.sample_stride,
        }
    }
}
