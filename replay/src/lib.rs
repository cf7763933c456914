//! The replay service (`pmp.v1.Replay`): a bounded table of transitions with FIFO eviction,
//! uniform or prioritized sampling, a samples-per-insert rate limiter, exactly-once batched
//! inserts by per-actor sequence number, a write-ahead log and snapshots, so that what was
//! acknowledged survives the process being killed.
//!
//! - [`store`]: the table itself (flat arrays, sum tree).
//! - [`limiter`]: Reverb's samples-per-insert rule.
//! - [`server`]: the gRPC service, [`server::spawn`] to run one.
//! - [`state`]: the table state and its changes, shared by the server and recovery.
//! - [`wal`]: the write-ahead log that makes an acknowledgement durable.
//! - [`snapshot`]: the on-disk form of the whole table, which compacts the log.

pub use pmp_proto::v1::Transition;

pub mod limiter;
pub mod server;
pub mod snapshot;
pub mod state;
pub mod store;
pub mod wal;
