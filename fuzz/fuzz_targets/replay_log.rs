//! The replay's log reader on arbitrary bytes as its one segment, without a snapshot: the
//! service starts (a torn tail dropped) and answers, or refuses naming the file; never a panic.
#![no_main]

#[path = "replay_common.rs"]
mod replay_common;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    replay_common::clear();
    let base = replay_common::config().snapshot.expect("a snapshot path");
    std::fs::write(pmp_replay::wal::segment_path(&base, 1), data).expect("scratch file");
    replay_common::start();
});
