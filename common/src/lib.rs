//! Core of PMP-DRL, shared by the actor, replay and learner services.
//!
//! - [`ngsim`]: parsing of both NGSIM layouts (export CSV and research `.txt`, plain or gzip),
//!   window selection, conversion to SI units and the per-vehicle / per-frame [`ngsim::Dataset`].
//! - [`action`]: the 20 meta-actions and their (Δv, Δφ).
//! - [`checkpoint`]: checkpoint manifests and the checks of a weights file (no libtorch).
//! - [`labels`]: rule-based and human decisions per (vehicle, frame).
//! - [`predict`]: trajectory predictors and the on-disk prediction cache.
//! - [`grid`]: the 60×13×3 context-aware occupancy grid and its compact encoding.
//! - [`reward`]: the paper's Algorithm 2, term by term.
//! - [`metrics`]: average acceleration, uncomfortable % and near-collision %.
//! - [`synth`]: synthetic traffic (IDM + MOBIL) written in the NGSIM layouts.
//! - [`units`]: the unit conversions and the constants of the paper.
//!
//! Units: everything inside is SI (metres, m/s, seconds). NGSIM's feet are converted once, at
//! parse time. Axes follow NGSIM: `x` lateral from the left road edge (growing to the right),
//! `y` longitudinal in the direction of travel.

pub mod action;
pub mod checkpoint;
pub mod env;
pub mod error;
pub mod evaluate;
pub mod fuzz;
pub mod grid;
pub mod labels;
pub mod mem;
pub mod metrics;
pub mod ngsim;
pub mod paper;
pub mod policy;
pub mod predict;
pub mod reward;
pub mod schedule;
pub mod synth;
pub mod units;

pub use error::{Error, Result};
