//! A scratch directory of this process's own, on tmpfs where there is one: the readers under
//! test read files.

use std::path::PathBuf;

/// `pmp-fuzz-NAME-PID` under /dev/shm (else the temporary directory), created.
pub fn scratch_dir(name: &str) -> PathBuf {
    let base = if std::path::Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    };
    let d = base.join(format!("pmp-fuzz-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("a scratch directory");
    d
}
