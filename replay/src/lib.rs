//! The replay service: a bounded table of transitions with FIFO eviction, sampling and a
//! samples-per-insert rate limiter, served over gRPC (`pmp.v1.Replay`).

pub use pmp_proto::v1::Transition;

pub mod table;
