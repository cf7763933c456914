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

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::time::Instant;

use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use pmp_common::action::{Action, Lateral, Longitudinal};
use pmp_common::env::{self, Env, EnvConfig, Scenario};
use pmp_common::grid::{
    CHANNELS, COLS, CompactGrid, ContextGrid, GridGeometry, GridMode, LEN, ROWS,
};
use pmp_common::policy::Policy;

use crate::checkpoint::{self, DataFingerprint, Manifest, ModelKind};
use crate::encoder::{Encoder, EncoderConfig};
use crate::{Error, Result};

/// Classes of the lateral head (hard left … hard right, [`Lateral`] order).
pub const LATERAL_CLASSES: usize = 5;
/// Classes of the longitudinal head (accelerate … brake, [`Longitudinal`] order).
pub const LONGITUDINAL_CLASSES: usize = 4;
/// File name of the training report written into a checkpoint directory by
/// [`ImitationModel::save`].
pub const REPORT_FILE: &str = "report.json";
/// Samples per forward pass when evaluating (no gradients).
const EVAL_BATCH: usize = 1024;

// ---------------------------------------------------------------------------------------------
// Configuration
// ---------------------------------------------------------------------------------------------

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
    pub grid: GridGeometry,
    /// Share of the vehicles held out for validation by [`prepare`] (`0 ≤ f < 1`).
    /// Default 0.2.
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
    pub fn sample_spec(&self) -> SampleSpec {
        SampleSpec {
            mode: self.grid_mode,
            source: self.label_source,
            grid: self.grid,
            stride: self.sample_stride,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Samples
// ---------------------------------------------------------------------------------------------

/// How samples are drawn from a scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleSpec {
    /// Which channels the grids fill.
    pub mode: GridMode,
    /// The decision that becomes the target.
    pub source: LabelSource,
    /// Cell sizes.
    pub grid: GridGeometry,
    /// Every `stride`-th frame of each vehicle (from its first frame with 3 s of history).
    pub stride: usize,
}

impl Default for SampleSpec {
    fn default() -> Self {
        ImitationConfig::default().sample_spec()
    }
}

/// One training sample: the grid a recorded vehicle saw at one frame, and its decisions.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sample {
    /// The grid, losslessly compact.
    pub grid: CompactGrid,
    /// The decision to imitate (rule-based or human, by the set's [`LabelSource`]).
    pub target: Action,
    /// The rule-based decision (cruise sub-sampling uses it whatever the label source).
    pub rule: Action,
    /// Index of the window in [`SampleSet::windows`] (or a caller's key for hand-made sets).
    pub window: u16,
    /// NGSIM vehicle id.
    pub vehicle: u32,
    /// Row of the (vehicle, frame) in its window's `Dataset`.
    pub row: u32,
}

impl Sample {
    /// Whether the rule-based decision is "same lane & cruise" (the class pruning thins out).
    #[inline]
    pub fn is_cruise(&self) -> bool {
        self.rule == Action::CRUISE
    }

    /// The vehicle's key across windows: (window, vehicle id).
    #[inline]
    pub fn vehicle_key(&self) -> (u16, u32) {
        (self.window, self.vehicle)
    }
}

/// Where the samples of one window came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleWindow {
    /// The window's data fingerprint.
    pub data: DataFingerprint,
    /// Id of the predictor whose cached predictions filled the future channels.
    pub predictor: String,
    /// Samples taken from it.
    pub samples: usize,
}

/// Samples of one grid mode and label source, with the windows they came from. About 456
/// bytes per sample (the US-101 excerpt's 147 k samples take 67 MB).
#[derive(Debug, Clone)]
pub struct SampleSet {
    mode: GridMode,
    source: LabelSource,
    windows: Vec<SampleWindow>,
    samples: Vec<Sample>,
}

impl SampleSet {
    /// An empty set.
    pub fn new(mode: GridMode, source: LabelSource) -> SampleSet {
        SampleSet { mode, source, windows: Vec::new(), samples: Vec::new() }
    }

    /// The samples of `tracks` (indices into `sc.ds.tracks`) of one scenario.
    pub fn from_scenario(sc: &Scenario, tracks: &[u32], spec: &SampleSpec) -> Result<SampleSet> {
        let mut set = SampleSet::new(spec.mode, spec.source);
        set.add_scenario(sc, tracks, spec)?;
        Ok(set)
    }

    /// Adds the samples of `tracks` of another window (built in parallel over tracks, kept in
    /// track order). The spec's mode and source must be the set's.
    pub fn add_scenario(&mut self, sc: &Scenario, tracks: &[u32], spec: &SampleSpec) -> Result<()> {
        if spec.mode != self.mode || spec.source != self.source {
            return Err(Error::invalid(
                "samples",
                format!(
                    "a {} / {} set cannot take {} / {} samples",
                    self.mode, self.source, spec.mode, spec.source
                ),
            ));
        }
        if spec.stride == 0 {
            return Err(Error::invalid("samples", "stride must be at least 1"));
        }
        spec.grid.validate()?;
        let window = u16::try_from(self.windows.len())
            .map_err(|_| Error::invalid("samples", "more than 65535 windows in one set"))?;
        let ds = &sc.ds;
        let per_track: Vec<Result<Vec<Sample>>> = tracks
            .par_iter()
            .map(|&track| {
                let vehicle = ds
                    .tracks
                    .get(track as usize)
                    .ok_or_else(|| {
                        Error::invalid("track", format!("{track} is not a track of {}", ds.name))
                    })?
                    .vehicle;
                let mut out = Vec::new();
                let mut failed: Option<Error> = None;
                env::logged_observations(sc, track, spec.mode, &spec.grid, |k, row, grid| {
                    if failed.is_some() || !(k as usize).is_multiple_of(spec.stride) {
                        return;
                    }
                    let (Some(&rule), Some(&human)) =
                        (sc.labels.rule.get(row), sc.labels.human.get(row))
                    else {
                        failed = Some(Error::invalid("labels", format!("no labels for row {row}")));
                        return;
                    };
                    match CompactGrid::encode(grid) {
                        Ok(grid) => out.push(Sample {
                            grid,
                            target: match spec.source {
                                LabelSource::Rule => rule,
                                LabelSource::Human => human,
                            },
                            rule,
                            window,
                            vehicle,
                            row: row as u32,
                        }),
                        Err(e) => failed = Some(e.into()),
                    }
                })?;
                match failed {
                    Some(e) => Err(e),
                    None => Ok(out),
                }
            })
            .collect();
        let before = self.samples.len();
        for r in per_track {
            self.samples.extend(r?);
        }
        self.windows.push(SampleWindow {
            data: DataFingerprint::of(ds),
            predictor: sc.preds.model_id().to_string(),
            samples: self.samples.len() - before,
        });
        Ok(())
    }

    /// Adds one hand-made sample (tests, synthetic data); `window` is only a key here.
    pub fn push(
        &mut self,
        grid: &ContextGrid,
        target: Action,
        rule: Action,
        window: u16,
        vehicle: u32,
        row: u32,
    ) -> Result<()> {
        let grid = CompactGrid::encode(grid)?;
        self.samples.push(Sample { grid, target, rule, window, vehicle, row });
        Ok(())
    }

    /// The grid mode of every sample.
    pub fn mode(&self) -> GridMode {
        self.mode
    }

    /// The label source of every target.
    pub fn source(&self) -> LabelSource {
        self.source
    }

    /// The windows the samples came from.
    pub fn windows(&self) -> &[SampleWindow] {
        &self.windows
    }

    /// The samples.
    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether the set holds no sample.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The distinct vehicles, as (window, vehicle id).
    pub fn vehicles(&self) -> BTreeSet<(u16, u32)> {
        self.samples.iter().map(Sample::vehicle_key).collect()
    }

    /// Samples per lateral and per longitudinal target class.
    pub fn class_counts(&self) -> ([u64; LATERAL_CLASSES], [u64; LONGITUDINAL_CLASSES]) {
        counts(self.samples.iter())
    }

    /// Samples whose rule-based decision is "same lane & cruise".
    pub fn cruise_count(&self) -> usize {
        self.samples.iter().filter(|s| s.is_cruise()).count()
    }

    fn with_samples(&self, samples: Vec<Sample>) -> SampleSet {
        SampleSet { mode: self.mode, source: self.source, windows: self.windows.clone(), samples }
    }

