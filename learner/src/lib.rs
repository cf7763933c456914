//! The learner: Double DQN updates on libtorch (through `tch`), versioned weights for the
//! actors and checkpoints for any gRPC client.
//!
//! - [`checkpoint`]: safetensors weights plus a JSON manifest, written atomically.
//! - [`encoder`]: the 3-D convolutional state encoder over context grids.
//! - [`torch`]: the libtorch runtime this process links against.
//! - [`coordinator`], [`service`]: the learner service (leases, curriculum, updates, weights
//!   stream, checkpoint API); [`data`]: scenarios by dataset name; [`wire`]: message
//!   conversions.

pub mod checkpoint;
pub mod coordinator;
pub mod data;
pub mod ddqn;
pub mod encoder;
mod error;
pub mod imitation;
pub mod local;
pub mod mnn;
pub mod service;
pub mod torch;
pub mod wire;

pub use error::{Error, Result};
