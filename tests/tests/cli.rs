//! The `pmp` binary on the real NGSIM excerpt.

use std::path::PathBuf;
use std::process::Command;

/// The real US-101 excerpt shipped with the project.
pub fn excerpt() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/ngsim/us101-0750-0805-subset.csv.gz")
}

/// The `pmp` binary built by cargo for this workspace.
pub fn pmp() -> Command {
    let mut exe = std::env::current_exe().expect("test binary path");
    exe.pop();
    if exe.ends_with("deps") {
        exe.pop();
    }
    Command::new(exe.join("pmp"))
}

#[test]
fn inspect_reads_the_real_excerpt() {
    let out = pmp().args(["data", "inspect", "--json"]).arg(excerpt()).output().expect("run pmp");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let w = &v["windows"][0];
    assert_eq!(w["window"], "us-101:0750-0805");
    assert_eq!(w["rows"], 155_604);
    assert_eq!(w["vehicles"], 290);
}

#[test]
fn doctor_runs_libtorch() {
    let out = pmp().arg("doctor").output().expect("run pmp");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("libtorch: ok"));
}
