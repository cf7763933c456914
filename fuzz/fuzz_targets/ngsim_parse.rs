//! The NGSIM parsers on arbitrary bytes, as an export CSV and as a research-release text file,
//! strict and lenient: no panic; a refusal names the file; what strict mode reads, lenient mode
//! reads with the same rows.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use pmp_common::ngsim::{self, ParseOptions};

#[path = "scratch.rs"]
mod scratch;

fn dir() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| scratch::scratch_dir("ngsim"))
}

fuzz_target!(|data: &[u8]| {
    for name in ["trajectories-export.csv", "trajectories-0750am-0805am.txt"] {
        let path = dir().join(name);
        std::fs::write(&path, data).expect("scratch file");
        let paths = [path.clone()];
        let strict = ngsim::load(&paths, &ParseOptions::default());
        let loose = ngsim::load(&paths, &ParseOptions { lenient: true, ..ParseOptions::default() });
        match strict {
            Ok((sets, _)) => {
                let (lsets, _) = loose.expect("lenient mode refused what strict mode read");
                let n: usize = sets.iter().map(|d| d.rows()).sum();
                let ln: usize = lsets.iter().map(|d| d.rows()).sum();
                assert_eq!(n, ln, "lenient mode must keep what strict mode keeps");
            }
            Err(e) => {
                let msg = e.to_string();
                assert!(
                    msg.contains(&path.display().to_string()) || msg.contains("no rows"),
                    "the error must name the file: {msg}"
                );
            }
        }
    }
});
