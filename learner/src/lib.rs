//! The learner: Double DQN updates on libtorch (through `tch`), versioned weights for the
//! actors and checkpoints for any gRPC client.
//!
//! - [`torch`]: the libtorch runtime this process links against.

pub mod torch;
