//! The learning commands end to end through the `pmp` binary: a predictor trained, evaluated,
//! and its checkpoint read back from Python with the `safetensors` package.

use std::path::PathBuf;

use crate::cli::{excerpt, pmp};

pub(crate) fn python() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python")
}

#[test]
fn a_trained_predictor_is_evaluated_and_loads_in_python() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("predictor");
    let run = pmp()
        .args(["train", "predictor", "--epochs", "1", "--data"])
        .arg(excerpt())
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    assert!(out.join("weights.safetensors").exists() && out.join("manifest.json").exists());

    let eval = pmp()
        .args(["eval", "predictor", "--json", "--model"])
        .arg(&out)
        .arg("--data")
        .arg(excerpt())
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let v: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let mnn: Vec<f64> =
        v["mnn_rmse_m"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert_eq!(mnn.len(), 3);
    assert!(mnn[0] < mnn[1] && mnn[1] < mnn[2] && mnn[2] < 10.0, "{mnn:?}");

    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["kind"], "predictor");
    let script = "import sys\nfrom safetensors.torch import load_file\nw = load_file(sys.argv[1])\n\
                  print(len(w), all(str(t.dtype) == 'torch.float32' for t in w.values()))";
    let py = std::process::Command::new(python())
        .args(["-c", script])
        .arg(out.join("weights.safetensors"))
        .output()
        .expect("the project's Python (make test installs it)");
    assert!(py.status.success(), "{}", String::from_utf8_lossy(&py.stderr));
    let n_tensors = manifest["tensors"].as_array().unwrap().len();
    assert_eq!(String::from_utf8_lossy(&py.stdout).trim(), format!("{n_tensors} True"));

    // A checkpoint of the wrong kind is a clear error, not a panic.
    let wrong = pmp()
        .args(["train", "ddqn", "--env-steps", "10", "--imitation"])
        .arg(&out)
        .arg("--data")
        .arg(excerpt())
        .arg("--out")
        .arg(dir.path().join("ddqn"))
        .arg("--cache")
        .arg(dir.path().join("cache"))
        .output()
        .unwrap();
    assert!(!wrong.status.success());
    let err = String::from_utf8_lossy(&wrong.stderr);
    assert!(
        err.contains("predictor") && err.contains("imitation") && !err.contains("panicked"),
        "{err}"
    );
}
