//! The Memory Neuron Network (MNN) trajectory predictor of the paper.
//!
//! # The model
//!
//! Sastry, Santharam and Unnikrishnan (1994): every neuron of the network has a *memory
//! neuron*, `m(t) = α m(t−1) + (1 − α) x(t−1)`, with its own learnable `α ∈ (0, 1)` (stored as
//! a free parameter `a`, `α = sigmoid(a)`). A layer's net input sums the weighted outputs *and*
//! the weighted memories of the layer below, so a hidden layer is `h = tanh(W x + V m_x + b)`,
//! where `m_x` are the memories of its inputs. The output layer is linear and, as in the
//! original network (which has no layer above it to read the output memories), each output
//! neuron also reads its own memory: `y = W_o h + V_o m_h + β ⊙ m_y + b_o`.
//!
//! The network sees one frame per time step. Its input is a vehicle's position increment
//! `(Δx, Δy)` of that frame (metres per frame, normalised by the mean and standard deviation of
//! the training increments, stored with the model), and its output is the next increment. The
//! memories are warmed up over [`MnnConfig::history`] observed increments; then the rollout feeds
//! every prediction back as the next input, and positions follow the paper's equations
//! "increment1/2": `x̄_{t+1} = x_t + Δx̄_t`, `x̄_{t+k+1} = x̄_{t+k} + Δx̄_{t+k}`, for the
//! [`HORIZON`] (30) frames of 3 s.
//!
//! Memories start in steady state: at the first step a memory equals the current value of its
//! neuron (so a constant input gives a constant memory), and the output memories start at the
//! first input increment (the next increment is, to first order, the current one).
//!
//! # Training
//!
//! The loss is the displacement RMSE in metres, `sqrt(mean(|p̄_τ − p_τ|²))`, over the first
//! [`MnnConfig::loss_horizon`] frames of the rollout, back-propagated through time over the
//! warm-up and the rollout (libtorch autograd) and minimised with Adam. Start points
//! (vehicle, frame) are drawn uniformly from the training vehicles' rows that have the full
//! loss horizon recorded after them, at most [`MnnConfig::max_samples`] of them. Vehicles, not
//! rows, are split into training and validation ([`split_by_vehicle`]): neighbouring rows of
//! one vehicle are nearly the same sample, so a split by rows would validate on training data.
//!
//! Weights are initialised from the configuration's seed with this module's own generator
//! (not libtorch's global one), so a training run is reproducible and independent of other
//! threads using libtorch. By default ([`MnnConfig::cv_init`]) two hidden neurons start as
//! near-linear copies of the input memories and the output reads them, so the untrained
//! network is a smoothed constant-velocity predictor; the network stays a plain MNN, only its
//! starting point is chosen.
//!
//! Choices, tuned on held-out vehicles of the US-101 excerpt: 20 frames of history (2 s; 10
//! was slightly worse), a 2 s loss horizon (a 3 s loss lets the large late errors dominate and
//! was worse at every horizon), Adam with a cosine learning-rate decay from 0.01 to 1e-4 and
//! gradient-norm clipping at 1 (the rollout feeds its outputs back, so a large step can
//! destabilise it for a while), batches of 512. More neurons (64) or a second hidden layer
//! did not help. What does help is more gradient steps.
//!
//! # Results
//!
//! RMSE in metres on the 58 held-out vehicles (seed 7) of `us101-0750-0805-subset.csv.gz`,
//! against [`ConstantVelocity::default`] on the same rows:
//!
//! | training                               | 1 s   | 2 s   | 3 s   |
//! |----------------------------------------|-------|-------|-------|
//! | constant velocity (5 frames)           | 0.841 | 2.044 | 3.637 |
//! | MNN, default config (40 epochs × 100k) | 0.694 | 1.753 | 3.174 |
//! | MNN, 80 epochs × 100k                  | 0.673 | 1.701 | 3.091 |
//! | MNN, the unit test (20 epochs × 40k)   | 0.744 | 1.844 | 3.329 |
//!
//! # History at a track start
//!
//! A row with fewer than `history` recorded increments before it (near its track's first
//! frame) is padded by repeating its earliest recorded increment; a track's very first row,
//! which has no increment at all, uses its recorded speed straight ahead, `(0, v_Vel · Δt)`,
//! exactly as [`ConstantVelocity`] does. Training samples are padded the same way, so the
//! network has seen such rows.
//!
//! # Inference
//!
//! [`MnnPredictor`] implements [`Predictor`] for [`PredictionCache`] builds. A libtorch tensor
//! is `Send` but not `Sync`, so the predictor keeps the weights as plain `f32` vectors and
//! builds its (few, small) tensors in every call: concurrent calls from the cache's rayon
//! threads then run in parallel without a lock. Each call runs without autograd, 4096 rows per
//! forward pass.
//!
//! [`PredictionCache`]: pmp_common::predict::PredictionCache

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tch::nn::{self, OptimizerConfig, VarStore};
use tch::{Device, Kind, Tensor};

use pmp_common::ngsim::Dataset;
use pmp_common::predict::{BATCH_ROWS, ConstantVelocity, HORIZON, Predictor, check_batch};
use pmp_common::units::DT;

use crate::checkpoint::{self, DataFingerprint, Manifest, ModelKind};
use crate::{Error, Result};

/// Horizons of the reported RMSE, frames: 1, 2 and 3 s at 10 Hz.
pub const EVAL_HORIZONS: [usize; 3] = [10, 20, 30];

/// Name of the training report written beside a saved model's weights.
pub const REPORT_FILE: &str = "report.json";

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

/// Per-axis statistics of the training increments (metres per frame): the network sees
/// `(Δ − mean) / std` and its outputs are mapped back by `Δ = y · std + mean`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// Mean `(Δx, Δy)`, metres per frame.
    pub mean: [f32; 2],
    /// Standard deviation `(Δx, Δy)`, metres per frame (positive).
    pub std: [f32; 2],
}

impl Normalisation {
    /// Statistics of every increment of the `tracks` (indices into `ds.tracks`) of each
    /// dataset. The standard deviation is floored at 1 mm per frame.
    pub fn of(sets: &[(&Dataset, &[u32])]) -> Result<Normalisation> {
        let (mut n, mut sum, mut sq) = (0u64, [0.0f64; 2], [0.0f64; 2]);
        for (ds, tracks) in sets {
            for &t in *tracks {
                let tr = track(ds, t)?;
                let rows = tr.rows();
                for r in rows.start + 1..rows.end {
                    let d = [
                        f64::from(ds.x[r]) - f64::from(ds.x[r - 1]),
                        f64::from(ds.y[r]) - f64::from(ds.y[r - 1]),
                    ];
                    for a in 0..2 {
                        sum[a] += d[a];
                        sq[a] += d[a] * d[a];
                    }
                    n += 1;
                }
            }
        }
        if n < 2 {
            return Err(Error::invalid(
                "mnn training data",
                format!("{n} position increments; at least 2 are needed"),
            ));
        }
        let nf = n as f64;
        let mean = [sum[0] / nf, sum[1] / nf];
        let std = [0, 1].map(|a| ((sq[a] / nf - mean[a] * mean[a]).max(0.0)).sqrt().max(1e-3));
        Normalisation { mean: mean.map(|m| m as f32), std: std.map(|s| s as f32) }.checked()
    }

    fn checked(self) -> Result<Normalisation> {
        let ok = self.mean.iter().all(|m| m.is_finite())
            && self.std.iter().all(|s| s.is_finite() && *s > 0.0);
        if ok {
            Ok(self)
        } else {
            Err(Error::invalid(
                "mnn normalisation",
                format!("mean {:?}, std {:?}: must be finite with std > 0", self.mean, self.std),
            ))
        }
    }
}

/// The track of index `t`, or an error naming it.
fn track(ds: &Dataset, t: u32) -> Result<&pmp_common::ngsim::Track> {
    ds.tracks.get(t as usize).ok_or_else(|| {
        Error::invalid(
            "track index",
            format!("{t} is outside dataset `{}` ({} tracks)", ds.name, ds.tracks.len()),
        )
    })
}

