//! The learner: Double DQN updates on libtorch (through `tch`), versioned weights for the
//! actors and checkpoints for any gRPC client.
//!
//! - [`checkpoint`]: safetensors weights plus a JSON manifest, written atomically.
//! - [`torch`]: the libtorch runtime this process links against.

pub mod checkpoint;
mod error;
pub mod torch;

pub use error::{Error, Result};
