//! Checkpoints: weights in safetensors plus a JSON manifest, written atomically.
//!
//! A checkpoint is a directory `NAME/` holding `weights.safetensors` (loadable from Python with
//! `safetensors.torch.load_file`) and `manifest.json` (model kind, step, configuration, data
//! fingerprints, metrics, and the name, shape and dtype of every tensor). It is written into a
//! temporary sibling directory, each file fsynced, then renamed into place, so a crash never
//! leaves a half-written checkpoint under the final name.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

use crate::{Error, Result};

/// Version of the checkpoint layout.
pub const FORMAT_VERSION: u32 = 1;
/// File name of the weights inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// File name of the manifest inside a checkpoint directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// What a checkpoint holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// Memory Neuron Network trajectory predictor.
    Predictor,
    /// Imitation network (encoder and decision heads).
    Imitation,
    /// Double DQN Q network (frozen encoder and Q head).
    Ddqn,
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ModelKind::Predictor => "predictor",
            ModelKind::Imitation => "imitation",
            ModelKind::Ddqn => "ddqn",
        })
    }
}

/// Name, shape and dtype of one stored tensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TensorSpec {
    /// Variable name in the store (e.g. `encoder.conv1.weight`).
    pub name: String,
    /// Shape.
    pub shape: Vec<i64>,
    /// Element type (always `f32` today).
    pub dtype: String,
}

/// A dataset a model was trained on, identified by content.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataFingerprint {
    /// Window name, e.g. `us-101:0750-0805`.
    pub window: String,
    /// `Dataset::fingerprint()` in hex.
    pub fingerprint: String,
    /// Rows of the window.
    pub rows: usize,
}

impl DataFingerprint {
    /// The fingerprint of a dataset.
    pub fn of(ds: &pmp_common::ngsim::Dataset) -> Self {
        DataFingerprint {
            window: ds.name.clone(),
            fingerprint: format!("{:016x}", ds.fingerprint()),
            rows: ds.rows(),
        }
    }
}

/// The JSON manifest of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Layout version ([`FORMAT_VERSION`]).
    pub format: u32,
    /// Model kind.
    pub kind: ModelKind,
    /// Training step (updates or epochs) that produced the weights; the weights version.
    pub step: u64,
    /// Creation time, Unix milliseconds.
    pub created_unix_ms: u64,
    /// The model's configuration (architecture and training settings).
    pub config: serde_json::Value,
    /// Data the model was trained on.
    pub data: Vec<DataFingerprint>,
    /// Evaluation metrics at save time.
    pub metrics: serde_json::Value,
    /// Every stored tensor.
    pub tensors: Vec<TensorSpec>,
    /// XXH3-64 of `weights.safetensors` (16 hex digits), checked when the checkpoint loads: a
    /// damaged or truncated weights file is an error, never garbage weights. Checkpoints
    /// written before the field load unchecked.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights_xxh3: Option<String>,
}

impl Manifest {
    /// A manifest for `kind` at `step`; tensors are filled in by [`save`].
    pub fn new(kind: ModelKind, step: u64, config: serde_json::Value) -> Manifest {
        let created_unix_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or(0);
        Manifest {
            format: FORMAT_VERSION,
            kind,
            step,
            created_unix_ms,
            config,
            data: Vec::new(),
            metrics: serde_json::Value::Null,
            tensors: Vec::new(),
            weights_xxh3: None,
        }
    }
}

fn sorted_variables(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// Syncs a file (or directory) to the disk.
pub fn fsync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path).and_then(|f| f.sync_all()).map_err(|e| Error::io(path, e))
}

/// Writes the variables of `vs` and `manifest` as checkpoint `dir` (atomically: a temporary
/// sibling directory, fsync, rename). An existing checkpoint of the same name is replaced.
pub fn save(dir: &Path, manifest: Manifest, vs: &VarStore) -> Result<PathBuf> {
    save_with(dir, manifest, vs, |_| Ok(()))
}