/// Writes the `history` normalised increments ending at row `r` to `dst` (`history × 2`,
/// oldest first), padded at a track start as the module documentation says.
fn fill_history(ds: &Dataset, r: usize, history: usize, norm: &Normalisation, dst: &mut [f32]) {
    let tr = &ds.tracks[ds.track_of_row[r] as usize];
    let first = tr.offset as usize;
    let inc = |k: usize| -> [f64; 2] {
        if k <= first {
            [0.0, f64::from(ds.speed[first]) * DT]
        } else {
            [
                f64::from(ds.x[k]) - f64::from(ds.x[k - 1]),
                f64::from(ds.y[k]) - f64::from(ds.y[k - 1]),
            ]
        }
    };
    // Increment k is the step from row k − 1 to row k; the earliest recorded one is first + 1
    // (or, for a track's first row, the speed-based stand-in of `inc(first)`).
    let earliest = (first + 1).min(r);
    for i in 0..history {
        let k = (r + 1 + i).saturating_sub(history).max(earliest);
        let d = inc(k);
        for a in 0..2 {
            dst[2 * i + a] = ((d[a] - f64::from(norm.mean[a])) / f64::from(norm.std[a])) as f32;
        }
    }
}

/// Writes the recorded offsets of rows `r + 1 ..= r + len` relative to row `r` to `dst`
/// (`len × 2`). The caller guarantees the rows exist in the same track.
fn fill_target(ds: &Dataset, r: usize, len: usize, dst: &mut [f32]) {
    for k in 0..len {
        dst[2 * k] = (f64::from(ds.x[r + 1 + k]) - f64::from(ds.x[r])) as f32;
        dst[2 * k + 1] = (f64::from(ds.y[r + 1 + k]) - f64::from(ds.y[r])) as f32;
    }
}

/// One layer of neurons with memories: weights from the outputs (`w`) and from the memories
/// (`v`) of the layer below, bias, and the free parameters of its own memories.
struct Layer {
    w: Tensor,
    v: Tensor,
    b: Tensor,
    alpha_logit: Tensor,
}

/// The MNN's tensors (variables of a store in training, plain tensors in inference).
struct Net {
    /// Free parameters of the two input memories.
    in_alpha_logit: Tensor,
    hidden: Vec<Layer>,
    out: Layer,
    /// Weight of each output neuron's own memory.
    out_beta: Tensor,
    /// `[2]` tensors of the normalisation.
    mean: Tensor,
    std: Tensor,
}

/// Names and shapes of every parameter of a network of `cfg`, in store order.
fn param_shapes(cfg: &MnnConfig) -> Vec<(String, Vec<i64>)> {
    let h = cfg.hidden as i64;
    let mut v = vec![("input.alpha_logit".to_string(), vec![2])];
    for l in 0..cfg.hidden_layers {
        let below = if l == 0 { 2 } else { h };
        v.push((format!("hidden{l}.w"), vec![below, h]));
        v.push((format!("hidden{l}.v"), vec![below, h]));
        v.push((format!("hidden{l}.b"), vec![h]));
        v.push((format!("hidden{l}.alpha_logit"), vec![h]));
    }
    v.push(("output.w".into(), vec![h, 2]));
    v.push(("output.v".into(), vec![h, 2]));
    v.push(("output.b".into(), vec![2]));
    v.push(("output.alpha_logit".into(), vec![2]));
    v.push(("output.beta".into(), vec![2]));
    v
}

/// Slope of the two hidden neurons that start as copies of the input memories (small, so
/// that `tanh` is nearly linear over normalised inputs).
const COPY_SLOPE: f32 = 0.05;

/// Initial values of every parameter of `cfg` (names and shapes of [`param_shapes`]), drawn
/// from `rng`: weights uniform in `±1/sqrt(fan in)` (outputs and memories of the layer below
/// count), biases and `β` zero, input memories `α = 0.8` and hidden and output memories
/// spread over `0.5 ..= 0.95`, so that the neurons start with different time constants.
///
/// With [`MnnConfig::cv_init`], hidden neurons 0 and 1 of every layer start as near-linear
/// copies of the memories of `Δx` and `Δy` and the output reads them (its other weights are
/// scaled by 0.1): the untrained network predicts a smoothed constant velocity, and training
/// starts from a sensible rollout rather than from one that drifts away within a few frames.
fn initial_values(cfg: &MnnConfig, rng: &mut StdRng) -> Vec<(String, Vec<i64>, Vec<f32>)> {
    let logit = |a: f64| (a / (1.0 - a)).ln() as f32;
    let h = cfg.hidden;
    let copies = if cfg.cv_init { h.min(2) } else { 0 };
    param_shapes(cfg)
        .into_iter()
        .map(|(name, shape)| {
            let n = shape.iter().product::<i64>().max(0) as usize;
            let mut v: Vec<f32> = if name == "input.alpha_logit" {
                vec![logit(0.8); n]
            } else if name.ends_with("alpha_logit") {
                (0..n)
                    .map(|i| {
                        logit(if n == 1 { 0.8 } else { 0.5 + 0.45 * i as f64 / (n - 1) as f64 })
                    })
                    .collect()
            } else if name.ends_with(".w") || name.ends_with(".v") {
                let bound = 1.0 / ((2 * shape[0]) as f64).sqrt();
                (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect()
            } else {
                vec![0.0; n]
            };
            let rows = shape[0] as usize;
            if copies > 0
                && name.starts_with("hidden")
                && (name.ends_with(".w") || name.ends_with(".v"))
            {
                let first_layer = name.starts_with("hidden0.");
                for a in 0..copies {
                    for i in 0..rows {
                        // Layer 0 copies the input memory (`v`); deeper layers pass the copy on (`w`).
                        let on = i == a && (first_layer == name.ends_with(".v"));
                        v[i * h + a] = if !on {
                            0.0
                        } else if first_layer {
                            COPY_SLOPE
                        } else {
                            1.0
                        };
                    }
                }
            }
            if copies > 0 && (name == "output.w" || name == "output.v") {
                for (i, row) in v.chunks_exact_mut(2).enumerate() {
                    for (a, w) in row.iter_mut().enumerate() {
                        *w = if name == "output.w" && i < copies {
                            if i == a { 1.0 / COPY_SLOPE } else { 0.0 }
                        } else {
                            0.1 * *w
                        };
                    }
                }
            }
            (name, shape, v)
        })
        .collect()
}

impl Net {
    /// Builds the network from a lookup of its parameters by name.
    fn from_params(
        cfg: &MnnConfig,
        norm: &Normalisation,
        mut get: impl FnMut(&str) -> Tensor,
    ) -> Net {
        let mut layer = |p: &str| Layer {
            w: get(&format!("{p}.w")),
            v: get(&format!("{p}.v")),
            b: get(&format!("{p}.b")),
            alpha_logit: get(&format!("{p}.alpha_logit")),
        };
        let hidden = (0..cfg.hidden_layers).map(|l| layer(&format!("hidden{l}"))).collect();
        let out = layer("output");
        Net {
            in_alpha_logit: get("input.alpha_logit"),
            hidden,
            out,
            out_beta: get("output.beta"),
            mean: Tensor::from_slice(&norm.mean),
            std: Tensor::from_slice(&norm.std),
        }
    }

    /// Rolls the network over `hist` (`[B, history, 2]`, normalised increments) and then
    /// `steps` frames ahead, feeding predictions back; returns the predicted normalised
    /// increments `[B, steps, 2]` (the first predicts the increment after the last input).
    fn rollout(&self, hist: &Tensor, steps: usize) -> Tensor {
        let n_hist = hist.size()[1] as usize;
        let a_in = self.in_alpha_logit.sigmoid();
        let a_hidden: Vec<Tensor> = self.hidden.iter().map(|l| l.alpha_logit.sigmoid()).collect();
        let a_out = self.out.alpha_logit.sigmoid();
        // Per memory: (value of its neuron at t − 1, memory at t − 1).
        let mut mem_in: Option<(Tensor, Tensor)> = None;
        let mut mem_hidden: Vec<Option<(Tensor, Tensor)>> =
            self.hidden.iter().map(|_| None).collect();
        let mut mem_out: Option<(Tensor, Tensor)> = None;
        let inputs = hist.unbind(1);
        let Some(first) = inputs.first().map(Tensor::shallow_clone).filter(|_| steps > 0) else {
            return Tensor::zeros([hist.size()[0], 0, 2], (Kind::Float, hist.device()));
        };
        let mut x = first.shallow_clone();
        let mut outs = Vec::with_capacity(steps);
        for t in 0..n_hist + steps.saturating_sub(1) {
            let mut below_m = advance(&mut mem_in, &x, &a_in, &x);
            let mut below = x;
            for ((layer, alpha), mem) in self.hidden.iter().zip(&a_hidden).zip(&mut mem_hidden) {
                let h = layer.b.addmm(&below, &layer.w).addmm(&below_m, &layer.v).tanh();
                below_m = advance(mem, &h, alpha, &h);
                below = h;
            }
            let my = memory(&mut mem_out, &a_out, &first);
            let y = self
                .out
                .b
                .addmm(&below, &self.out.w)
                .addmm(&below_m, &self.out.v)
                .addcmul(&self.out_beta, &my);
            mem_out = Some((y.shallow_clone(), my));
            if t + 1 >= n_hist {
                outs.push(y.shallow_clone());
            }
            x = match inputs.get(t + 1) {
                Some(next) => next.shallow_clone(),
                None => y,
            };
        }
        Tensor::stack(&outs, 1)
    }

    /// Offsets in metres `[B, steps, 2]` relative to the last observed position.
    fn offsets(&self, hist: &Tensor, steps: usize) -> Tensor {
        let inc = self.rollout(hist, steps) * &self.std + &self.mean;
        inc.cumsum(1, Kind::Float)
    }
}

/// The memory at `t` of neurons whose slot holds (value, memory) at `t − 1`, with
/// coefficients `alpha`; `start` is the memory at the first step (empty slot).
fn memory(slot: &mut Option<(Tensor, Tensor)>, alpha: &Tensor, start: &Tensor) -> Tensor {
    match slot.take() {
        None => start.shallow_clone(),
        // α m(t−1) + (1 − α) x(t−1), one libtorch op.
        Some((prev, mem)) => prev.lerp_tensor(&mem, alpha),
    }
}

/// [`memory`], then records `value` as the neuron's value at `t`.
fn advance(
    slot: &mut Option<(Tensor, Tensor)>,
    value: &Tensor,
    alpha: &Tensor,
    start: &Tensor,
) -> Tensor {
    let m = memory(slot, alpha, start);
    *slot = Some((value.shallow_clone(), m.shallow_clone()));
    m
}

/// A trained (or freshly initialised) MNN: its variables, normalisation and configuration.
pub struct MnnModel {
    vs: VarStore,
    net: Net,
    cfg: MnnConfig,
    norm: Normalisation,
    /// Datasets it was trained on.
    data: Vec<DataFingerprint>,
    /// Epochs trained.
    step: u64,
}

impl std::fmt::Debug for MnnModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MnnModel")
            .field("cfg", &self.cfg)
            .field("norm", &self.norm)
            .field("step", &self.step)
            .finish_non_exhaustive()
    }
}

