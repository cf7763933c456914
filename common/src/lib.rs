//! Core of PMP-DRL, shared by the actor, replay and learner services.
//!
//! - [`ngsim`]: parsing of both NGSIM layouts (export CSV and research `.txt`, plain or gzip),
//!   window selection, conversion to SI units and the per-vehicle / per-frame [`ngsim::Dataset`].
//! - [`units`]: the unit conversions and the constants of the paper.
//!
//! Units: everything inside is SI (metres, m/s, seconds). NGSIM's feet are converted once, at
//! parse time. Axes follow NGSIM: `x` lateral from the left road edge (growing to the right),
//! `y` longitudinal in the direction of travel.

pub mod error;
pub mod ngsim;
pub mod units;


pub use error::{Error, Result};