/// Like [`save`], with more files: `extra` writes them (and syncs each) into the temporary
/// directory before it is renamed into place, so they appear with the checkpoint or not at all.
pub fn save_with(
    dir: &Path,
    mut manifest: Manifest,
    vs: &VarStore,
    extra: impl FnOnce(&Path) -> Result<()>,
) -> Result<PathBuf> {
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    let name = dir
        .file_name()
        .ok_or_else(|| Error::checkpoint(dir, "a checkpoint path needs a final directory name"))?
        .to_string_lossy()
        .to_string();
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;

    let vars: Vec<(String, Tensor)> = sorted_variables(vs)
        .into_iter()
        .map(|(n, t)| (n, t.detach().to_kind(Kind::Float).to_device(tch::Device::Cpu).contiguous()))
        .collect();
    manifest.tensors = vars
        .iter()
        .map(|(n, t)| TensorSpec { name: n.clone(), shape: t.size(), dtype: "f32".into() })
        .collect();
    let weights = tmp.join(WEIGHTS_FILE);
    Tensor::write_safetensors(&vars, &weights)?;
    fsync_file(&weights)?;
    let written = std::fs::read(&weights).map_err(|e| Error::io(&weights, e))?;
    manifest.weights_xxh3 = Some(format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&written)));
    let manifest_path = tmp.join(MANIFEST_FILE);
    let json = serde_json::to_vec_pretty(&manifest)
        .map_err(|e| Error::checkpoint(dir, format!("manifest: {e}")))?;
    std::fs::write(&manifest_path, json).map_err(|e| Error::io(&manifest_path, e))?;
    fsync_file(&manifest_path)?;
    extra(&tmp)?;
    fsync_file(&tmp)?;
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| Error::io(dir, e))?;
    fsync_file(parent)?;
    Ok(dir.to_path_buf())
}

/// Reads the manifest of checkpoint `dir`.
pub fn load_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = std::fs::read(&path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Error::checkpoint(dir, format!("no {MANIFEST_FILE}: not a checkpoint directory"))
        } else {
            Error::io(&path, e)
        }
    })?;
    let m: Manifest = serde_json::from_slice(&bytes)
        .map_err(|e| Error::checkpoint(dir, format!("{MANIFEST_FILE}: {e}")))?;
    if m.format != FORMAT_VERSION {
        return Err(Error::checkpoint(
            dir,
            format!("format version {} (this build reads {FORMAT_VERSION})", m.format),
        ));
    }
    Ok(m)
}

/// Loads checkpoint `dir` into `vs`, which must hold exactly the checkpoint's variables with
/// the same shapes; the manifest must be of `kind`. Mismatches are errors naming the tensor.
pub fn load(dir: &Path, kind: ModelKind, vs: &mut VarStore) -> Result<Manifest> {
    load_inner(dir, kind, vs, false)
}

/// Like [`load`], but the checkpoint may hold more tensors than `vs` (e.g. a DDQN store that
/// takes only the `encoder.*` tensors of an imitation checkpoint); every variable of `vs`
/// must be present with its shape.
pub fn load_partial(dir: &Path, kind: ModelKind, vs: &mut VarStore) -> Result<Manifest> {
    load_inner(dir, kind, vs, true)
}

