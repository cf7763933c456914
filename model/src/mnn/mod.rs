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
//!
//! # Rooms
//!
//! - `config`: [`MnnConfig`];
//! - `inputs`: the [`Normalisation`] and the padded histories and recorded targets of rows;
//! - `net`: the network's parameters, their seeded initial values, and the rollout;
//! - `model`: [`MnnModel`] (new, save, load) and [`MnnPredictor`];
//! - `eval`: [`EvalReport`], [`evaluate`] and [`evaluate_predictor`];
//! - `training`: [`split_by_vehicle`], the training samples and [`train`];
//! - `tests`: the unit tests.
//!
//! [`PredictionCache`]: pmp_common::predict::PredictionCache
//! [`HORIZON`]: pmp_common::predict::HORIZON
//! [`ConstantVelocity`]: pmp_common::predict::ConstantVelocity
//! [`ConstantVelocity::default`]: pmp_common::predict::ConstantVelocity::default
//! [`Predictor`]: pmp_common::predict::Predictor

mod config;
mod eval;
mod inputs;
mod model;
mod net;
mod training;

pub use config::MnnConfig;
pub use eval::{EvalReport, evaluate, evaluate_predictor};
pub use inputs::Normalisation;
pub use model::{MnnModel, MnnPredictor};
pub use training::{EpochStats, TrainProgress, TrainReport, split_by_vehicle, train};

/// Horizons of the reported RMSE, frames: 1, 2 and 3 s at 10 Hz.
pub const EVAL_HORIZONS: [usize; 3] = [10, 20, 30];

/// Name of the training report written beside a saved model's weights.
pub const REPORT_FILE: &str = "report.json";

#[cfg(test)]
mod tests;