/// What a saved model's manifest stores as its configuration.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StoredConfig {
    mnn: MnnConfig,
    normalisation: Normalisation,
}

impl MnnModel {
    /// A new model of `cfg` with weights drawn from `cfg.seed` and normalisation `norm`.
    pub fn new(cfg: &MnnConfig, norm: Normalisation) -> Result<MnnModel> {
        cfg.validate()?;
        let norm = norm.checked()?;
        let vs = VarStore::new(Device::Cpu);
        let mut rng = StdRng::seed_from_u64(cfg.seed ^ 0x6d6e_6e5f_696e_6974);
        let root = vs.root();
        let mut vars = std::collections::HashMap::new();
        for (name, shape, values) in initial_values(cfg, &mut rng) {
            let init = Tensor::f_from_slice(&values)?.f_view(shape.as_slice())?;
            // Store names are `scope.leaf`; a variable's own name cannot hold a dot.
            let var = match name.rsplit_once('.') {
                Some((scope, leaf)) => (&root / scope).f_var_copy(leaf, &init)?,
                None => root.f_var_copy(&name, &init)?,
            };
            vars.insert(name, var);
        }
        let net = Net::from_params(cfg, &norm, |n| {
            vars.get(n)
                .map(Tensor::shallow_clone)
                .unwrap_or_else(|| Tensor::zeros([0], (Kind::Float, Device::Cpu)))
        });
        Ok(MnnModel { vs, net, cfg: cfg.clone(), norm, data: Vec::new(), step: 0 })
    }

    /// Its configuration.
    pub fn config(&self) -> &MnnConfig {
        &self.cfg
    }

    /// Its input normalisation.
    pub fn normalisation(&self) -> Normalisation {
        self.norm
    }

    /// Epochs it was trained for.
    pub fn epochs_trained(&self) -> u64 {
        self.step
    }

    /// Fingerprints of the datasets it was trained on.
    pub fn data(&self) -> &[DataFingerprint] {
        &self.data
    }

    /// Its variables (names sorted), as plain `f32` values with their shapes.
    fn params(&self) -> Result<Vec<(String, Vec<i64>, Vec<f32>)>> {
        let mut vars: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars.into_iter()
            .map(|(n, t)| {
                let t = t.detach().to_kind(Kind::Float).contiguous();
                let values = Vec::<f32>::try_from(&t.view([-1]))?;
                Ok((n, t.size(), values))
            })
            .collect()
    }

    /// A [`Predictor`] with a copy of the current weights.
    pub fn predictor(&self) -> Result<MnnPredictor> {
        let params = self.params()?;
        let mut h = StableHasher::new();
        h.write(b"mnn-v1");
        h.write(&(self.cfg.hidden as u64).to_le_bytes());
        h.write(&(self.cfg.hidden_layers as u64).to_le_bytes());
        h.write(&(self.cfg.history as u64).to_le_bytes());
        for v in self.norm.mean.iter().chain(&self.norm.std) {
            h.write(&v.to_bits().to_le_bytes());
        }
        for (name, shape, values) in &params {
            h.write(name.as_bytes());
            for d in shape {
                h.write(&d.to_le_bytes());
            }
            for v in values {
                h.write(&v.to_bits().to_le_bytes());
            }
        }
        let id = format!(
            "mnn-l{}h{}k{}-{:016x}",
            self.cfg.hidden_layers,
            self.cfg.hidden,
            self.cfg.history,
            h.finish()
        );
        Ok(MnnPredictor { id, cfg: self.cfg.clone(), norm: self.norm, params })
    }

    /// Writes the model as checkpoint `dir` ([`checkpoint::save`], kind
    /// [`ModelKind::Predictor`]; configuration and normalisation in the manifest's config,
    /// the report's final validation in its metrics) and `report` as [`REPORT_FILE`] inside it.
    pub fn save(&self, dir: &Path, report: &TrainReport) -> Result<PathBuf> {
        let config =
            serde_json::to_value(StoredConfig { mnn: self.cfg.clone(), normalisation: self.norm })
                .map_err(|e| Error::checkpoint(dir, format!("config: {e}")))?;
        let mut manifest = Manifest::new(ModelKind::Predictor, self.step, config);
        manifest.data = self.data.clone();
        manifest.metrics = serde_json::to_value(&report.validation)
            .map_err(|e| Error::checkpoint(dir, format!("metrics: {e}")))?;
        let path = checkpoint::save(dir, manifest, &self.vs)?;
        let json = serde_json::to_vec_pretty(report)
            .map_err(|e| Error::checkpoint(dir, format!("report: {e}")))?;
        let tmp = path.join(format!(".{REPORT_FILE}.tmp"));
        std::fs::write(&tmp, json).map_err(|e| Error::io(&tmp, e))?;
        let dst = path.join(REPORT_FILE);
        std::fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))?;
        Ok(path)
    }

    /// Loads checkpoint `dir` written by [`MnnModel::save`]. A checkpoint of another kind, or
    /// one whose tensors do not fit the stored configuration, is an error naming the mismatch.
    pub fn load(dir: &Path) -> Result<MnnModel> {
        let manifest = checkpoint::load_manifest(dir)?;
        let stored = serde_json::from_value::<StoredConfig>(manifest.config.clone());
        let (cfg, norm) = match stored {
            Ok(s) => (s.mnn, s.normalisation),
            // Let the checkpoint's kind check report a checkpoint of another model.
            Err(_) if manifest.kind != ModelKind::Predictor => {
                (MnnConfig::default(), Normalisation { mean: [0.0; 2], std: [1.0; 2] })
            }
            Err(e) => return Err(Error::checkpoint(dir, format!("MNN configuration: {e}"))),
        };
        let mut model = MnnModel::new(&cfg, norm)?;
        let manifest = checkpoint::load(dir, ModelKind::Predictor, &mut model.vs)?;
        model.data = manifest.data;
        model.step = manifest.step;
        Ok(model)
    }
}

