//! Generated gRPC code for the `pmp.v1` protocol.
//!
//! - [`v1`]: messages and the `Replay` and `Learner` services (clients and servers).
//! - [`FILE_DESCRIPTOR_SET`]: the encoded descriptors, for gRPC server reflection.

/// Version 1 of the protocol (`package pmp.v1`).
#[allow(missing_docs, clippy::all)]
pub mod v1 {
    tonic::include_proto!("pmp.v1");
}

/// Encoded `FileDescriptorSet` of every `pmp.v1` file, served by gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("pmp_v1_descriptor");