    /// Splits by vehicle: a seeded shuffle of the distinct vehicles puts
    /// `round(n × val_fraction)` of them (at least one, and at most `n − 1`, when the fraction
    /// is positive and there are two or more) into the second set and the rest into the first.
    /// No vehicle is in both; the same seed gives the same split. Returns (train, validation).
    pub fn split_by_vehicle(&self, val_fraction: f64, seed: u64) -> Result<(SampleSet, SampleSet)> {
        self.clone().into_split_by_vehicle(val_fraction, seed)
    }

    /// Like [`SampleSet::split_by_vehicle`], consuming the set (no copy of the samples).
    pub fn into_split_by_vehicle(
        self,
        val_fraction: f64,
        seed: u64,
    ) -> Result<(SampleSet, SampleSet)> {
        if !(val_fraction.is_finite() && (0.0..1.0).contains(&val_fraction)) {
            return Err(Error::invalid("val_fraction", format!("{val_fraction} is not in [0, 1)")));
        }
        let mut keys: Vec<(u16, u32)> = self.vehicles().into_iter().collect();
        keys.shuffle(&mut StdRng::seed_from_u64(seed ^ SPLIT_SALT));
        let n = keys.len();
        let mut n_val = (n as f64 * val_fraction).round() as usize;
        if val_fraction > 0.0 && n >= 2 {
            n_val = n_val.clamp(1, n - 1);
        }
        let val_keys: BTreeSet<(u16, u32)> = keys[..n_val.min(n)].iter().copied().collect();
        let SampleSet { mode, source, windows, samples } = self;
        let (val, train): (Vec<Sample>, Vec<Sample>) =
            samples.into_iter().partition(|s| val_keys.contains(&s.vehicle_key()));
        let set = |samples| SampleSet { mode, source, windows: windows.clone(), samples };
        Ok((set(train), set(val)))
    }

    /// A seeded random subset of at most `max` samples, in the original order.
    pub fn subsample(&self, max: usize, seed: u64) -> SampleSet {
        if self.samples.len() <= max {
            return self.clone();
        }
        let mut rng = StdRng::seed_from_u64(seed);
        let mut idx = rand::seq::index::sample(&mut rng, self.samples.len(), max).into_vec();
        idx.sort_unstable();
        self.with_samples(idx.into_iter().map(|i| self.samples[i].clone()).collect())
    }

    /// Decodes the grids of samples `idx` into `buf` (`idx.len() × 2340` values, the batch
    /// layout `[N, 60, 13, 3]`).
    pub fn decode_into(&self, idx: &[usize], buf: &mut Vec<f32>) -> Result<()> {
        buf.resize(idx.len() * LEN, 0.0);
        let mut grid = ContextGrid::new();
        for (k, &i) in idx.iter().enumerate() {
            let s = self.samples.get(i).ok_or_else(|| {
                Error::invalid("samples", format!("index {i} of a set of {}", self.samples.len()))
            })?;
            s.grid.decode(&mut grid)?;
            buf[k * LEN..(k + 1) * LEN].copy_from_slice(grid.values());
        }
        Ok(())
    }

    /// The grids of samples `idx` as a `[N, 60, 13, 3]` float tensor.
    pub fn batch_tensor(&self, idx: &[usize]) -> Result<Tensor> {
        let mut buf = Vec::new();
        self.decode_into(idx, &mut buf)?;
        grids_tensor(&buf, idx.len())
    }
}

/// Mixed into the split seed, so that the split's shuffle is not the training order's.
const SPLIT_SALT: u64 = 0x5eed_5b17_0000_0001;

fn grids_tensor(buf: &[f32], n: usize) -> Result<Tensor> {
    Ok(Tensor::f_from_slice(buf)?.f_view([n as i64, CHANNELS as i64, ROWS as i64, COLS as i64])?)
}

fn counts<'a>(
    samples: impl Iterator<Item = &'a Sample>,
) -> ([u64; LATERAL_CLASSES], [u64; LONGITUDINAL_CLASSES]) {
    let (mut lat, mut lon) = ([0u64; LATERAL_CLASSES], [0u64; LONGITUDINAL_CLASSES]);
    for s in samples {
        lat[s.target.lateral as usize] += 1;
        lon[s.target.longitudinal as usize] += 1;
    }
    (lat, lon)
}

/// Builds the samples of every track of every scenario with `cfg`'s grid mode, label source,
/// geometry and stride, and splits them by vehicle with `cfg.val_fraction` and `cfg.seed`.
/// Returns (train, validation).
pub fn prepare(cfg: &ImitationConfig, scenarios: &[&Scenario]) -> Result<(SampleSet, SampleSet)> {
    cfg.validate()?;
    let spec = cfg.sample_spec();
    let mut all = SampleSet::new(spec.mode, spec.source);
    for sc in scenarios {
        let tracks: Vec<u32> = (0..sc.ds.tracks.len() as u32).collect();
        all.add_scenario(sc, &tracks, &spec)?;
    }
    all.into_split_by_vehicle(cfg.val_fraction, cfg.seed)
}

// ---------------------------------------------------------------------------------------------
// Network
// ---------------------------------------------------------------------------------------------

/// A decision head: one hidden ReLU layer, then one logit per class.
#[derive(Debug)]
struct Head {
    fc1: nn::Linear,
    fc2: nn::Linear,
}

impl Head {
    fn new(p: &nn::Path, input: i64, hidden: i64, classes: i64) -> Head {
        Head {
            fc1: nn::linear(p / "fc1", input, hidden, Default::default()),
            fc2: nn::linear(p / "fc2", hidden, classes, Default::default()),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        x.apply(&self.fc1).relu().apply(&self.fc2)
    }
}

/// The imitation network: the [`Encoder`] (variables under `encoder`), then the lateral
/// (`lateral.fc1`, `lateral.fc2`) and longitudinal (`longitudinal.fc1`, `longitudinal.fc2`)
/// heads.
#[derive(Debug)]
pub struct ImitationNet {
    /// The state encoder.
    pub encoder: Encoder,
    lateral: Head,
    longitudinal: Head,
}

impl ImitationNet {
    /// Creates the network's variables under `p` (use `vs.root()`, so that the encoder's are
    /// `encoder.conv1.weight` and so on).
    pub fn new(p: &nn::Path, cfg: &ImitationConfig) -> ImitationNet {
        let encoder = Encoder::new(&(p / "encoder"), &cfg.encoder);
        let e = cfg.encoder.embedding;
        ImitationNet {
            encoder,
            lateral: Head::new(&(p / "lateral"), e, cfg.head_hidden, LATERAL_CLASSES as i64),
            longitudinal: Head::new(
                &(p / "longitudinal"),
                e,
                cfg.head_hidden,
                LONGITUDINAL_CLASSES as i64,
            ),
        }
    }

    /// Logits `([N, 5], [N, 4])` of grids `[N, 60, 13, 3]`.
    pub fn logits(&self, grids: &Tensor) -> (Tensor, Tensor) {
        let z = self.encoder.forward(grids);
        (self.lateral.forward(&z), self.longitudinal.forward(&z))
    }