/// Runs `net` on `n` histories without autograd; offsets `[n, HORIZON, 2]` flattened.
fn predict_with(net: &Net, cfg: &MnnConfig, hist: &[f32], n: usize) -> Result<Vec<f32>> {
    tch::no_grad(|| -> Result<Vec<f32>> {
        let h = Tensor::f_from_slice(hist)?.f_view([n as i64, cfg.history as i64, 2])?;
        let off = net.offsets(&h, HORIZON).contiguous().view([-1]);
        Ok(Vec::<f32>::try_from(&off)?)
    })
}

/// The MNN as a [`Predictor`]: a copy of a model's weights as plain `f32` values (so it is
/// `Send + Sync` without a lock; see the module documentation).
#[derive(Clone)]
pub struct MnnPredictor {
    id: String,
    cfg: MnnConfig,
    norm: Normalisation,
    params: Vec<(String, Vec<i64>, Vec<f32>)>,
}

impl std::fmt::Debug for MnnPredictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MnnPredictor")
            .field("id", &self.id)
            .field("norm", &self.norm)
            .field("params", &self.params.len())
            .finish_non_exhaustive()
    }
}

impl MnnPredictor {
    fn net(&self) -> Result<Net> {
        let mut tensors = std::collections::HashMap::new();
        for (name, shape, values) in &self.params {
            tensors.insert(name.as_str(), Tensor::f_from_slice(values)?.f_view(shape.as_slice())?);
        }
        for (name, _) in param_shapes(&self.cfg) {
            if !tensors.contains_key(name.as_str()) {
                return Err(Error::invalid(
                    "mnn predictor",
                    format!("parameter `{name}` is missing"),
                ));
            }
        }
        Ok(Net::from_params(&self.cfg, &self.norm, |n| {
            tensors
                .get(n)
                .map(Tensor::shallow_clone)
                .unwrap_or_else(|| Tensor::zeros([0], (Kind::Float, Device::Cpu)))
        }))
    }

    /// [`Predictor::predict`] with this crate's error type.
    pub fn predict_rows(&self, ds: &Dataset, rows: &[u32], out: &mut [[f32; 2]]) -> Result<()> {
        check_batch(ds, rows, out.len())?;
        if rows.is_empty() {
            return Ok(());
        }
        let net = self.net()?;
        let k = self.cfg.history;
        let mut hist = vec![0.0f32; BATCH_ROWS.min(rows.len()) * k * 2];
        for (chunk, dst) in rows.chunks(BATCH_ROWS).zip(out.chunks_mut(BATCH_ROWS * HORIZON)) {
            let hist = &mut hist[..chunk.len() * k * 2];
            for (&r, h) in chunk.iter().zip(hist.chunks_exact_mut(k * 2)) {
                fill_history(ds, r as usize, k, &self.norm, h);
            }
            let off = predict_with(&net, &self.cfg, hist, chunk.len())?;
            for (o, p) in dst.iter_mut().zip(off.chunks_exact(2)) {
                *o = [p[0], p[1]];
            }
        }
        Ok(())
    }
}

impl Predictor for MnnPredictor {
    fn id(&self) -> String {
        self.id.clone()
    }

    fn predict(&self, ds: &Dataset, rows: &[u32], out: &mut [[f32; 2]]) -> pmp_common::Result<()> {
        self.predict_rows(ds, rows, out).map_err(|e| match e {
            Error::Common(e) => e,
            e => pmp_common::Error::invalid(format!("MNN prediction ({})", self.id), e.to_string()),
        })
    }
}

/// A stable 64-bit hash (FNV-1a with a final avalanche), the same on every platform and
/// release, for model ids that key on-disk caches.
struct StableHasher(u64);

impl StableHasher {
    fn new() -> Self {
        StableHasher(0xcbf2_9ce4_8422_2325)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    fn finish(&self) -> u64 {
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}

/// Splits the vehicles of `ds` into training and validation: about `val_fraction` of them
/// (at least one and at most all but one when there are two or more and `val_fraction > 0`)
/// go to validation. Returns track indices (into `ds.tracks`), each list ascending; no
/// vehicle is in both. Deterministic: the choice depends only on `seed` and the vehicle ids.
pub fn split_by_vehicle(ds: &Dataset, val_fraction: f64, seed: u64) -> (Vec<u32>, Vec<u32>) {
    let n = ds.tracks.len();
    let n_val = if n < 2 || val_fraction.is_nan() || val_fraction <= 0.0 {
        0
    } else {
        ((val_fraction.min(1.0) * n as f64).round() as usize).clamp(1, n - 1)
    };
    let mut keyed: Vec<(u64, u32)> = ds
        .tracks
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let mut h = StableHasher::new();
            h.write(&seed.to_le_bytes());
            h.write(&t.vehicle.to_le_bytes());
            (h.finish(), i as u32)
        })
        .collect();
    keyed.sort_unstable();
    let mut val: Vec<u32> = keyed[..n_val].iter().map(|&(_, i)| i).collect();
    let mut train: Vec<u32> = keyed[n_val..].iter().map(|&(_, i)| i).collect();
    val.sort_unstable();
    train.sort_unstable();
    (train, val)
}

/// Progress of training, reported after every batch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrainProgress {
    /// Epoch, from 1.
    pub epoch: usize,
    /// Batch within the epoch, from 1.
    pub batch: usize,
    /// Batches per epoch.
    pub batches: usize,
    /// Loss of this batch: displacement RMSE in metres over the loss horizon.
    pub loss: f64,
}

/// Losses of one epoch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    /// Epoch, from 1.
    pub epoch: usize,
    /// Training displacement RMSE over the loss horizon, metres (mean over the epoch's
    /// batches, weighted by their size, of the squared batch RMSE, square-rooted).
    pub train_rmse_m: f64,
    /// Validation displacement RMSE over the loss horizon after the epoch, metres.
    pub val_rmse_m: Option<f64>,
    /// Seconds since training started.
    pub elapsed_s: f64,
}

/// RMSE in metres at 1, 2 and 3 s of the MNN and of constant velocity on the same rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Dataset names (several when pooled).
    pub datasets: Vec<String>,
    /// Vehicles evaluated.
    pub vehicles: usize,
    /// Horizons, seconds (`EVAL_HORIZONS` frames).
    pub horizons_s: [f64; 3],
    /// Rows counted at each horizon (those with a recorded position that far ahead).
    pub counts: [u64; 3],
    /// MNN displacement RMSE, metres (NaN serialised as `null` where no row counts).
    pub mnn_rmse_m: [f64; 3],
    /// [`ConstantVelocity::default`] displacement RMSE on the same rows, metres.
    pub cv_rmse_m: [f64; 3],
    /// The constant-velocity baseline's id.
    pub cv_id: String,
    /// The MNN's id ([`Predictor::id`]).
    pub model_id: String,
}

impl EvalReport {
    /// Whether the MNN is strictly better than constant velocity at every horizon.
    pub fn mnn_beats_cv(&self) -> bool {
        self.mnn_rmse_m.iter().zip(&self.cv_rmse_m).all(|(m, c)| m < c)
    }

    /// One report over the rows of all `reports` (errors pooled, not averaged).
    pub fn pool(reports: &[EvalReport]) -> Option<EvalReport> {
        let first = reports.first()?;
        let mut out = first.clone();
        out.datasets = reports.iter().flat_map(|r| r.datasets.clone()).collect();
        out.vehicles = reports.iter().map(|r| r.vehicles).sum();
        for h in 0..3 {
            let count: u64 = reports.iter().map(|r| r.counts[h]).sum();
            let pooled = |f: &dyn Fn(&EvalReport) -> f64| {
                let s: f64 = reports
                    .iter()
                    .filter(|r| r.counts[h] > 0)
                    .map(|r| f(r).powi(2) * r.counts[h] as f64)
                    .sum();
                if count == 0 { f64::NAN } else { (s / count as f64).sqrt() }
            };
            out.mnn_rmse_m[h] = pooled(&|r| r.mnn_rmse_m[h]);
            out.cv_rmse_m[h] = pooled(&|r| r.cv_rmse_m[h]);
            out.counts[h] = count;
        }
        Some(out)
    }
}