fn load_inner(dir: &Path, kind: ModelKind, vs: &mut VarStore, partial: bool) -> Result<Manifest> {
    let manifest = load_manifest(dir)?;
    if manifest.kind != kind {
        return Err(Error::checkpoint(
            dir,
            format!("holds a {} model, expected a {kind} model", manifest.kind),
        ));
    }
    let weights = dir.join(WEIGHTS_FILE);
    if !weights.exists() {
        return Err(Error::checkpoint(dir, format!("no {WEIGHTS_FILE}")));
    }
    if let Some(want) = &manifest.weights_xxh3 {
        let bytes = std::fs::read(&weights).map_err(|e| Error::io(&weights, e))?;
        let got = format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&bytes));
        if &got != want {
            return Err(Error::checkpoint(
                dir,
                format!(
                    "{WEIGHTS_FILE}: checksum {got} is not the manifest's {want} (a damaged or truncated file)"
                ),
            ));
        }
    }
    let stored: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(&weights)
        .map_err(|e| Error::checkpoint(dir, format!("{WEIGHTS_FILE}: {e}")))?
        .into_iter()
        .collect();
    let vars = sorted_variables(vs);
    for (name, var) in &vars {
        let Some(t) = stored.get(name) else {
            return Err(Error::checkpoint(dir, format!("tensor `{name}` is missing")));
        };
        if t.size() != var.size() {
            return Err(Error::checkpoint(
                dir,
                format!(
                    "tensor `{name}` has shape {:?}, the model expects {:?}",
                    t.size(),
                    var.size()
                ),
            ));
        }
    }
    if let Some(extra) = stored.keys().find(|k| !partial && !vars.iter().any(|(n, _)| n == *k)) {
        return Err(Error::checkpoint(dir, format!("tensor `{extra}` is not part of this model")));
    }
    tch::no_grad(|| {
        for (name, mut var) in vars {
            if let Some(t) = stored.get(&name) {
                var.copy_(&t.to_kind(var.kind()).to_device(var.device()));
            }
        }
    });
    Ok(manifest)
}