    /// The loss: BCE of the sigmoid outputs against one-hot targets (`[N, 5]`, `[N, 4]`),
    /// averaged over samples and classes per head, summed over the heads.
    pub fn loss(&self, grids: &Tensor, lateral: &Tensor, longitudinal: &Tensor) -> Result<Tensor> {
        let (a, b) = self.logits(grids);
        bce(&a, &b, lateral, longitudinal)
    }
}

fn bce(lat_logits: &Tensor, lon_logits: &Tensor, lat: &Tensor, lon: &Tensor) -> Result<Tensor> {
    let none: Option<&Tensor> = None;
    let a = lat_logits.f_binary_cross_entropy_with_logits(lat, none, none, tch::Reduction::Mean)?;
    let b = lon_logits.f_binary_cross_entropy_with_logits(lon, none, none, tch::Reduction::Mean)?;
    Ok(a.f_add(&b)?)
}

/// One-hot targets of samples `idx`: (`[N, 5]`, `[N, 4]`).
fn one_hot(set: &SampleSet, idx: &[usize]) -> Result<(Tensor, Tensor)> {
    let n = idx.len();
    let mut lat = vec![0f32; n * LATERAL_CLASSES];
    let mut lon = vec![0f32; n * LONGITUDINAL_CLASSES];
    for (k, &i) in idx.iter().enumerate() {
        let s = &set.samples[i];
        lat[k * LATERAL_CLASSES + s.target.lateral as usize] = 1.0;
        lon[k * LONGITUDINAL_CLASSES + s.target.longitudinal as usize] = 1.0;
    }
    Ok((
        Tensor::f_from_slice(&lat)?.f_view([n as i64, LATERAL_CLASSES as i64])?,
        Tensor::f_from_slice(&lon)?.f_view([n as i64, LONGITUDINAL_CLASSES as i64])?,
    ))
}

/// Seeded initial weights: every weight `U(±√(6 / fan_in))` (Kaiming uniform for ReLU, as
/// `tch` draws it), every bias 0, then the heads' output biases at the log-odds of the class
/// shares `priors` (when given).
fn init_weights(vs: &nn::VarStore, seed: u64, priors: Option<(&[f64], &[f64])>) -> Result<()> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    tch::no_grad(|| -> Result<()> {
        for (name, mut t) in vars {
            let size = t.size();
            let numel: i64 = size.iter().product();
            let values: Vec<f32> = if size.len() >= 2 {
                let fan_in: i64 = size[1..].iter().product();
                let bound = (6.0 / fan_in.max(1) as f64).sqrt() as f32;
                (0..numel).map(|_| rng.random_range(-bound..bound)).collect()
            } else {
                let p = match (priors, name.as_str()) {
                    (Some((lat, _)), "lateral.fc2.bias") => Some(lat),
                    (Some((_, lon)), "longitudinal.fc2.bias") => Some(lon),
                    _ => None,
                };
                match p {
                    Some(p) if p.len() as i64 == numel => p
                        .iter()
                        .map(|&q| {
                            let q = q.clamp(1e-4, 1.0 - 1e-4);
                            (q / (1.0 - q)).ln() as f32
                        })
                        .collect(),
                    _ => vec![0.0; numel as usize],
                }
            };
            let src =
                Tensor::f_from_slice(&values)?.f_view(size.as_slice())?.f_to_kind(t.kind())?;
            t.f_copy_(&src.f_to_device(t.device())?)?;
        }
        Ok(())
    })
}

// ---------------------------------------------------------------------------------------------
// Evaluation
// ---------------------------------------------------------------------------------------------

/// Loss and confusion matrices of a pass over some samples.
struct Evaluation {
    loss: f64,
    samples: usize,
    lateral: [[u64; LATERAL_CLASSES]; LATERAL_CLASSES],
    longitudinal: [[u64; LONGITUDINAL_CLASSES]; LONGITUDINAL_CLASSES],
    /// Per sample (in `idx` order): both heads right.
    correct: Vec<bool>,
}

impl Evaluation {
    fn accuracy<const C: usize>(m: &[[u64; C]; C]) -> f64 {
        let total: u64 = m.iter().flatten().sum();
        let right: u64 = (0..C).map(|i| m[i][i]).sum();
        if total == 0 { 0.0 } else { right as f64 / total as f64 }
    }
}

fn argmax_rows(t: &Tensor) -> Result<Vec<i64>> {
    Ok(Vec::<i64>::try_from(&t.f_argmax(1, false)?)?)
}

/// The loss of constant predictions `lat` / `lon` (class shares, clamped away from 0 and 1)
/// over every sample of `set`.
fn prior_loss(set: &SampleSet, lat: &[f64], lon: &[f64]) -> f64 {
    let head = |p: &[f64], truth: usize| {
        let sum: f64 = p
            .iter()
            .enumerate()
            .map(|(c, &q)| {
                let q = q.clamp(1e-7, 1.0 - 1e-7);
                if c == truth { -q.ln() } else { -(1.0 - q).ln() }
            })
            .sum();
        sum / p.len() as f64
    };
    let total: f64 = set
        .samples
        .iter()
        .map(|s| head(lat, s.target.lateral as usize) + head(lon, s.target.longitudinal as usize))
        .sum();
    total / set.len().max(1) as f64
}

/// Runs `net` over samples `idx` without gradients.
fn evaluate(
    net: &ImitationNet,
    set: &SampleSet,
    idx: &[usize],
    device: Device,
) -> Result<Evaluation> {
    let mut ev = Evaluation {
        loss: 0.0,
        samples: idx.len(),
        lateral: [[0; LATERAL_CLASSES]; LATERAL_CLASSES],
        longitudinal: [[0; LONGITUDINAL_CLASSES]; LONGITUDINAL_CLASSES],
        correct: Vec::with_capacity(idx.len()),
    };
    let mut buf = Vec::new();
    let mut loss_sum = 0.0;
    for chunk in idx.chunks(EVAL_BATCH) {
        set.decode_into(chunk, &mut buf)?;
        let x = grids_tensor(&buf, chunk.len())?.f_to_device(device)?;
        let (lat_t, lon_t) = one_hot(set, chunk)?;
        let (a, b, loss) = tch::no_grad(|| -> Result<(Tensor, Tensor, f64)> {
            let (a, b) = net.logits(&x);
            let loss = bce(&a, &b, &lat_t.f_to_device(device)?, &lon_t.f_to_device(device)?)?;
            Ok((a, b, loss.f_double_value(&[])?))
        })?;
        loss_sum += loss * chunk.len() as f64;
        let (pa, pb) = (argmax_rows(&a)?, argmax_rows(&b)?);
        for (k, &i) in chunk.iter().enumerate() {
            let s = &set.samples[i];
            let (ta, tb) = (s.target.lateral as usize, s.target.longitudinal as usize);
            let (qa, qb) = (pa[k] as usize, pb[k] as usize);
            if qa >= LATERAL_CLASSES || qb >= LONGITUDINAL_CLASSES {
                return Err(Error::invalid(
                    "prediction",
                    format!("class {qa} / {qb} out of range"),
                ));
            }
            ev.lateral[ta][qa] += 1;
            ev.longitudinal[tb][qb] += 1;
            ev.correct.push(ta == qa && tb == qb);
        }
    }
    ev.loss = if idx.is_empty() { 0.0 } else { loss_sum / idx.len() as f64 };
    Ok(ev)
}

// ---------------------------------------------------------------------------------------------
// Pruning
// ---------------------------------------------------------------------------------------------

/// The paper's step 2: the samples of `idx` that `correct` (aligned with `idx`) does not mark
/// as predicted right.
fn drop_correct(idx: &[usize], correct: &[bool]) -> Vec<usize> {
    idx.iter().zip(correct).filter(|(_, c)| !**c).map(|(&i, _)| i).collect()
}

/// The 1-in-`every` cruise rule of the later epochs, with its counter `k_cruise` kept across
/// epochs.
#[derive(Debug, Clone)]
struct CruiseSampler {
    every: u64,
    k_cruise: u64,
}

impl CruiseSampler {
    fn new(every: usize) -> CruiseSampler {
        CruiseSampler { every: every.max(1) as u64, k_cruise: 0 }
    }

    /// The samples of `order` this epoch uses: every non-cruise one, and a cruise one when
    /// `k_cruise % every == 0` (the counter grows with every cruise sample met).
    fn select(&mut self, set: &SampleSet, order: &[usize]) -> Vec<usize> {
        let mut out = Vec::with_capacity(order.len());
        for &i in order {
            if set.samples[i].is_cruise() {
                let keep = self.k_cruise.is_multiple_of(self.every);
                self.k_cruise += 1;
                if !keep {
                    continue;
                }
            }
            out.push(i);
        }
        out
    }
}

