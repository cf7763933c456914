//! What the replay targets share: a scratch directory, a configuration with a snapshot path,
//! and starting a service on the files there.

use std::path::PathBuf;
use std::sync::OnceLock;

use pmp_proto::metrics::Registry;
use pmp_replay::server::{ReplayConfig, ReplayService};

#[path = "scratch.rs"]
mod scratch;

pub fn dir() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| scratch::scratch_dir("replay"))
}

pub fn config() -> ReplayConfig {
    ReplayConfig {
        listen: "127.0.0.1:0".into(),
        metrics_listen: None,
        snapshot: Some(dir().join("replay.snap")),
        ..ReplayConfig::default()
    }
}

/// Removes the snapshot and every log segment.
pub fn clear() {
    let cfg = config();
    let base = cfg.snapshot.as_ref().expect("a snapshot path");
    let _ = std::fs::remove_file(base);
    for (_, p) in pmp_replay::wal::segments(base).unwrap_or_default() {
        let _ = std::fs::remove_file(p);
    }
}

/// Starts a service on what the directory holds: it starts and answers its stats, or it is
/// refused with an error naming the file.
pub fn start() {
    let cfg = config();
    // The service's constructor may spawn on a runtime (the log's writer).
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    let _guard = rt.enter();
    match ReplayService::new(cfg, &Registry::new()) {
        Ok(svc) => {
            svc.shared().stats().expect("stats after start");
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains("replay.snap"), "the error must name the file: {msg}");
        }
    }
}
