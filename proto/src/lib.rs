//! Generated gRPC code for the `pmp.v1` protocol, and the plumbing every PMP-DRL server shares.
//!
//! - [`v1`]: messages and the `Replay` and `Learner` services (clients and servers).
//! - [`FILE_DESCRIPTOR_SET`]: the encoded descriptors, for gRPC server reflection.
//! - [`serve`]: binding, health checking, reflection, the Prometheus endpoint, shutdown
//!   signals.
//! - [`client`]: connecting with retries and backoff.
//! - [`auth`]: bearer tokens and roles (server layer, client credential).

pub mod auth;
pub mod certs;
pub mod client;
pub mod metrics;
pub mod serve;
pub mod tls;

/// Version 1 of the protocol (`package pmp.v1`).
#[allow(missing_docs, clippy::all)]
pub mod v1 {
    tonic::include_proto!("pmp.v1");
}

/// Encoded `FileDescriptorSet` of every `pmp.v1` file, served by gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("pmp_v1_descriptor");

/// Largest gRPC message the servers and clients accept (weights and sample batches fit well
/// below it).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// `values` as little-endian float32 bytes: the wire form of the `bytes` fields of `pmp.v1`
/// that carry floats (embeddings, grids, tensors).
pub fn f32_le_bytes(values: &[f32]) -> Vec<u8> {
    let mut out = vec![0u8; 4 * values.len()];
    write_f32_le(&mut out, values);
    out
}

/// Writes `values` into `out` as little-endian float32 (`out` holds `4 · values.len()`
/// bytes; a shorter `out` takes the values that fit).
pub fn write_f32_le(out: &mut [u8], values: &[f32]) {
    for (b, v) in out.chunks_exact_mut(4).zip(values) {
        b.copy_from_slice(&v.to_le_bytes());
    }
}

/// Largest HTTP/2 frame the servers and clients accept (`SETTINGS_MAX_FRAME_SIZE`; the
/// protocol's default is 16 KiB). A sampled batch of 256 transitions is 134 KB: in 16 KiB
/// frames it crosses the loopback in nine frames and as many reads, in one at this size,
/// which took the replay's sampled items/s from 0.67 M to 0.98 M in `make bench-replay`
/// (docs/performance.md, "The replay's sample path").
pub const MAX_FRAME_BYTES: u32 = 1 << 20;

/// Metadata key of the replay's `FAILED_PRECONDITION` answer to an insert batch that skips
/// ahead: the sequence number it expects next on that stream.
pub const EXPECTED_SEQUENCE: &str = "pmp-expected-sequence";
