//! The learner: the actor–learner core's learner side ([`pmp_model`]) plus the coordinator
//! and gRPC.
//!
//! - [`coordinator`]: leases, the curriculum and its phases.
//! - [`service`]: the learner service (updates on their own threads, weights stream,
//!   checkpoint API).
//! - [`local`]: the in-process trainer: the same actor core and learner loop joined by
//!   channels instead of gRPC.

pub mod coordinator;
pub mod local;
pub mod service;
pub mod tensorboard;

pub use pmp_model::{Error, Result};