/// Checkpoint directories under `root` (those holding a manifest), sorted by name.
pub fn list(root: &Path) -> Result<Vec<(PathBuf, Manifest)>> {
    let mut out = Vec::new();
    let entries = match std::fs::read_dir(root) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(Error::io(root, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(root, e))?;
        let path = entry.path();
        let hidden = entry.file_name().to_string_lossy().starts_with('.');
        if path.is_dir() && !hidden && path.join(MANIFEST_FILE).exists() {
            out.push((path.clone(), load_manifest(&path)?));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module};

    fn model(vs: &VarStore, hidden: i64) -> nn::Sequential {
        let p = vs.root();
        nn::seq()
            .add(nn::linear(&p / "fc1", 4, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&p / "fc2", hidden, 2, Default::default()))
    }

    #[test]
    fn round_trip_restores_the_same_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let vs = VarStore::new(tch::Device::Cpu);
        let m = model(&vs, 8);
        let x = Tensor::randn([3, 4], (Kind::Float, tch::Device::Cpu));
        let y = m.forward(&x);
        let mut manifest =
            Manifest::new(ModelKind::Imitation, 42, serde_json::json!({"hidden": 8}));
        manifest.metrics = serde_json::json!({"accuracy": 0.5});
        let path = save(&dir.path().join("imitation-42"), manifest, &vs).unwrap();

        let mut vs2 = VarStore::new(tch::Device::Cpu);
        let m2 = model(&vs2, 8);
        let back = load(&path, ModelKind::Imitation, &mut vs2).unwrap();
        assert_eq!(back.step, 42);
        assert_eq!(back.tensors.len(), 4);
        let y2 = m2.forward(&x);
        assert!(y.allclose(&y2, 0.0, 0.0, false));
        let listed = list(dir.path()).unwrap();
        assert_eq!(listed.len(), 1);
        assert!(!dir.path().join(".imitation-42.tmp").exists());
    }

    #[test]
    fn wrong_kind_or_shape_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let vs = VarStore::new(tch::Device::Cpu);
        let _m = model(&vs, 8);
        let path = save(
            &dir.path().join("c"),
            Manifest::new(ModelKind::Ddqn, 1, serde_json::Value::Null),
            &vs,
        )
        .unwrap();

        let mut other = VarStore::new(tch::Device::Cpu);
        let _m2 = model(&other, 8);
        let e = load(&path, ModelKind::Predictor, &mut other).unwrap_err().to_string();
        assert!(e.contains("holds a ddqn model, expected a predictor model"), "{e}");

        let mut wide = VarStore::new(tch::Device::Cpu);
        let _m3 = model(&wide, 16);
        let e = load(&path, ModelKind::Ddqn, &mut wide).unwrap_err().to_string();
        assert!(e.contains("fc1.bias") && e.contains("[8]") && e.contains("[16]"), "{e}");

        let e = load(dir.path(), ModelKind::Ddqn, &mut wide).unwrap_err().to_string();
        assert!(e.contains("not a checkpoint directory"), "{e}");

        // A store with only the first layer: an error for `load`, fine for `load_partial`.
        let mut part = VarStore::new(tch::Device::Cpu);
        let _fc1 = nn::linear(part.root() / "fc1", 4, 8, Default::default());
        let e = load(&path, ModelKind::Ddqn, &mut part).unwrap_err().to_string();
        assert!(e.contains("is not part of this model"), "{e}");
        load_partial(&path, ModelKind::Ddqn, &mut part).unwrap();
    }

    /// Fuzz harness of the checkpoint loader (pmp_common::fuzz): a real checkpoint's manifest
    /// and weights, mutated, are refused with an error naming the directory or load into the
    /// model, never a panic; a weights file changed under a manifest that carries its checksum
    /// never loads; without the checksum (older checkpoints) the safetensors reader still
    /// refuses what is not a valid file of the model's tensors.
    #[test]
    fn fuzz_the_checkpoint_loader() {
        use pmp_common::fuzz;
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("ck");
        let vs = VarStore::new(tch::Device::Cpu);
        let _m = model(&vs, 8);
        save(&ck, Manifest::new(ModelKind::Ddqn, 3, serde_json::json!({"hidden": 8})), &vs)
            .unwrap();
        let manifest = std::fs::read(ck.join(MANIFEST_FILE)).unwrap();
        let weights = std::fs::read(ck.join(WEIGHTS_FILE)).unwrap();
        let shown = ck.display().to_string();
        let mut target = VarStore::new(tch::Device::Cpu);
        let _t = model(&target, 8);
        let mut try_load = |m: &[u8], w: &[u8]| -> fuzz::Outcome {
            std::fs::write(ck.join(MANIFEST_FILE), m).unwrap();
            std::fs::write(ck.join(WEIGHTS_FILE), w).unwrap();
            match load(&ck, ModelKind::Ddqn, &mut target) {
                Ok(_) => Ok(()),
                Err(e) => {
                    let msg = e.to_string();
                    assert!(msg.contains(&shown), "the error must name the checkpoint: {msg}");
                    Err(msg)
                }
            }
        };
        let iters = fuzz::iterations(2_000);
        let m = fuzz::run("checkpoint-manifest", std::slice::from_ref(&manifest), iters, 31, |b| {
            try_load(b, &weights)
        });
        assert!(m.refused > 0, "{m}");
        let w = fuzz::run("checkpoint-weights", std::slice::from_ref(&weights), iters, 32, |b| {
            let r = try_load(&manifest, b);
            assert!(r.is_err() || b == weights.as_slice(), "a changed weights file loaded");
            r
        });
        // (Accepted cases are mutations that left the bytes as they were.)
        assert!(w.refused > iters / 2, "{w}");
        // An older manifest without the checksum: the safetensors reader is what stands.
        let mut old: serde_json::Value = serde_json::from_slice(&manifest).unwrap();
        old.as_object_mut().unwrap().remove("weights_xxh3");
        let old = serde_json::to_vec(&old).unwrap();
        let u = fuzz::run(
            "checkpoint-weights-unchecked",
            std::slice::from_ref(&weights),
            iters,
            33,
            |b| try_load(&old, b),
        );
        assert!(u.refused > 0, "{u}");
    }
}
