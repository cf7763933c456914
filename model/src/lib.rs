//! The model: the networks of PMP-DRL, their weights and checkpoints, and the actor–learner
//! core that the actor service, the learner service and the in-process trainer all run.
//!
//! The rooms, in the order data flows through them:
//!
//! - [`data`]: scenarios (window, predictions, labels) by dataset name.
//! - [`mnn`]: the Memory Neuron Network trajectory predictor and its prediction cache.
//! - [`encoder`]: the 3-D convolutional state encoder over context grids.
//! - [`imitation`]: the imitation network (encoder + two heads, binary cross entropy) whose
//!   encoder the DDQN freezes.
//! - [`ddqn`]: the Q network (frozen encoder + head) and Double DQN updates.
//! - [`core`]: the actor–learner core: the actor step (exploration schedule, cruise
//!   sub-sampling, n-step windows, truncation) and the in-process replay buffer.
//! - [`checkpoint`]: safetensors weights plus a JSON manifest, written atomically;
//!   [`wire`]: weights and transitions in their gRPC form.
//! - [`torch`]: the libtorch runtime this process links against.

pub mod checkpoint;
pub mod core;
pub mod data;
pub mod ddqn;
pub mod encoder;
mod error;
pub mod imitation;
pub mod mnn;
pub mod torch;
pub mod wire;

pub use error::{Error, Result};
