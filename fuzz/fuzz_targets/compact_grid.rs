//! The compact grid decoder (what the replay stores and actors send) on arbitrary bytes: a
//! refusal or a valid grid (past cells 0 or 1, future cells in [0, 1]) that re-encodes to the
//! same bytes; never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pmp_common::grid::{CELLS, CompactGrid, ContextGrid, PAST};

fuzz_target!(|data: &[u8]| {
    let Ok(c) = CompactGrid::from_bytes(data) else { return };
    let mut out = ContextGrid::new();
    if c.decode(&mut out).is_err() {
        return;
    }
    let (past, future) = out.values().split_at(PAST * CELLS);
    assert!(past.iter().all(|&v| v == 0.0 || v == 1.0), "past values must be 0 or 1");
    assert!(future.iter().all(|v| (0.0..=1.0).contains(v)), "future values in [0, 1]");
    let again = CompactGrid::encode(&out).expect("a decoded grid encodes");
    assert_eq!(again.as_bytes(), data, "an accepted encoding must round-trip");
});
