//! Checkpoints: weights in safetensors plus a JSON manifest, written atomically.
//!
//! A checkpoint is a directory `NAME/` holding `weights.safetensors` (loadable from Python with
//! `safetensors.torch.load_file`) and `manifest.json` (model kind, step, configuration, data
//! fingerprints, metrics, and the name, shape and dtype of every tensor). It is written into a
//! temporary sibling directory, each file fsynced, then renamed into place, so a crash never
//! leaves a half-written checkpoint under the final name. The manifest types and the checks of
//! the files' bytes are `pmp_common::checkpoint`'s (no libtorch there, so they are fuzzed
//! under libFuzzer); this module adds what needs the tensors.

use std::path::{Path, PathBuf};

use tch::nn::VarStore;
use tch::{Kind, Tensor};

use crate::{Error, Result};

pub use pmp_common::checkpoint::{
    DataFingerprint, FORMAT_VERSION, MANIFEST_FILE, Manifest, ModelKind, TensorSpec, WEIGHTS_FILE,
};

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

/// Reads the manifest of checkpoint `dir` ([`pmp_common::checkpoint::load_manifest`]).
pub fn load_manifest(dir: &Path) -> Result<Manifest> {
    Ok(pmp_common::checkpoint::load_manifest(dir)?)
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
    // The manifest and the weights file's bytes are checked before libtorch sees them; the
    // tensors are made from those same bytes (the file is read once).
    let pmp_common::checkpoint::Checked { manifest, bytes, .. } =
        pmp_common::checkpoint::open(dir, kind)?;
    let unreadable =
        |e: &dyn std::fmt::Display| Error::checkpoint(dir, format!("{WEIGHTS_FILE}: {e}"));
    let views = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| unreadable(&e))?;
    let stored: std::collections::HashMap<String, Tensor> = views
        .tensors()
        .into_iter()
        .map(|(name, view)| Tensor::try_from(view).map(|t| (name, t)).map_err(|e| unreadable(&e)))
        .collect::<Result<_>>()?;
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
    Ok(pmp_common::checkpoint::list(root)?)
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