// ---------------------------------------------------------------------------------------------
// Report
// ---------------------------------------------------------------------------------------------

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
    fn new<const C: usize>(names: [&str; C], m: &[[u64; C]; C], train: &[u64; C]) -> HeadReport {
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

const LATERAL_NAMES: [&str; LATERAL_CLASSES] =
    ["hard left", "soft left", "same lane", "soft right", "hard right"];
const LONGITUDINAL_NAMES: [&str; LONGITUDINAL_CLASSES] =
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

// ---------------------------------------------------------------------------------------------
// Training
// ---------------------------------------------------------------------------------------------

/// What [`train`] reports while it runs.
#[derive(Debug, Clone, PartialEq)]
pub enum TrainProgress {
    /// A gradient step.
    Batch {
        /// 1-based epoch.
        epoch: usize,
        /// Epochs in all.
        epochs: usize,
        /// 1-based batch of the epoch.
        batch: usize,
        /// Batches of the epoch.
        batches: usize,
        /// This batch's loss.
        loss: f64,
    },
    /// The pruning after epoch 1 is done.
    Pruned(PruningStats),
    /// An epoch is done (validated).
    Epoch(EpochStats),
}

/// Trains the imitation network on `train` and evaluates it on `val` (other vehicles: the two
/// sets must share no vehicle, and both must be in `cfg`'s grid mode and label source).
///
/// `cfg.max_samples` / `cfg.max_val_samples` cap the sets first (seeded subsets). Epoch 1 uses
/// every training sample, then the pruning of the module doc runs, then epochs 2.. use the
/// remaining samples with 1 in `cfg.cruise_keep_every` cruise samples. If pruning leaves
/// nothing, training stops there. Adam with `cfg.lr`, batches of `cfg.batch_size`, samples
/// shuffled each epoch by `cfg.seed`. libtorch runs with the calling thread's thread count
/// (`tch::set_num_threads`; one thread makes a run reproducible bit for bit).
pub fn train(
    cfg: &ImitationConfig,
    train: &SampleSet,
    val: &SampleSet,
    progress: &mut dyn FnMut(&TrainProgress),
) -> Result<(ImitationModel, ImitationReport)> {
    let started = Instant::now();
    cfg.validate()?;
    for (name, set) in [("training", train), ("validation", val)] {
        if set.mode() != cfg.grid_mode || set.source() != cfg.label_source {
            return Err(Error::invalid(
                "imitation samples",
                format!(
                    "the {name} set holds {} grids with {} labels; the config asks for {} grids with {} labels",
                    set.mode(),
                    set.source(),
                    cfg.grid_mode,
                    cfg.label_source
                ),
            ));
        }
        if set.is_empty() {
            return Err(Error::invalid("imitation samples", format!("the {name} set is empty")));
        }
    }
    // Vehicles by (window fingerprint, id): the sets may list their windows differently.
    let ids = |set: &SampleSet| -> BTreeSet<(String, u32)> {
        let name = |w: u16| {
            set.windows.get(w as usize).map_or_else(
                || format!("#{w}"),
                |x| format!("{} {}", x.data.window, x.data.fingerprint),
            )
        };
        set.vehicles().into_iter().map(|(w, v)| (name(w), v)).collect()
    };
    if let Some((w, v)) = ids(train).intersection(&ids(val)).next() {
        return Err(Error::invalid(
            "imitation samples",
            format!("vehicle {v} of window {w} is in both the training and the validation set"),
        ));
    }
    let capped = |set: &'_ SampleSet, max: Option<usize>, salt: u64| -> Option<SampleSet> {
        max.filter(|&m| set.len() > m).map(|m| set.subsample(m, cfg.seed ^ salt))
    };
    let (train_cap, val_cap) =
        (capped(train, cfg.max_samples, 0x7a11), capped(val, cfg.max_val_samples, 0x0a11));
    let train_set = train_cap.as_ref().unwrap_or(train);
    let val_set = val_cap.as_ref().unwrap_or(val);
    let (train_lat, train_lon) = train_set.class_counts();
    let n = train_set.len() as f64;
    let lat_prior: Vec<f64> = train_lat.iter().map(|&c| c as f64 / n).collect();
    let lon_prior: Vec<f64> = train_lon.iter().map(|&c| c as f64 / n).collect();

    let device = Device::Cpu;
    let vs = nn::VarStore::new(device);
    let net = ImitationNet::new(&vs.root(), cfg);
    init_weights(&vs, cfg.seed, Some((&lat_prior, &lon_prior)))?;
    let mut opt = nn::Adam::default().build(&vs, cfg.lr)?;
    let mut rng = StdRng::seed_from_u64(cfg.seed.wrapping_add(1));

    let val_idx: Vec<usize> = (0..val_set.len()).collect();
    let initial_val_loss = evaluate(&net, val_set, &val_idx, device)?.loss;
    let prior_val_loss = prior_loss(val_set, &lat_prior, &lon_prior);

    let mut pool: Vec<usize> = (0..train_set.len()).collect();
    let mut sampler = CruiseSampler::new(cfg.cruise_keep_every);
    let mut epochs = Vec::with_capacity(cfg.epochs);
    let mut pruning = None;
    let mut buf = Vec::new();
    let mut last = None;
    for epoch in 1..=cfg.epochs {
        let t0 = Instant::now();
        if epoch == 2 {
            let before = pool.len();
            if cfg.prune_correct {
                let ev = evaluate(&net, train_set, &pool, device)?;
                pool = drop_correct(&pool, &ev.correct);
            }
            let p = PruningStats {
                before,
                removed: before - pool.len(),
                after: pool.len(),
                cruise_after: pool.iter().filter(|&&i| train_set.samples[i].is_cruise()).count(),
            };
            progress(&TrainProgress::Pruned(p.clone()));
            pruning = Some(p);
        }
        let mut order = pool.clone();
        order.shuffle(&mut rng);
        let used = if epoch == 1 { order } else { sampler.select(train_set, &order) };
        if used.is_empty() {
            tracing::info!(epoch, "imitation: no training samples left after pruning; stopping");
            break;
        }
        let cruise_samples = used.iter().filter(|&&i| train_set.samples[i].is_cruise()).count();
        let batches = used.len().div_ceil(cfg.batch_size);
        let mut loss_sum = 0.0;
        for (b, chunk) in used.chunks(cfg.batch_size).enumerate() {
            train_set.decode_into(chunk, &mut buf)?;
            let x = grids_tensor(&buf, chunk.len())?.f_to_device(device)?;
            let (lat_t, lon_t) = one_hot(train_set, chunk)?;
            let loss = net.loss(&x, &lat_t.f_to_device(device)?, &lon_t.f_to_device(device)?)?;
            opt.zero_grad();
            loss.f_backward()?;
            opt.step();
            let l = loss.f_double_value(&[])?;
            if !l.is_finite() {
                return Err(Error::invalid(
                    "imitation training",
                    format!("loss {l} at epoch {epoch}, batch {}", b + 1),
                ));
            }
            loss_sum += l * chunk.len() as f64;
            progress(&TrainProgress::Batch {
                epoch,
                epochs: cfg.epochs,
                batch: b + 1,
                batches,
                loss: l,
            });
        }
        let ev = evaluate(&net, val_set, &val_idx, device)?;
        let stats = EpochStats {
            epoch,
            samples: used.len(),
            cruise_samples,
            train_loss: loss_sum / used.len() as f64,
            val_loss: ev.loss,
            val_lateral_accuracy: Evaluation::accuracy(&ev.lateral),
            val_longitudinal_accuracy: Evaluation::accuracy(&ev.longitudinal),
            seconds: t0.elapsed().as_secs_f64(),
        };
        tracing::debug!(?stats, "imitation epoch");
        progress(&TrainProgress::Epoch(stats.clone()));
        epochs.push(stats);
        last = Some(ev);
    }

    let ev = match last {
        Some(ev) => ev,
        None => evaluate(&net, val_set, &val_idx, device)?,
    };
    let joint = ev.correct.iter().filter(|c| **c).count() as f64 / ev.samples.max(1) as f64;
    let report = ImitationReport {
        config: cfg.clone(),
        data: train_set.windows().to_vec(),
        train_samples: train_set.len(),
        val_samples: val_set.len(),
        train_vehicles: train_set.vehicles().len(),
        val_vehicles: val_set.vehicles().len(),
        initial_val_loss,
        prior_val_loss,
        epochs,
        pruning,
        lateral: HeadReport::new(LATERAL_NAMES, &ev.lateral, &train_lat),
        longitudinal: HeadReport::new(LONGITUDINAL_NAMES, &ev.longitudinal, &train_lon),
        joint_accuracy: joint,
        seconds: started.elapsed().as_secs_f64(),
    };
    let model = ImitationModel {
        vs,
        net,
        cfg: cfg.clone(),
        data: train_set.windows().iter().map(|w| w.data.clone()).collect(),
        epochs: report.epochs.len() as u64,
    };
    Ok((model, report))
}

// ---------------------------------------------------------------------------------------------
// Model
// ---------------------------------------------------------------------------------------------

/// A trained (or loaded) imitation network with its configuration.
#[derive(Debug)]
pub struct ImitationModel {
    vs: nn::VarStore,
    net: ImitationNet,
    cfg: ImitationConfig,
    data: Vec<DataFingerprint>,
    epochs: u64,
}

