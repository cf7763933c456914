//! The replay's log reader past its frame checksums: the input is a list of record payloads
//! (each a u32 LE length, then that many bytes; a length past the end takes the rest), which
//! the target frames into one segment with every length and XXH3-64 right, so that mutations
//! reach the record decoder instead of stopping at a checksum (the `replay_log` target reads
//! raw segment bytes). No snapshot: the service starts and answers, or refuses naming the
//! file; never a panic.
#![no_main]

#[path = "replay_common.rs"]
mod replay_common;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    replay_common::clear();
    let base = replay_common::config().snapshot.expect("a snapshot path");
    let payloads = pmp_replay::wal::split_payload_list(data);
    let segment = pmp_replay::wal::frame_payloads(&payloads);
    std::fs::write(pmp_replay::wal::segment_path(&base, 1), segment).expect("scratch file");
    replay_common::start();
});