impl std::fmt::Display for EvalReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({} vehicles): RMSE m", self.datasets.join(", "), self.vehicles)?;
        for h in 0..3 {
            write!(
                f,
                "{} {} s MNN {:.3} CV {:.3}",
                if h == 0 { "" } else { ";" },
                self.horizons_s[h],
                self.mnn_rmse_m[h],
                self.cv_rmse_m[h]
            )?;
        }
        Ok(())
    }
}

/// Sums of squared displacement errors and counts at the [`EVAL_HORIZONS`].
type ErrorSums = ([f64; 3], [u64; 3]);

/// Squared-error sums of `p` over `rows` of `ds` at the [`EVAL_HORIZONS`] (a row counts at a
/// horizon when its track is recorded that far ahead), predicted in parallel batches.
fn error_sums(ds: &Dataset, rows: &[u32], p: &dyn Predictor) -> Result<ErrorSums> {
    rows.par_chunks(BATCH_ROWS)
        .map(|chunk| -> Result<ErrorSums> {
            let mut out = vec![[0.0f32; 2]; chunk.len() * HORIZON];
            p.predict(ds, chunk, &mut out)?;
            let (mut sums, mut counts) = ([0.0; 3], [0; 3]);
            for (&r, pred) in chunk.iter().zip(out.chunks_exact(HORIZON)) {
                let r = r as usize;
                let end = ds.tracks[ds.track_of_row[r] as usize].rows().end;
                for (h, &tau) in EVAL_HORIZONS.iter().enumerate() {
                    if r + tau < end {
                        let [dx, dy] = pred[tau - 1];
                        let ex = f64::from(ds.x[r]) + f64::from(dx) - f64::from(ds.x[r + tau]);
                        let ey = f64::from(ds.y[r]) + f64::from(dy) - f64::from(ds.y[r + tau]);
                        sums[h] += ex * ex + ey * ey;
                        counts[h] += 1;
                    }
                }
            }
            Ok((sums, counts))
        })
        .try_reduce(
            || ([0.0; 3], [0; 3]),
            |(mut s, mut c), (s2, c2)| {
                for h in 0..3 {
                    s[h] += s2[h];
                    c[h] += c2[h];
                }
                Ok((s, c))
            },
        )
}

/// RMSE of the MNN and of [`ConstantVelocity::default`] at 1, 2 and 3 s on the rows of
/// `tracks` (indices into `ds.tracks`; `None`: every track), the same rows for both. Rows
/// count as in [`pmp_common::predict::rmse_by_horizon`], without the cache's centimetre
/// rounding.
pub fn evaluate(model: &MnnModel, ds: &Dataset, tracks: Option<&[u32]>) -> Result<EvalReport> {
    evaluate_predictor(&model.predictor()?, ds, tracks)
}

/// [`evaluate`] with a ready predictor (saves copying the weights once per call).
pub fn evaluate_predictor(
    mnn: &MnnPredictor,
    ds: &Dataset,
    tracks: Option<&[u32]>,
) -> Result<EvalReport> {
    let all: Vec<u32>;
    let tracks = match tracks {
        Some(t) => t,
        None => {
            all = (0..ds.tracks.len() as u32).collect();
            &all
        }
    };
    let mut rows = Vec::new();
    for &t in tracks {
        let tr = track(ds, t)?;
        // Rows without a recorded position 1 s ahead count at no horizon.
        let r = tr.rows();
        rows.extend((r.start..r.end.saturating_sub(EVAL_HORIZONS[0])).map(|r| r as u32));
    }
    let cv = ConstantVelocity::default();
    let (ms, counts) = error_sums(ds, &rows, mnn)?;
    let (cs, _) = error_sums(ds, &rows, &cv)?;
    let rmse = |s: [f64; 3]| {
        std::array::from_fn(|h| {
            if counts[h] == 0 { f64::NAN } else { (s[h] / counts[h] as f64).sqrt() }
        })
    };
    Ok(EvalReport {
        datasets: vec![ds.name.clone()],
        vehicles: tracks.len(),
        horizons_s: EVAL_HORIZONS.map(|t| t as f64 * DT),
        counts,
        mnn_rmse_m: rmse(ms),
        cv_rmse_m: rmse(cs),
        cv_id: cv.id(),
        model_id: mnn.id(),
    })
}

/// What [`train`] did and how well the model predicts held-out vehicles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// The configuration trained with.
    pub config: MnnConfig,
    /// The normalisation computed from the training vehicles.
    pub normalisation: Normalisation,
    /// Datasets trained on.
    pub data: Vec<DataFingerprint>,
    /// Training vehicles (all datasets).
    pub train_vehicles: usize,
    /// Validation vehicles (all datasets).
    pub val_vehicles: usize,
    /// Training start points drawn.
    pub train_samples: usize,
    /// Validation start points of the per-epoch validation loss.
    pub val_samples: usize,
    /// Per-epoch losses.
    pub epochs: Vec<EpochStats>,
    /// Seconds of training (without the final evaluation).
    pub train_s: f64,
    /// Seconds in all, with the final evaluation.
    pub elapsed_s: f64,
    /// Final RMSE at 1/2/3 s of the MNN and constant velocity on every row of the validation
    /// vehicles, pooled over the datasets (`None` without validation vehicles).
    pub validation: Option<EvalReport>,
    /// The same per dataset.
    pub validation_by_dataset: Vec<EvalReport>,
}

/// Start points of one set of tracks: normalised histories and recorded offsets.
struct Samples {
    hist: Vec<f32>,
    target: Vec<f32>,
    n: usize,
}

/// Draws at most `max` (0: all) start rows from `tracks` of each dataset that have `len`
/// recorded frames after them, and extracts their histories and targets.
fn samples(
    sets: &[(&Dataset, Vec<u32>)],
    cfg: &MnnConfig,
    norm: &Normalisation,
    len: usize,
    max: usize,
    rng: &mut StdRng,
) -> Result<Samples> {
    let mut candidates: Vec<(u32, u32)> = Vec::new();
    for (d, (ds, tracks)) in sets.iter().enumerate() {
        for &t in tracks {
            let r = track(ds, t)?.rows();
            candidates.extend((r.start..r.end.saturating_sub(len)).map(|r| (d as u32, r as u32)));
        }
    }
    if max > 0 && candidates.len() > max {
        candidates.partial_shuffle(rng, max);
        candidates.truncate(max);
        candidates.sort_unstable();
    }
    let n = candidates.len();
    let k = cfg.history;
    let mut hist = vec![0.0f32; n * k * 2];
    let mut target = vec![0.0f32; n * len * 2];
    hist.par_chunks_mut(k * 2).zip(target.par_chunks_mut(len * 2)).zip(&candidates).for_each(
        |((h, t), &(d, r))| {
            let ds = sets[d as usize].0;
            fill_history(ds, r as usize, k, norm, h);
            fill_target(ds, r as usize, len, t);
        },
    );
    Ok(Samples { hist, target, n })
}

impl Samples {
    fn tensors(&self, cfg: &MnnConfig, len: usize) -> Result<(Tensor, Tensor)> {
        let n = self.n as i64;
        Ok((
            Tensor::f_from_slice(&self.hist)?.f_view([n, cfg.history as i64, 2])?,
            Tensor::f_from_slice(&self.target)?.f_view([n, len as i64, 2])?,
        ))
    }
}

/// Displacement RMSE of `net` on `(hist, target)`, `[]` tensor (with autograd if enabled).
fn rmse_loss(net: &Net, hist: &Tensor, target: &Tensor, len: usize) -> Tensor {
    (net.offsets(hist, len) - target)
        .square()
        .sum_dim_intlist([2i64].as_slice(), false, Kind::Float)
        .mean(Kind::Float)
        .sqrt()
}