/// Reads the [`ImitationConfig`] (with its `encoder` and `grid_mode`) and the manifest of an
/// imitation checkpoint, without loading weights: what a DDQN needs to build a matching
/// encoder before [`checkpoint::load_partial`].
pub fn checkpoint_config(dir: &Path) -> Result<(ImitationConfig, Manifest)> {
    let manifest = checkpoint::load_manifest(dir)?;
    if manifest.kind != ModelKind::Imitation {
        return Err(Error::checkpoint(
            dir,
            format!("holds a {} model, expected an imitation model", manifest.kind),
        ));
    }
    let cfg: ImitationConfig = serde_json::from_value(manifest.config.clone())
        .map_err(|e| Error::checkpoint(dir, format!("imitation config: {e}")))?;
    cfg.validate()?;
    Ok((cfg, manifest))
}

impl ImitationModel {
    /// A fresh, untrained model of `cfg` (weights seeded by `cfg.seed`).
    pub fn new(cfg: &ImitationConfig) -> Result<ImitationModel> {
        cfg.validate()?;
        let vs = nn::VarStore::new(Device::Cpu);
        let net = ImitationNet::new(&vs.root(), cfg);
        init_weights(&vs, cfg.seed, None)?;
        Ok(ImitationModel { vs, net, cfg: cfg.clone(), data: Vec::new(), epochs: 0 })
    }

    /// The configuration (architecture, grid mode, training settings).
    pub fn config(&self) -> &ImitationConfig {
        &self.cfg
    }

    /// The network.
    pub fn net(&self) -> &ImitationNet {
        &self.net
    }

    /// The variables (`encoder.*`, `lateral.*`, `longitudinal.*`).
    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// Epochs trained.
    pub fn epochs(&self) -> u64 {
        self.epochs
    }

    /// Data fingerprints of the windows trained on.
    pub fn data(&self) -> &[DataFingerprint] {
        &self.data
    }

    /// Writes the model as checkpoint `dir` ([`ModelKind::Imitation`]; step = epochs trained;
    /// config = the [`ImitationConfig`]; data fingerprints; the report's headline metrics) and
    /// `report.json` (the whole report) beside the manifest. Returns the directory.
    pub fn save(&self, dir: &Path, report: &ImitationReport) -> Result<PathBuf> {
        let config = serde_json::to_value(&self.cfg)
            .map_err(|e| Error::checkpoint(dir, format!("config: {e}")))?;
        let mut manifest = Manifest::new(ModelKind::Imitation, self.epochs, config);
        manifest.data = self.data.clone();
        manifest.metrics = report.metrics();
        let dir = checkpoint::save(dir, manifest, &self.vs)?;
        let json = serde_json::to_vec_pretty(report)
            .map_err(|e| Error::checkpoint(&dir, format!("report: {e}")))?;
        let tmp = dir.join(format!(".{REPORT_FILE}.tmp"));
        std::fs::write(&tmp, json).map_err(|e| Error::io(&tmp, e))?;
        let path = dir.join(REPORT_FILE);
        std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
        Ok(dir)
    }

    /// Loads an imitation checkpoint written by [`ImitationModel::save`].
    pub fn load(dir: &Path) -> Result<ImitationModel> {
        let (cfg, _) = checkpoint_config(dir)?;
        let mut vs = nn::VarStore::new(Device::Cpu);
        let net = ImitationNet::new(&vs.root(), &cfg);
        let manifest = checkpoint::load(dir, ModelKind::Imitation, &mut vs)?;
        Ok(ImitationModel { vs, net, cfg, data: manifest.data, epochs: manifest.step })
    }

    /// Reads the `report.json` of a checkpoint directory.
    pub fn load_report(dir: &Path) -> Result<ImitationReport> {
        let path = dir.join(REPORT_FILE);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        serde_json::from_slice(&bytes)
            .map_err(|e| Error::checkpoint(dir, format!("{REPORT_FILE}: {e}")))
    }

    /// Class probabilities (sigmoid outputs) of grids `[N, 60, 13, 3]` (or one grid
    /// `[60, 13, 3]`): (`[N, 5]` lateral, `[N, 4]` longitudinal), without gradients. Fails on
    /// another shape.
    pub fn predict(&self, grids: &Tensor) -> Result<(Tensor, Tensor)> {
        let size = grids.size();
        let shape = [CHANNELS as i64, ROWS as i64, COLS as i64];
        let x = match size.as_slice() {
            [n, c, r, l] if [*c, *r, *l] == shape && *n > 0 => grids.shallow_clone(),
            [c, r, l] if [*c, *r, *l] == shape => grids.f_unsqueeze(0)?,
            _ => {
                return Err(Error::invalid(
                    "grids",
                    format!("shape {size:?}; expected [N, {CHANNELS}, {ROWS}, {COLS}]"),
                ));
            }
        };
        let x = x.f_to_kind(Kind::Float)?.f_to_device(self.vs.device())?;
        tch::no_grad(|| {
            let (a, b) = self.net.logits(&x);
            Ok((a.f_sigmoid()?, b.f_sigmoid()?))
        })
    }

    /// The actions (argmax per head) of a batch of grids.
    pub fn act_batch(&self, grids: &[ContextGrid]) -> Result<Vec<Action>> {
        if grids.is_empty() {
            return Ok(Vec::new());
        }
        let mut buf = Vec::with_capacity(grids.len() * LEN);
        for g in grids {
            buf.extend_from_slice(g.values());
        }
        let (a, b) = self.predict(&grids_tensor(&buf, grids.len())?)?;
        let (pa, pb) = (argmax_rows(&a)?, argmax_rows(&b)?);
        pa.iter()
            .zip(&pb)
            .map(|(&l, &g)| {
                let lat = Lateral::from_index(l as usize);
                let lon = Longitudinal::from_index(g as usize);
                match (lat, lon) {
                    (Some(lat), Some(lon)) => Ok(Action::new(lat, lon)),
                    _ => Err(Error::invalid("prediction", format!("class {l} / {g} out of range"))),
                }
            })
            .collect()
    }

