//! The replay service (`pmp.v1.Replay`): a bounded table of transitions with FIFO eviction,
//! uniform or prioritized sampling, a samples-per-insert rate limiter, exactly-once batched
//! inserts by per-actor sequence number, and snapshots that survive a restart.
//!
//! - [`store`]: the table itself (flat arrays, sum tree).
//! - [`limiter`]: Reverb's samples-per-insert rule.
//! - [`server`]: the gRPC service, [`server::spawn`] to run one.
//! - [`snapshot`]: the on-disk form.

pub use pmp_proto::v1::Transition;

pub mod limiter;
pub mod server;
pub mod snapshot;
pub mod store;
