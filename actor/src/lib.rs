//! The actor service: runs environments over leased NGSIM episodes, builds context grids,
//! acts epsilon-greedily and streams cruise-subsampled transitions to the replay server.
//!

pub use pmp_common::ngsim::Dataset;