    /// The action (argmax per head) for one grid; [`Action::CRUISE`] (with a warning in the
    /// log) should libtorch fail.
    pub fn act(&self, grid: &ContextGrid) -> Action {
        match self.act_batch(std::slice::from_ref(grid)) {
            Ok(a) => a.first().copied().unwrap_or(Action::CRUISE),
            Err(e) => {
                tracing::warn!(error = %e, "imitation model failed to act; cruising");
                Action::CRUISE
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Policy
// ---------------------------------------------------------------------------------------------

/// An [`ImitationModel`] as a [`Policy`] for evaluation: at each step it rebuilds the
/// environment's current observation (`env.observe`) and plays the network's argmax action.
/// The environment must build grids in the model's grid mode and geometry
/// ([`ImitationPolicy::check_env`]; `act` warns once when they differ).
#[derive(Debug)]
pub struct ImitationPolicy {
    model: Arc<ImitationModel>,
    grid: ContextGrid,
    name: String,
    warned: bool,
}

impl ImitationPolicy {
    /// A policy playing `model`, named `imitation-<mode>` (e.g. `imitation-pmp`).
    pub fn new(model: Arc<ImitationModel>) -> ImitationPolicy {
        let name = format!("imitation-{}", model.config().grid_mode);
        ImitationPolicy { model, grid: ContextGrid::new(), name, warned: false }
    }

    /// Renames the policy (for reports).
    pub fn with_name(mut self, name: impl Into<String>) -> ImitationPolicy {
        self.name = name.into();
        self
    }

    /// The model.
    pub fn model(&self) -> &Arc<ImitationModel> {
        &self.model
    }

    /// Checks that an environment configuration builds the grids the model was trained on.
    pub fn check_env(&self, cfg: &EnvConfig) -> Result<()> {
        let m = self.model.config();
        if cfg.mode != m.grid_mode || !same_geometry(&cfg.grid, &m.grid) {
            return Err(Error::invalid(
                "imitation policy",
                format!(
                    "the environment builds {} grids with {:?}; the model was trained on {} grids with {:?}",
                    cfg.mode, cfg.grid, m.grid_mode, m.grid
                ),
            ));
        }
        Ok(())
    }
}

/// Whether two geometries agree to 1e-9 relative (a geometry read back from JSON may differ
/// from the one written in the last bit).
fn same_geometry(a: &GridGeometry, b: &GridGeometry) -> bool {
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * x.abs().max(y.abs());
    close(a.row_length_m, b.row_length_m) && close(a.lane_width_m, b.lane_width_m)
}

impl Policy for ImitationPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn act(&mut self, env: &Env) -> Action {
        if !self.warned
            && let Err(e) = self.check_env(env.config())
        {
            tracing::warn!(error = %e, "imitation policy");
            self.warned = true;
        }
        env.observe(&mut self.grid);
        self.model.act(&self.grid)
    }
}

// ---------------------------------------------------------------------------------------------
// Encoder throughput
// ---------------------------------------------------------------------------------------------

/// Forward throughput of an encoder of `cfg` in states per second, at batch `batch`, over
/// random grids, timed for at least `min_seconds` after a warm-up (no gradients). Uses the
/// current libtorch thread count: call `tch::set_num_threads(1)` first for a per-core figure.
pub fn encoder_throughput(cfg: &EncoderConfig, batch: usize, min_seconds: f64) -> Result<f64> {
    let c = ImitationConfig { encoder: cfg.clone(), ..ImitationConfig::default() };
    c.validate()?;
    if batch == 0 {
        return Err(Error::invalid("batch", "must be at least 1"));
    }
    let vs = nn::VarStore::new(Device::Cpu);
    let enc = Encoder::new(&(vs.root() / "encoder"), cfg);
    let x = Tensor::f_rand(
        [batch as i64, CHANNELS as i64, ROWS as i64, COLS as i64],
        (Kind::Float, Device::Cpu),
    )?;
    tch::no_grad(|| {
        for _ in 0..3 {
            let _ = enc.forward(&x);
        }
        let t0 = Instant::now();
        let mut states = 0usize;
        while t0.elapsed().as_secs_f64() < min_seconds || states == 0 {
            let _ = enc.forward(&x);
            states += batch;
        }
        Ok(states as f64 / t0.elapsed().as_secs_f64())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;
    use std::sync::OnceLock;

    use pmp_common::action::ActionConfig;
    use pmp_common::grid::{CELLS, PAST, pom, pom_neighbour};
    use pmp_common::labels::LabelConfig;
    use pmp_common::ngsim::{self, ParseOptions};
    use pmp_common::predict::{ConstantVelocity, PredictionCache};

    /// One libtorch thread for the calling test thread (libtorch's OpenMP thread count is per
    /// thread): the tests run side by side on few cores, and oversubscribed OpenMP threads
    /// slow libtorch down many times.
    fn one_thread() {
        tch::set_num_threads(1);
    }

    /// The real US-101 excerpt with constant-velocity predictions, loaded once.
    fn excerpt() -> Arc<Scenario> {
        one_thread();
        static SC: OnceLock<Arc<Scenario>> = OnceLock::new();
        Arc::clone(SC.get_or_init(|| {
            let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
            let (ds, _) =
                ngsim::load_one(&[path], &ParseOptions::default()).expect("the excerpt loads");
            let preds =
                PredictionCache::build(&ds, &ConstantVelocity::default()).expect("predictions");
            Arc::new(
                Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())
                    .expect("scenario"),
            )
        }))
    }

    /// A learnable synthetic task: the lateral class `l` is a vehicle in the left lane at row
    /// `l` over the whole past, the longitudinal class `g` one in the right lane at row `8 + g`
    /// (its predicted future too), with random clutter in the ego lane behind; 60 % of the
    /// samples are "same lane & cruise". A share `noise` of the samples gets a random label
    /// instead (target and rule alike), which no network can predict.
    fn synthetic(n: usize, noise: f64, seed: u64) -> SampleSet {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut set = SampleSet::new(GridMode::PMP, LabelSource::Rule);
        let mut grid = ContextGrid::new();
        for i in 0..n {
            let (l, g) = if rng.random_bool(0.6) {
                (2, 1)
            } else {
                (rng.random_range(0..LATERAL_CLASSES), rng.random_range(0..LONGITUDINAL_CLASSES))
            };
            grid.clear();
            let v = grid.values_mut();
            for ch in 0..PAST {
                v[ContextGrid::index(ch, l, 0)] = 1.0;
                v[ContextGrid::index(ch, 8 + g, 2)] = 1.0;
                if rng.random_bool(0.3) {
                    v[ContextGrid::index(ch, rng.random_range(8..ROWS), 1)] = 1.0;
                }
            }
            for tau in 1..=30 {
                let ch = PAST + tau - 1;
                v[ContextGrid::index(ch, 8 + g, 2)] = pom(tau);
                v[ContextGrid::index(ch, 8 + g, 1)] = pom_neighbour(tau);
            }
            let label = if rng.random_bool(noise) {
                Action::new(
                    Lateral::ALL[rng.random_range(0..LATERAL_CLASSES)],
                    Longitudinal::ALL[rng.random_range(0..LONGITUDINAL_CLASSES)],
                )
            } else {
                Action::new(Lateral::ALL[l], Longitudinal::ALL[g])
            };
            // 40 samples per vehicle.
            set.push(&grid, label, label, 0, (i / 40) as u32, i as u32).expect("valid grid");
        }
        set
    }

    /// The config with its geometry compared to 1e-9 (serde_json may read the last bit back
    /// differently).
    fn same_config(c: &ImitationConfig) -> ImitationConfig {
        assert!(same_geometry(&c.grid, &GridGeometry::default()), "{:?}", c.grid);
        ImitationConfig { grid: GridGeometry::default(), ..c.clone() }
    }

    fn quick(epochs: usize) -> ImitationConfig {
        ImitationConfig { epochs, batch_size: 32, lr: 3e-3, seed: 11, ..ImitationConfig::default() }
    }

    #[test]
    fn learns_a_synthetic_task_far_above_the_majority_baseline() {
        one_thread();
        let all = synthetic(1600, 0.0, 1);
        let (tr, va) = all.split_by_vehicle(0.25, 2).unwrap();
        let cfg = ImitationConfig { prune_correct: false, cruise_keep_every: 1, ..quick(3) };
        let mut batches = 0;
        let (model, r) = train(&cfg, &tr, &va, &mut |p| {
            if matches!(p, TrainProgress::Batch { .. }) {
                batches += 1;
            }
        })
        .unwrap();
        assert_eq!(batches, 3 * tr.len().div_ceil(32));
        assert!(r.epochs[2].train_loss < 0.5 * r.epochs[0].train_loss, "{:?}", r.epochs);
        assert!(
            r.epochs[2].val_loss < 0.5 * r.prior_val_loss,
            "{} vs {}",
            r.epochs[2].val_loss,
            r.prior_val_loss
        );
        for h in [&r.lateral, &r.longitudinal] {
            assert!(h.accuracy > 0.95 && h.majority_accuracy < 0.75, "{h:?}");
            assert!(h.balanced_accuracy > 0.9, "{h:?}");
            assert_eq!(h.confusion.iter().flatten().sum::<u64>(), va.len() as u64);
        }
        assert_eq!(r.lateral.majority_class, "same lane");
        assert_eq!(r.longitudinal.majority_class, "cruise");
        // The argmax of `predict` is `act`, and both match the targets on this easy task.
        let mut grid = ContextGrid::new();
        let mut right = 0;
        for s in va.samples() {
            s.grid.decode(&mut grid).unwrap();
            right += usize::from(model.act(&grid) == s.target);
        }
        assert!((right as f64 / va.len() as f64 - r.joint_accuracy).abs() < 1e-9);
        let table = confusion_table(&r);
        assert!(
            table.contains("lateral: ")
                && table.contains("hard right")
                && table.contains("precision"),
            "{table}"
        );
    }

    #[test]
    fn cruise_sampler_keeps_one_in_five_cruise_samples_across_epochs() {
        let set = synthetic(400, 0.0, 3);
        let cruise = set.cruise_count();
        assert!(cruise > 150 && cruise < 400 - 80, "{cruise}");
        let order: Vec<usize> = (0..set.len()).collect();
        let mut sampler = CruiseSampler::new(5);
        let first = sampler.select(&set, &order);
        let second = sampler.select(&set, &order);
        for used in [&first, &second] {
            let non_cruise = used.iter().filter(|&&i| !set.samples()[i].is_cruise()).count();
            assert_eq!(non_cruise, set.len() - cruise, "every non-cruise sample is used");
        }
        let c1 = first.iter().filter(|&&i| set.samples()[i].is_cruise()).count();
        let c2 = second.iter().filter(|&&i| set.samples()[i].is_cruise()).count();
        // Cruise samples number 0, 5, 10, … of the stream that runs on across epochs.
        assert_eq!(c1, cruise.div_ceil(5));
        assert_eq!(c1 + c2, (2 * cruise).div_ceil(5));
        // The first cruise sample met is used, the next four are not.
        let cruise_idx: Vec<usize> =
            order.iter().copied().filter(|&i| set.samples()[i].is_cruise()).collect();
        assert!(
            first.contains(&cruise_idx[0]) && !cruise_idx[1..5].iter().any(|i| first.contains(i))
        );
        assert!(first.contains(&cruise_idx[5]));
        assert_eq!(CruiseSampler::new(1).select(&set, &order), order, "1 keeps everything");
        assert_eq!(drop_correct(&[4, 7, 9], &[true, false, true]), vec![7]);
    }

    #[test]
    fn pruning_drops_what_epoch_one_predicts_right_and_thins_cruise() {
        one_thread();
        let all = synthetic(1200, 0.25, 5);
        let (tr, va) = all.split_by_vehicle(0.25, 6).unwrap();
        let cfg = quick(3);
        let (_, r) = train(&cfg, &tr, &va, &mut |_| {}).unwrap();
        let p = r.pruning.clone().expect("pruned after epoch 1");
        assert_eq!(p.before, tr.len());
        assert_eq!(p.removed + p.after, p.before);
        assert!(p.removed > tr.len() / 2, "epoch 1 learns the easy samples: {p:?}");
        assert!(p.cruise_after > 0 && p.after < tr.len(), "{p:?}");
        assert_eq!(r.epochs[0].samples, tr.len());
        let (e2, e3) = (&r.epochs[1], &r.epochs[2]);
        assert_eq!(e2.samples, p.after - p.cruise_after + e2.cruise_samples);
        assert_eq!(e3.samples, p.after - p.cruise_after + e3.cruise_samples);
        assert_eq!(e2.cruise_samples + e3.cruise_samples, (2 * p.cruise_after).div_ceil(5));

        // The removed samples are exactly those the epoch-1 weights get right: the same seed
        // trains the same first epoch.
        let (m1, r1) = train(&quick(1), &tr, &va, &mut |_| {}).unwrap();
        assert!(r1.pruning.is_none());
        let idx: Vec<usize> = (0..tr.len()).collect();
        let ev = evaluate(m1.net(), &tr, &idx, Device::Cpu).unwrap();
        assert_eq!(ev.correct.iter().filter(|c| **c).count(), p.removed);
        let secs = |e: &EpochStats| EpochStats { seconds: 0.0, ..e.clone() };
        assert_eq!(secs(&r1.epochs[0]), secs(&r.epochs[0]), "the first epochs agree");
    }

    #[test]
    fn split_by_vehicle_holds_out_whole_vehicles() {
        let sc = excerpt();
        let spec = SampleSpec { stride: 50, ..SampleSpec::default() };
        let tracks: Vec<u32> = (0..sc.ds.tracks.len() as u32).collect();
        let all = SampleSet::from_scenario(&sc, &tracks, &spec).unwrap();
        let vehicles = all.vehicles();
        assert!(vehicles.len() > 250, "{}", vehicles.len());
        let (tr, va) = all.split_by_vehicle(0.25, 3).unwrap();
        let (tv, vv) = (tr.vehicles(), va.vehicles());
        assert!(tv.is_disjoint(&vv));
        assert_eq!(tv.union(&vv).count(), vehicles.len());
        assert_eq!(vv.len(), (vehicles.len() as f64 * 0.25).round() as usize);
        assert_eq!(tr.len() + va.len(), all.len());
        let (_, again) = all.split_by_vehicle(0.25, 3).unwrap();
        assert_eq!(again.vehicles(), vv, "the same seed gives the same split");
        let (_, other) = all.split_by_vehicle(0.25, 4).unwrap();
        assert_ne!(other.vehicles(), vv);
        assert!(all.split_by_vehicle(1.0, 0).is_err());
        // Training refuses sets that share a vehicle.
        let e = train(&quick(1), &all, &va, &mut |_| {}).unwrap_err().to_string();
        assert!(e.contains("in both the training and the validation set"), "{e}");
        // The same vehicle ids in another window are other vehicles.
        let mut elsewhere = va.clone();
        elsewhere.windows[0].data.fingerprint = "0".repeat(16);
        let small =
            ImitationConfig { max_samples: Some(200), max_val_samples: Some(100), ..quick(1) };
        train(&small, &all, &elsewhere, &mut |_| {}).unwrap();
        // Samples carry their rows: rule decisions and (for a human set) human targets.
        let human = SampleSpec { source: LabelSource::Human, ..spec };
        let h = SampleSet::from_scenario(&sc, &tracks[..20], &human).unwrap();
        assert!(!h.is_empty());
        for s in h.samples() {
            let row = s.row as usize;
            assert_eq!(s.target, sc.labels.human[row]);
            assert_eq!(s.rule, sc.labels.rule[row]);
            assert_eq!(sc.ds.tracks[sc.ds.track_of_row[row] as usize].vehicle, s.vehicle);
        }
        assert_eq!(h.windows()[0].samples, h.len());
        assert_eq!(h.windows()[0].predictor, sc.preds.model_id());
    }

    #[test]
    fn short_training_on_the_excerpt_lowers_the_loss_and_keeps_the_majority_baseline() {
        let sc = excerpt();
        let cfg = ImitationConfig {
            epochs: 2,
            sample_stride: 10,
            max_samples: Some(4000),
            max_val_samples: Some(2000),
            batch_size: 64,
            lr: 3e-3,
            seed: 0,
            // Plain training: the paper's pruning trades accuracy for the rare classes.
            prune_correct: false,
            cruise_keep_every: 1,
            ..ImitationConfig::default()
        };
        let (tr, va) = prepare(&cfg, &[&sc]).unwrap();
        let (_, r) = train(&cfg, &tr, &va, &mut |_| {}).unwrap();
        assert_eq!((r.train_samples, r.val_samples), (4000, 2000));
        assert!(
            r.val_vehicles > 40 && r.train_vehicles > 180,
            "{} / {}",
            r.val_vehicles,
            r.train_vehicles
        );
        assert!(r.epochs[1].train_loss < r.epochs[0].train_loss, "{:?}", r.epochs);
        // On vehicles it never saw, it beats predicting the class shares.
        let best = r.epochs.iter().map(|e| e.val_loss).fold(f64::INFINITY, f64::min);
        assert!(best < r.prior_val_loss, "{best} vs {}", r.prior_val_loss);
        assert!(
            r.lateral.accuracy >= r.lateral.majority_accuracy
                || r.longitudinal.accuracy >= r.longitudinal.majority_accuracy,
            "{}",
            confusion_table(&r)
        );
        assert!(r.lateral.majority_accuracy > 0.8 && r.longitudinal.majority_accuracy > 0.7);
    }

    #[test]
    fn trains_in_every_grid_mode_from_one_config_field() {
        let sc = excerpt();
        for mode in GridMode::ALL {
            let cfg = ImitationConfig {
                grid_mode: mode,
                epochs: 2,
                sample_stride: 25,
                max_samples: Some(1200),
                max_val_samples: Some(600),
                batch_size: 64,
                ..ImitationConfig::default()
            };
            let (tr, va) = prepare(&cfg, &[&sc]).unwrap();
            assert_eq!(tr.mode(), mode);
            let mut grid = ContextGrid::new();
            let (mut past, mut future) = (0usize, 0usize);
            for s in tr.samples() {
                s.grid.decode(&mut grid).unwrap();
                let v = grid.values();
                let nz = |r: std::ops::Range<usize>| v[r].iter().filter(|x| **x != 0.0).count();
                past += nz(0..(PAST - 1) * CELLS);
                future += nz(PAST * CELLS..LEN);
            }
            match mode {
                GridMode::P => assert_eq!((past, future), (0, 0)),
                GridMode::PP => assert!(past > 0 && future == 0),
                GridMode::PMP => assert!(past > 0 && future > 0),
            }
            let (model, r) = train(&cfg, &tr, &va, &mut |_| {}).unwrap();
            assert_eq!(model.config().grid_mode, mode);
            assert_eq!(r.epochs.len(), 2);
            assert!(r.epochs.iter().all(|e| e.train_loss.is_finite() && e.val_loss.is_finite()));
            assert!(r.pruning.as_ref().is_some_and(|p| p.removed > 0), "{:?}", r.pruning);
            let other =
                GridMode::ALL[(GridMode::ALL.iter().position(|m| *m == mode).unwrap() + 1) % 3];
            let wrong = ImitationConfig { grid_mode: other, ..cfg.clone() };
            let e = train(&wrong, &tr, &va, &mut |_| {}).unwrap_err().to_string();
            assert!(e.contains(&format!("holds {mode} grids")), "{e}");
        }
    }

    #[test]
    fn save_and_load_give_identical_outputs_and_the_ddqn_can_take_the_encoder() {
        one_thread();
        let all = synthetic(400, 0.1, 8);
        let (tr, va) = all.split_by_vehicle(0.25, 1).unwrap();
        let cfg = ImitationConfig { head_hidden: 16, ..quick(2) };
        let (model, report) = train(&cfg, &tr, &va, &mut |_| {}).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = model.save(&dir.path().join("imitation"), &report).unwrap();
        let back = ImitationModel::load(&path).unwrap();
        assert_eq!(same_config(back.config()), same_config(model.config()));
        assert_eq!(back.epochs(), 2);
        let x = va.batch_tensor(&(0..va.len()).collect::<Vec<_>>()).unwrap();
        let (a, b) = model.predict(&x).unwrap();
        let (a2, b2) = back.predict(&x).unwrap();
        assert!(a.allclose(&a2, 0.0, 0.0, false) && b.allclose(&b2, 0.0, 0.0, false));
        assert_eq!(a.size(), vec![va.len() as i64, 5]);
        assert_eq!(b.size(), vec![va.len() as i64, 4]);
        let one = back.predict(&x.get(0)).unwrap();
        assert_eq!(one.0.size(), vec![1, 5]);
        assert!(back.predict(&Tensor::zeros([2, 60, 13], (Kind::Float, Device::Cpu))).is_err());

        let manifest = checkpoint::load_manifest(&path).unwrap();
        assert_eq!(manifest.kind, ModelKind::Imitation);
        let names: Vec<&str> = manifest.tensors.iter().map(|t| t.name.as_str()).collect();
        for n in [
            "encoder.conv1.weight",
            "encoder.conv2.bias",
            "encoder.fc.weight",
            "lateral.fc2.bias",
            "longitudinal.fc1.weight",
        ] {
            assert!(names.contains(&n), "{n} in {names:?}");
        }
        assert_eq!(manifest.config["grid_mode"], "pmp");
        assert_eq!(
            manifest.metrics["lateral_accuracy"],
            serde_json::json!(report.lateral.accuracy)
        );
        let (cfg_back, _) = checkpoint_config(&path).unwrap();
        assert_eq!(cfg_back.encoder, cfg.encoder);
        let saved = ImitationModel::load_report(&path).unwrap();
        assert_eq!(saved.lateral.confusion, report.lateral.confusion);
        assert_eq!(saved.epochs.len(), report.epochs.len());

        // What the DDQN does: an encoder alone under `encoder`, loaded partially.
        let mut vs = nn::VarStore::new(Device::Cpu);
        let enc = Encoder::new(&(vs.root() / "encoder"), &cfg_back.encoder);
        checkpoint::load_partial(&path, ModelKind::Imitation, &mut vs).unwrap();
        let z = tch::no_grad(|| enc.forward(&x));
        let z0 = tch::no_grad(|| model.net().encoder.forward(&x));
        assert!(z.allclose(&z0, 0.0, 0.0, false));
        // A checkpoint of another kind is refused.
        let e = checkpoint_config(dir.path()).unwrap_err().to_string();
        assert!(e.contains("not a checkpoint directory"), "{e}");
    }

    #[test]
    fn the_policy_plays_the_network_on_the_environments_observation() {
        let sc = excerpt();
        let model = Arc::new(
            ImitationModel::new(&ImitationConfig { seed: 4, ..ImitationConfig::default() })
                .unwrap(),
        );
        let mut policy = ImitationPolicy::new(Arc::clone(&model));
        assert_eq!(policy.name(), "imitation-pmp");
        policy.check_env(&EnvConfig::default()).unwrap();
        let e =
            policy.check_env(&EnvConfig { mode: GridMode::P, ..EnvConfig::default() }).unwrap_err();
        assert!(e.to_string().contains("the model was trained on pmp grids"), "{e}");
        let ep = sc.episodes()[0];
        let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
        let mut obs = ContextGrid::new();
        env.reset(ep, &mut obs).unwrap();
        for _ in 0..5 {
            let a = policy.act(&env);
            assert_eq!(a, model.act(&obs));
            assert_eq!(model.act_batch(&[obs.clone(), obs.clone()]).unwrap(), vec![a, a]);
            if env.step(a, &mut obs).unwrap().done {
                break;
            }
        }
    }

    #[test]
    fn config_round_trips_and_rejects_bad_values() {
        let cfg = ImitationConfig {
            grid_mode: GridMode::PP,
            label_source: LabelSource::Human,
            max_samples: Some(9),
            ..ImitationConfig::default()
        };
        let json = serde_json::to_string(&cfg).unwrap();
        assert!(
            json.contains("\"grid_mode\":\"pp\"") && json.contains("\"label_source\":\"human\""),
            "{json}"
        );
        assert_eq!(
            same_config(&serde_json::from_str::<ImitationConfig>(&json).unwrap()),
            same_config(&cfg)
        );
        let partial: ImitationConfig = serde_json::from_str(r#"{"epochs": 3}"#).unwrap();
        assert_eq!(partial, ImitationConfig { epochs: 3, ..ImitationConfig::default() });
        assert!(serde_json::from_str::<ImitationConfig>(r#"{"epoch": 3}"#).is_err());
        ImitationConfig::default().validate().unwrap();
        for bad in [
            ImitationConfig { epochs: 0, ..ImitationConfig::default() },
            ImitationConfig { lr: 0.0, ..ImitationConfig::default() },
            ImitationConfig { val_fraction: 1.0, ..ImitationConfig::default() },
            ImitationConfig { cruise_keep_every: 0, ..ImitationConfig::default() },
            ImitationConfig { max_samples: Some(0), ..ImitationConfig::default() },
            ImitationConfig {
                encoder: EncoderConfig { conv1_time: (40, 10), ..EncoderConfig::default() },
                ..ImitationConfig::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        assert_eq!("Human".parse::<LabelSource>().unwrap(), LabelSource::Human);
        assert!("expert".parse::<LabelSource>().is_err());
    }

    /// `cargo test -p pmp-learner --release --lib imitation::tests::encoder_throughput_on_one_core -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn encoder_throughput_on_one_core() {
        tch::set_num_threads(1);
        let cfg = EncoderConfig::default();
        for batch in [1usize, 64, 256] {
            let r = encoder_throughput(&cfg, batch, 1.0).unwrap();
            println!("encoder {cfg:?}: batch {batch:>3}: {r:>8.0} states/s on one core");
        }
    }

    /// A longer run on the whole excerpt, printing the report:
    /// `cargo test -p pmp-learner --release --lib imitation::tests::report_on_the_excerpt -- --ignored --nocapture`
    /// (environment: `EPOCHS`, `STRIDE`, `MAX`, `SEED`, `MODE`, `NOPRUNE=1`, `THREADS`).
    #[test]
    #[ignore]
    fn report_on_the_excerpt() {
        let var = |k: &str| std::env::var(k).ok();
        tch::set_num_threads(var("THREADS").and_then(|s| s.parse().ok()).unwrap_or(1));
        let sc = excerpt();
        let prune = var("NOPRUNE").is_none();
        let cfg = ImitationConfig {
            epochs: var("EPOCHS").and_then(|s| s.parse().ok()).unwrap_or(6),
            sample_stride: var("STRIDE").and_then(|s| s.parse().ok()).unwrap_or(5),
            max_samples: var("MAX").and_then(|s| s.parse().ok()),
            seed: var("SEED").and_then(|s| s.parse().ok()).unwrap_or(0),
            grid_mode: var("MODE").and_then(|s| s.parse().ok()).unwrap_or(GridMode::PMP),
            prune_correct: prune,
            cruise_keep_every: if prune { 5 } else { 1 },
            ..ImitationConfig::default()
        };
        let (tr, va) = prepare(&cfg, &[&sc]).unwrap();
        let (_, r) = train(&cfg, &tr, &va, &mut |p| {
            if let TrainProgress::Epoch(e) = p {
                println!("{e:?}");
            }
        })
        .unwrap();
        println!("{}", confusion_table(&r));
    }
}
