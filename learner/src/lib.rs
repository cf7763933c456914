//! The learner: Double DQN updates on libtorch (through `tch`), versioned weights for the
//! actors and checkpoints for any gRPC client.
//!
//! - [`checkpoint`]: safetensors weights plus a JSON manifest, written atomically.
//! - [`encoder`]: the 3-D convolutional state encoder over context grids.
//! - [`torch`]: the libtorch runtime this process links against.

pub mod checkpoint;
pub mod ddqn;
pub mod encoder;
mod error;
pub mod imitation;
pub mod local;
pub mod mnn;
pub mod torch;

pub use error::{Error, Result};
