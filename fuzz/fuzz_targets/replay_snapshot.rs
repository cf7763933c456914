//! The replay's snapshot reader on arbitrary snapshot bodies (the XXH3 trailer computed by the
//! target, so that the bytes reach the decoder): the service starts and answers, or refuses
//! naming the file; never a panic.
#![no_main]

#[path = "replay_common.rs"]
mod replay_common;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    replay_common::clear();
    let mut file = data.to_vec();
    file.extend_from_slice(&xxhash_rust::xxh3::xxh3_64(data).to_le_bytes());
    let base = replay_common::config().snapshot.expect("a snapshot path");
    std::fs::write(&base, &file).expect("scratch file");
    replay_common::start();
});
