//! The checkpoint files' reader (`pmp_common::checkpoint::open`, what `pmp_model` runs before
//! libtorch sees a file) on arbitrary manifest and weights bytes, framed as
//! `pmp_common::checkpoint::unframe` reads them (a mode byte; with an odd one the target puts
//! the weights' checksum into the manifest, so that mutated weights reach the header checks).
//! A case is refused with an error naming the checkpoint, or opens with tensors that the
//! safetensors reader (the one libtorch's loader uses) also finds, with the same shapes; never
//! a panic.
#![no_main]

#[path = "scratch.rs"]
mod scratch;

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use pmp_common::checkpoint::{self, MANIFEST_FILE, ModelKind, WEIGHTS_FILE};

fn dir() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| scratch::scratch_dir("checkpoint"))
}

fuzz_target!(|data: &[u8]| {
    let Some((manifest, weights)) = checkpoint::unframe(data) else { return };
    let dir = dir();
    std::fs::write(dir.join(MANIFEST_FILE), &manifest).expect("scratch file");
    std::fs::write(dir.join(WEIGHTS_FILE), &weights).expect("scratch file");
    match checkpoint::open(dir, ModelKind::Ddqn) {
        Ok(c) => {
            let st = safetensors::SafeTensors::deserialize(&weights)
                .unwrap_or_else(|e| panic!("passed the checks, refused by safetensors: {e:?}"));
            assert_eq!(st.len(), c.tensors.len());
            assert_eq!(c.tensors.len(), c.manifest.tensors.len());
            for t in &c.tensors {
                let view = st.tensor(&t.name).expect("a checked tensor");
                let shape: Vec<u64> = view.shape().iter().map(|&d| d as u64).collect();
                assert_eq!(shape, t.shape, "{}", t.name);
            }
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains(&dir.display().to_string()), "unnamed: {msg}");
        }
    }
});