/// Trains an MNN on the training vehicles of `datasets` (each split by
/// [`split_by_vehicle`] with the configuration's fraction and seed) and evaluates it on their
/// validation vehicles. `progress` is called after every batch. Runs on the calling thread;
/// never call it from an async runtime.
///
/// The tensors are small (a batch × 32 neurons per step), so the run is bound by libtorch's
/// per-operation overhead, and intra-op threads only add synchronisation: on a busy 2-core
/// machine a run with libtorch's default threads took 14 times as long as with one
/// (208 s against 15 s). This function leaves the setting alone (it is process-wide); a
/// caller that trains the MNN may call `tch::set_num_threads(1)` first.
pub fn train(
    cfg: &MnnConfig,
    datasets: &[Dataset],
    progress: &mut dyn FnMut(&TrainProgress),
) -> Result<(MnnModel, TrainReport)> {
    cfg.validate()?;
    let started = Instant::now();
    if datasets.is_empty() {
        return Err(Error::invalid("mnn training data", "no dataset given"));
    }
    let splits: Vec<(Vec<u32>, Vec<u32>)> =
        datasets.iter().map(|ds| split_by_vehicle(ds, cfg.val_fraction, cfg.seed)).collect();
    let train_sets: Vec<(&Dataset, Vec<u32>)> =
        datasets.iter().zip(&splits).map(|(ds, s)| (ds, s.0.clone())).collect();
    let val_sets: Vec<(&Dataset, Vec<u32>)> =
        datasets.iter().zip(&splits).map(|(ds, s)| (ds, s.1.clone())).collect();
    let norm_sets: Vec<(&Dataset, &[u32])> =
        train_sets.iter().map(|(ds, t)| (*ds, t.as_slice())).collect();
    let norm = Normalisation::of(&norm_sets)?;

    let mut model = MnnModel::new(cfg, norm)?;
    model.data = datasets.iter().map(DataFingerprint::of).collect();
    let len = cfg.loss_horizon;
    let mut rng = StdRng::seed_from_u64(cfg.seed ^ 0x6d6e_6e5f_6461_7461);
    let train_s = samples(&train_sets, cfg, &norm, len, cfg.max_samples, &mut rng)?;
    if train_s.n == 0 {
        return Err(Error::invalid(
            "mnn training data",
            format!("no training vehicle has {len} frames recorded after a row"),
        ));
    }
    let val_s = samples(&val_sets, cfg, &norm, len, cfg.max_val_samples, &mut rng)?;
    let (train_hist, train_target) = train_s.tensors(cfg, len)?;
    let (val_hist, val_target) = val_s.tensors(cfg, len)?;

    let mut opt = nn::Adam::default().build(&model.vs, cfg.learning_rate)?;
    let batches = train_s.n.div_ceil(cfg.batch_size);
    let mut order: Vec<i64> = (0..train_s.n as i64).collect();
    let mut epochs = Vec::with_capacity(cfg.epochs);
    for epoch in 1..=cfg.epochs {
        order.shuffle(&mut rng);
        let (mut sq, mut count) = (0.0f64, 0usize);
        for (b, idx) in order.chunks(cfg.batch_size).enumerate() {
            let done = ((epoch - 1) * batches + b) as f64 / (cfg.epochs * batches).max(1) as f64;
            let cosine = 0.5 * (1.0 + (std::f64::consts::PI * done).cos());
            opt.set_lr(
                cfg.learning_rate
                    * (cfg.final_lr_fraction + (1.0 - cfg.final_lr_fraction) * cosine),
            );
            let idx_t = Tensor::from_slice(idx);
            let hist = train_hist.index_select(0, &idx_t);
            let target = train_target.index_select(0, &idx_t);
            let loss = rmse_loss(&model.net, &hist, &target, len);
            if cfg.grad_clip > 0.0 {
                opt.backward_step_clip_norm(&loss, cfg.grad_clip);
            } else {
                opt.backward_step(&loss);
            }
            let l = loss.f_double_value(&[])?;
            if !l.is_finite() {
                return Err(Error::invalid(
                    "mnn training",
                    format!(
                        "loss became {l} in epoch {epoch}, batch {}; lower the learning rate",
                        b + 1
                    ),
                ));
            }
            sq += l * l * idx.len() as f64;
            count += idx.len();
            progress(&TrainProgress { epoch, batch: b + 1, batches, loss: l });
        }
        let val_rmse_m = if val_s.n == 0 {
            None
        } else {
            Some(tch::no_grad(|| -> Result<f64> {
                let mut s = 0.0;
                for start in (0..val_s.n).step_by(BATCH_ROWS) {
                    let m = BATCH_ROWS.min(val_s.n - start) as i64;
                    let h = val_hist.narrow(0, start as i64, m);
                    let t = val_target.narrow(0, start as i64, m);
                    let l = rmse_loss(&model.net, &h, &t, len).f_double_value(&[])?;
                    s += l * l * m as f64;
                }
                Ok((s / val_s.n as f64).sqrt())
            })?)
        };
        model.step = epoch as u64;
        let stats = EpochStats {
            epoch,
            train_rmse_m: (sq / count.max(1) as f64).sqrt(),
            val_rmse_m,
            elapsed_s: started.elapsed().as_secs_f64(),
        };
        tracing::debug!(?stats, "mnn epoch");
        epochs.push(stats);
    }
    let train_secs = started.elapsed().as_secs_f64();

    let predictor = model.predictor()?;
    let mut by_dataset = Vec::new();
    for (ds, val) in &val_sets {
        if !val.is_empty() {
            by_dataset.push(evaluate_predictor(&predictor, ds, Some(val))?);
        }
    }
    let report = TrainReport {
        config: cfg.clone(),
        normalisation: norm,
        data: model.data.clone(),
        train_vehicles: train_sets.iter().map(|(_, t)| t.len()).sum(),
        val_vehicles: val_sets.iter().map(|(_, t)| t.len()).sum(),
        train_samples: train_s.n,
        val_samples: val_s.n,
        epochs,
        train_s: train_secs,
        elapsed_s: started.elapsed().as_secs_f64(),
        validation: EvalReport::pool(&by_dataset),
        validation_by_dataset: by_dataset,
    };
    Ok((model, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use pmp_common::ngsim::{Location, ParseOptions, ParseReport, RawRow};
    use pmp_common::predict::{PredictionCache, rmse_by_horizon};
    use std::sync::{LazyLock, Mutex};

    static REAL: LazyLock<Dataset> = LazyLock::new(|| {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
        pmp_common::ngsim::load_one(&[path], &ParseOptions::default()).unwrap().0
    });

    /// The configuration of the tests' training run: small enough for about 20 s in the debug
    /// profile (libtorch does the math), enough to beat constant velocity clearly.
    fn test_config() -> MnnConfig {
        MnnConfig { epochs: 20, max_samples: 40_000, ..MnnConfig::default() }
    }

    /// One training run on the real excerpt, shared by the tests that need a trained model.
    static TRAINED: LazyLock<Mutex<(MnnModel, TrainReport)>> = LazyLock::new(|| {
        // The tensors are small: libtorch's intra-op threads only add synchronisation, which
        // costs many times the work on a busy machine.
        tch::set_num_threads(1);
        let started = Instant::now();
        let mut batches = 0usize;
        let (model, report) =
            train(&test_config(), std::slice::from_ref(&*REAL), &mut |_| batches += 1).unwrap();
        assert_eq!(batches, report.epochs.len() * report.train_samples.div_ceil(512));
        eprintln!("trained in {:.1} s (with evaluation)", started.elapsed().as_secs_f64());
        Mutex::new((model, report))
    });

    fn raw_track(vehicle: u32, first: u32, n: u32, pos: impl Fn(u32) -> (f32, f32)) -> Vec<RawRow> {
        RawRow::track(vehicle, first, n, 12.5, pos)
    }

    fn dataset(rows: Vec<RawRow>) -> Dataset {
        Dataset::from_rows(Location::Us101, 0, rows, &mut ParseReport::default(), false).unwrap()
    }

    #[test]
    fn mnn_split_by_vehicle_is_disjoint_and_deterministic() {
        let ds = &*REAL;
        let (train, val) = split_by_vehicle(ds, 0.2, 7);
        assert_eq!(train.len() + val.len(), ds.tracks.len());
        assert_eq!(val.len(), (0.2 * ds.tracks.len() as f64).round() as usize);
        let vehicles = |t: &[u32]| -> std::collections::HashSet<u32> {
            t.iter().map(|&i| ds.tracks[i as usize].vehicle).collect()
        };
        let (tv, vv) = (vehicles(&train), vehicles(&val));
        assert_eq!(tv.len(), train.len());
        assert!(tv.is_disjoint(&vv), "a vehicle is in both splits");
        assert!(train.windows(2).all(|w| w[0] < w[1]) && val.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(split_by_vehicle(ds, 0.2, 7), (train.clone(), val.clone()));
        assert_ne!(split_by_vehicle(ds, 0.2, 8).1, val);
        // Edge cases: no validation, one vehicle, everything but one.
        assert_eq!(split_by_vehicle(ds, 0.0, 7).1, Vec::<u32>::new());
        let one = dataset(raw_track(1, 1, 50, |k| (1.0, k as f32)));
        assert_eq!(split_by_vehicle(&one, 0.5, 7), (vec![0], vec![]));
        assert_eq!(split_by_vehicle(ds, 0.9999, 7).0.len(), 1);
    }

    #[test]
    fn mnn_config_validation_and_serde_defaults() {
        MnnConfig::default().validate().unwrap();
        let c: MnnConfig = serde_json::from_str(r#"{"hidden": 8}"#).unwrap();
        assert_eq!(c, MnnConfig { hidden: 8, ..MnnConfig::default() });
        assert!(serde_json::from_str::<MnnConfig>(r#"{"hiden": 8}"#).is_err());
        for bad in [
            MnnConfig { loss_horizon: 31, ..MnnConfig::default() },
            MnnConfig { loss_horizon: 0, ..MnnConfig::default() },
            MnnConfig { history: 0, ..MnnConfig::default() },
            MnnConfig { val_fraction: 1.0, ..MnnConfig::default() },
            MnnConfig { learning_rate: f64::NAN, ..MnnConfig::default() },
        ] {
            let e = train(&bad, std::slice::from_ref(&*REAL), &mut |_| {}).unwrap_err();
            assert!(e.to_string().starts_with("mnn."), "{e}");
        }
    }

    /// A model whose every weight is zero outputs the normalised increment 0, i.e. the mean
    /// increment, whatever its input: offsets are exactly `τ · mean`, relative to the row.
    #[test]
    fn mnn_predictor_offsets_are_relative_to_the_row() {
        let cfg = MnnConfig { hidden: 4, history: 5, cv_init: false, ..MnnConfig::default() };
        let norm = Normalisation { mean: [0.1, 1.5], std: [0.2, 0.5] };
        let model = MnnModel::new(&cfg, norm).unwrap();
        tch::no_grad(|| {
            for (_, mut v) in model.vs.variables() {
                let _ = v.zero_();
            }
        });
        let mut rows = raw_track(3, 1, 40, |k| (100.0 + 0.3 * k as f32, 500.0 + (k * k) as f32));
        rows.extend(raw_track(4, 5, 3, |k| (-7.0, 2.0 * k as f32)));
        let ds = dataset(rows);
        let p = model.predictor().unwrap();
        let want: Vec<u32> = vec![0, 1, 2, 39, 40, 41, 42, 17];
        let mut out = vec![[0.0f32; 2]; want.len() * HORIZON];
        p.predict(&ds, &want, &mut out).unwrap();
        for (i, chunk) in out.chunks_exact(HORIZON).enumerate() {
            for (k, o) in chunk.iter().enumerate() {
                let tau = (k + 1) as f32;
                assert!(
                    (o[0] - 0.1 * tau).abs() < 1e-4 && (o[1] - 1.5 * tau).abs() < 1e-4,
                    "row {i} τ {tau}: {o:?}"
                );
            }
        }
        // Bad arguments are errors of the trait's type.
        let e = p.predict(&ds, &want[..2], &mut out).unwrap_err().to_string();
        assert!(e.contains("expected 2 rows"), "{e}");
        let e = p.predict(&ds, &[43], &mut out[..HORIZON]).unwrap_err().to_string();
        assert!(e.contains("row 43"), "{e}");
        p.predict(&ds, &[], &mut []).unwrap();
        // The id names the shape and changes with the weights.
        let id = p.id();
        assert!(id.starts_with("mnn-l1h4k5-") && id.len() == "mnn-l1h4k5-".len() + 16, "{id}");
        assert_eq!(model.predictor().unwrap().id(), id);
        tch::no_grad(|| {
            let _ = model.net.out.b.get(0).fill_(1e-3);
        });
        assert_ne!(model.predictor().unwrap().id(), id);
    }

    #[test]
    fn mnn_history_is_padded_at_a_track_start() {
        let norm = Normalisation { mean: [0.0, 0.0], std: [1.0, 1.0] };
        let ds = dataset(raw_track(1, 1, 10, |k| (0.5 * k as f32, (k * k) as f32)));
        let mut h = vec![0.0f32; 8];
        fill_history(&ds, 0, 4, &norm, &mut h);
        assert_eq!(h, [0.0, 1.25, 0.0, 1.25, 0.0, 1.25, 0.0, 1.25]);
        fill_history(&ds, 2, 4, &norm, &mut h);
        assert_eq!(h, [0.5, 1.0, 0.5, 1.0, 0.5, 1.0, 0.5, 3.0]);
        fill_history(&ds, 9, 4, &norm, &mut h);
        assert_eq!(h, [0.5, 11.0, 0.5, 13.0, 0.5, 15.0, 0.5, 17.0]);
    }

    #[test]
    fn mnn_beats_constant_velocity_on_held_out_vehicles() {
        let guard = TRAINED.lock().unwrap();
        let report = &guard.1;
        let v = report.validation.as_ref().unwrap();
        eprintln!("{v}");
        eprintln!(
            "train {} vehicles / {} samples, validation {} vehicles; {:.1} s training",
            report.train_vehicles, report.train_samples, report.val_vehicles, report.train_s
        );
        assert_eq!(report.train_vehicles + report.val_vehicles, REAL.tracks.len());
        assert_eq!(v.vehicles, report.val_vehicles);
        assert!(v.counts.iter().all(|&c| c > 10_000), "{v:?}");
        // The baseline is the one of `ConstantVelocity::default()`, near its whole-file value.
        assert!(
            v.cv_rmse_m.iter().zip([0.86, 2.04, 3.60]).all(|(c, w)| (c - w).abs() < 0.3),
            "{v:?}"
        );
        for h in 0..3 {
            assert!(
                v.mnn_rmse_m[h] < v.cv_rmse_m[h],
                "at {} s the MNN ({:.3} m) does not beat constant velocity ({:.3} m)",
                v.horizons_s[h],
                v.mnn_rmse_m[h],
                v.cv_rmse_m[h]
            );
        }
        assert!(v.mnn_beats_cv());
    }

    #[test]
    fn mnn_training_loss_falls() {
        let guard = TRAINED.lock().unwrap();
        let e = &guard.1.epochs;
        assert_eq!(e.len(), test_config().epochs);
        let (first, last) = (e[0], e[e.len() - 1]);
        assert!(last.train_rmse_m < first.train_rmse_m, "{e:?}");
        assert!(last.val_rmse_m.unwrap() < first.val_rmse_m.unwrap(), "{e:?}");
        assert!(e.windows(2).all(|w| w[0].elapsed_s <= w[1].elapsed_s));
    }

    #[test]
    fn mnn_save_load_round_trip_gives_identical_predictions() {
        let guard = TRAINED.lock().unwrap();
        let (model, report) = (&guard.0, &guard.1);
        let dir = tempfile::tempdir().unwrap();
        let path = model.save(&dir.path().join("mnn"), report).unwrap();
        let back = MnnModel::load(&path).unwrap();
        assert_eq!(back.config(), model.config());
        assert_eq!(back.normalisation(), model.normalisation());
        assert_eq!(back.data(), model.data());
        assert_eq!(back.epochs_trained(), report.epochs.len() as u64);
        let (p, q) = (model.predictor().unwrap(), back.predictor().unwrap());
        assert_eq!(p.id(), q.id());
        let ds = &*REAL;
        let rows: Vec<u32> = (0..ds.rows() as u32).step_by(37).collect();
        let mut a = vec![[0.0f32; 2]; rows.len() * HORIZON];
        let mut b = a.clone();
        p.predict(ds, &rows, &mut a).unwrap();
        q.predict(ds, &rows, &mut b).unwrap();
        assert!(a == b, "predictions differ after the round trip");
        // The report and the manifest.
        let r: TrainReport =
            serde_json::from_slice(&std::fs::read(path.join(REPORT_FILE)).unwrap()).unwrap();
        assert_eq!(r.epochs.len(), report.epochs.len());
        let m = checkpoint::load_manifest(&path).unwrap();
        assert_eq!(m.kind, ModelKind::Predictor);
        assert_eq!(m.data, vec![DataFingerprint::of(ds)]);
        assert!(m.metrics["mnn_rmse_m"].is_array(), "{}", m.metrics);

        // Another model kind, and tensors that do not fit the configuration.
        let vs = VarStore::new(Device::Cpu);
        let _l = nn::linear(vs.root() / "fc", 2, 2, Default::default());
        let other = checkpoint::save(
            &dir.path().join("ddqn"),
            Manifest::new(ModelKind::Ddqn, 1, serde_json::Value::Null),
            &vs,
        )
        .unwrap();
        let e = MnnModel::load(&other).unwrap_err().to_string();
        assert!(e.contains("holds a ddqn model, expected a predictor model"), "{e}");
        let mut m = checkpoint::load_manifest(&path).unwrap();
        m.config["mnn"]["hidden"] = serde_json::json!(16);
        std::fs::write(path.join(checkpoint::MANIFEST_FILE), serde_json::to_vec(&m).unwrap())
            .unwrap();
        let e = MnnModel::load(&path).unwrap_err().to_string();
        assert!(e.contains("has shape") && e.contains("[32]") && e.contains("[16]"), "{e}");
        m.config = serde_json::json!({"mnn": {"hidden": "wide"}});
        std::fs::write(path.join(checkpoint::MANIFEST_FILE), serde_json::to_vec(&m).unwrap())
            .unwrap();
        let e = MnnModel::load(&path).unwrap_err().to_string();
        assert!(e.contains("MNN configuration"), "{e}");
    }

    #[test]
    fn mnn_predictor_in_the_prediction_cache() {
        let guard = TRAINED.lock().unwrap();
        let ds = &*REAL;
        let p = guard.0.predictor().unwrap();
        let started = Instant::now();
        let cache = PredictionCache::build(ds, &p).unwrap();
        let secs = started.elapsed().as_secs_f64();
        eprintln!(
            "cache of {} rows in {secs:.2} s: {:.0} predictions/s",
            ds.rows(),
            ds.rows() as f64 / secs
        );
        assert_eq!(cache.model_id(), p.id());
        // The parallel batches of the cache agree with one serial call (centimetre rounding).
        let rows: Vec<u32> = (0..ds.rows() as u32).step_by(101).collect();
        let mut out = vec![[0.0f32; 2]; rows.len() * HORIZON];
        p.predict(ds, &rows, &mut out).unwrap();
        for (&r, o) in rows.iter().zip(out.chunks_exact(HORIZON)) {
            for (k, &[dx, dy]) in o.iter().enumerate() {
                let (cx, cy) = cache.offset(r as usize, k + 1);
                assert!(
                    (cx - dx).abs() <= 0.0051 && (cy - dy).abs() <= 0.0051,
                    "row {r} τ {}",
                    k + 1
                );
            }
        }
        // `evaluate` on every track matches the cache's RMSE.
        let e = evaluate(&guard.0, ds, None).unwrap();
        let r = rmse_by_horizon(ds, &cache, &EVAL_HORIZONS);
        for h in 0..3 {
            assert!((e.mnn_rmse_m[h] - r[h]).abs() < 0.01, "{e:?} vs {r:?}");
        }
        let cv = rmse_by_horizon(
            ds,
            &PredictionCache::build(ds, &ConstantVelocity::default()).unwrap(),
            &EVAL_HORIZONS,
        );
        for h in 0..3 {
            assert!((e.cv_rmse_m[h] - cv[h]).abs() < 0.01, "{e:?} vs {cv:?}");
        }
        assert!(evaluate(&guard.0, ds, Some(&[u32::MAX])).is_err());
    }

    #[test]
    fn mnn_straight_track_is_predicted_close_to_cv() {
        let guard = TRAINED.lock().unwrap();
        let p = guard.0.predictor().unwrap();
        let cv = ConstantVelocity::default();
        // Straight tracks at 5, 10 and 15 m/s, with a slight lateral drift.
        let mut rows = Vec::new();
        for (i, v) in [0.5f32, 1.0, 1.5].into_iter().enumerate() {
            rows.extend(raw_track(i as u32 + 1, 1, 60, |k| {
                (5.0 + 0.01 * k as f32, 50.0 + v * k as f32)
            }));
        }
        let ds = dataset(rows);
        let want: Vec<u32> = vec![30, 90, 150];
        let mut out = vec![[0.0f32; 2]; want.len() * HORIZON];
        let mut base = out.clone();
        p.predict(&ds, &want, &mut out).unwrap();
        cv.predict(&ds, &want, &mut base).unwrap();
        for (i, (o, c)) in out.chunks_exact(HORIZON).zip(base.chunks_exact(HORIZON)).enumerate() {
            eprintln!("track {i}: MNN τ=30 {:?}, CV {:?}", o[HORIZON - 1], c[HORIZON - 1]);
            for tau in EVAL_HORIZONS {
                let (m, c) = (o[tau - 1], c[tau - 1]);
                let dist = ((m[0] - c[0]).powi(2) + (m[1] - c[1]).powi(2)).sqrt();
                assert!(dist < 0.3 + 0.1 * c[1].abs(), "track {i} τ {tau}: MNN {m:?}, CV {c:?}");
            }
            // Forward motion: each predicted position is ahead of the previous one.
            assert!(o.windows(2).all(|w| w[1][1] > w[0][1]), "track {i}: {o:?}");
        }
    }

    /// Throughput of the predictor: the cache's parallel lock-free calls against the same
    /// batches run one after the other (what a predictor behind a `Mutex` would get). Run with
    /// `cargo test --release -p pmp-learner --lib mnn_prediction_throughput -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing"]
    fn mnn_prediction_throughput() {
        let ds = &*REAL;
        let cfg = MnnConfig { history: 20, ..MnnConfig::default() };
        let norm = Normalisation { mean: [0.0, 1.0], std: [0.1, 0.5] };
        let p = MnnModel::new(&cfg, norm).unwrap().predictor().unwrap();
        for threads in [1, tch::get_num_threads()] {
            tch::set_num_threads(threads);
            let t = Instant::now();
            let cache = PredictionCache::build(ds, &p).unwrap();
            let parallel = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let mut out = vec![[0.0f32; 2]; BATCH_ROWS * HORIZON];
            let rows: Vec<u32> = (0..ds.rows() as u32).collect();
            for chunk in rows.chunks(BATCH_ROWS) {
                p.predict(ds, chunk, &mut out[..chunk.len() * HORIZON]).unwrap();
            }
            let serial = t.elapsed().as_secs_f64();
            eprintln!(
                "libtorch threads {threads}, rayon threads {}: {} rows; cache build (parallel) {:.0} rows/s, serial batches {:.0} rows/s",
                rayon::current_num_threads(),
                cache.len(),
                ds.rows() as f64 / parallel,
                ds.rows() as f64 / serial
            );
        }
    }

    /// Training with the default (production) configuration; prints the report. Run with
    /// `cargo test --release -p pmp-learner --lib mnn_default -- --ignored --nocapture`
    /// (`MNN_CFG` may hold a JSON configuration instead).
    #[test]
    #[ignore = "slow: a full training run"]
    fn mnn_default_training_report() {
        let cfg: MnnConfig = match std::env::var("MNN_CFG") {
            Ok(json) => serde_json::from_str(&json).unwrap(),
            Err(_) => MnnConfig::default(),
        };
        tch::set_num_threads(1);
        let (model, report) = train(&cfg, std::slice::from_ref(&*REAL), &mut |_| {}).unwrap();
        for e in &report.epochs {
            eprintln!(
                "epoch {:3} train {:.3} val {:.3} {:6.1} s",
                e.epoch,
                e.train_rmse_m,
                e.val_rmse_m.unwrap_or(f64::NAN),
                e.elapsed_s
            );
        }
        eprintln!("{}", report.validation.as_ref().unwrap());
        eprintln!(
            "training {:.1} s, {} samples; id {}",
            report.train_s,
            report.train_samples,
            model.predictor().unwrap().id()
        );
    }
}
