//! Checkpoints of the DDQN: plain ones (encoder and the policy's head) and training ones (also
//! the target head, Adam's moments, the online head when the policy is an average, and the
//! caller's state), and loading them back.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use super::{
    Ddqn, DdqnConfig, EncoderOrigin, HEAD_PREFIX, TRAINING_STATE, TRAINING_TENSORS, Weights,
    has_prefix, native, tensor_values,
};
use crate::checkpoint::{self, DataFingerprint, Manifest, ModelKind};
use crate::encoder::EncoderConfig;
use crate::{Error, Result};

/// Prefix in `training.safetensors` of the online head when `weights.safetensors` holds the
/// policy average.
const ONLINE_PREFIX: &str = "online";

/// Copies `stored["PREFIX.NAME"]` into each variable `(NAME, tensor)` of `vars`: every one must
/// be there with the variable's shape.
fn copy_stored(
    dir: &Path,
    stored: &HashMap<String, Tensor>,
    prefix: &str,
    vars: impl IntoIterator<Item = (String, Tensor)>,
) -> Result<()> {
    tch::no_grad(|| {
        for (n, mut t) in vars {
            let key = format!("{prefix}.{n}");
            let src = stored.get(&key).ok_or_else(|| {
                Error::checkpoint(dir, format!("{TRAINING_TENSORS}: `{key}` is missing"))
            })?;
            if src.size() != t.size() {
                return Err(Error::checkpoint(
                    dir,
                    format!("`{key}` has shape {:?}, the model {:?}", src.size(), t.size()),
                ));
            }
            t.copy_(src);
        }
        Ok(())
    })
}

/// A store holding exactly the tensors of `w` under their names (no random initialisation).
fn store_of(w: &Weights) -> VarStore {
    let vs = VarStore::new(Device::Cpu);
    for t in &w.tensors {
        let mut parts: Vec<&str> = t.name.split('.').collect();
        let last = parts.pop().unwrap_or_default();
        let path = parts.into_iter().fold(vs.root(), |p, part| p / part);
        let _ = path.var_copy(last, &Tensor::from_slice(&t.data).view(t.shape.as_slice()));
    }
    vs
}

impl Ddqn {
    /// The variables `weights.safetensors` holds: the policy's ([`Ddqn::policy_weights`]),
    /// which are the online ones without a policy average.
    fn with_policy_store<T>(&self, f: impl FnOnce(&VarStore) -> Result<T>) -> Result<T> {
        self.fresh();
        if self.average.is_none() {
            return f(&self.vs);
        }
        f(&store_of(&self.policy_weights()))
    }

    /// Writes checkpoint `dir` ([`ModelKind::Ddqn`], step = version) with the encoder and the
    /// policy's head (the online head, or its average with [`DdqnConfig::policy_average`]; the
    /// target head equals it after a load; the optimizer state is not kept).
    pub fn save(
        &self,
        dir: &Path,
        data: Vec<DataFingerprint>,
        metrics: serde_json::Value,
    ) -> Result<PathBuf> {
        self.fresh();
        let mut manifest = Manifest::new(ModelKind::Ddqn, self.updates, self.manifest_config());
        manifest.data = data;
        manifest.metrics = metrics;
        let path = self.with_policy_store(|vs| checkpoint::save(dir, manifest, vs))?;
        tracing::info!(checkpoint = %path.display(), version = self.updates, "DDQN checkpoint written");
        Ok(path)
    }

    /// Like [`save`](Self::save), plus what continuing the training needs: the target head,
    /// Adam's moments and step count, with a policy average the online head
    /// (`training.safetensors`), and `extra` (the caller's own state, e.g. the learner's
    /// curriculum) in `training.json`. [`restore_training`]
    /// (Self::restore_training) continues from it exactly.
    pub fn save_training(
        &self,
        dir: &Path,
        data: Vec<DataFingerprint>,
        metrics: serde_json::Value,
        extra: serde_json::Value,
    ) -> Result<PathBuf> {
        self.fresh();
        let mut manifest = Manifest::new(ModelKind::Ddqn, self.updates, self.manifest_config());
        manifest.data = data;
        manifest.metrics = metrics;
        let (mut tensors, adam_step) = match &self.native {
            Some(n) => {
                let (m, v, step) = n.adam();
                let shapes = n.shapes();
                let mut out = Vec::with_capacity(12);
                for (k, name) in native::NAMES.iter().enumerate() {
                    let view = |x: &[f32]| Tensor::from_slice(x).view(shapes[k].as_slice());
                    out.push((format!("adam.m.{name}"), view(m[k])));
                    out.push((format!("adam.v.{name}"), view(v[k])));
                }
                (out, step)
            }
            None => self.opt.state(),
        };
        for (n, t) in self.target_vs.variables() {
            tensors.push((format!("target.{n}"), t.detach().to_kind(Kind::Float).contiguous()));
        }
        if self.average.is_some() {
            for (n, t) in self.vs.variables() {
                if has_prefix(&n, HEAD_PREFIX) {
                    let t = t.detach().to_kind(Kind::Float).contiguous();
                    tensors.push((format!("{ONLINE_PREFIX}.{n}"), t));
                }
            }
        }
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        let state = serde_json::json!({
            "updates": self.updates,
            "adam_step": adam_step,
            "extra": extra,
        });
        let path = self.with_policy_store(|vs| {
            checkpoint::save_with(dir, manifest, vs, |tmp| {
                let t = tmp.join(TRAINING_TENSORS);
                Tensor::write_safetensors(&tensors, &t)?;
                checkpoint::fsync_file(&t)?;
                let j = tmp.join(TRAINING_STATE);
                let bytes = serde_json::to_vec_pretty(&state)
                    .map_err(|e| Error::checkpoint(dir, format!("{TRAINING_STATE}: {e}")))?;
                std::fs::write(&j, bytes).map_err(|e| Error::io(&j, e))?;
                checkpoint::fsync_file(&j)
            })
        })?;
        tracing::info!(checkpoint = %path.display(), version = self.updates, "DDQN training checkpoint written");
        Ok(path)
    }

    /// Whether checkpoint `dir` holds a training state ([`save_training`](Self::save_training)).
    pub fn has_training_state(dir: &Path) -> bool {
        dir.join(TRAINING_STATE).is_file() && dir.join(TRAINING_TENSORS).is_file()
    }

    /// Continues from a [`save_training`](Self::save_training) checkpoint: online weights
    /// (encoder and head; shapes must match this model's), target head, Adam state, the policy
    /// average and the update count; returns the caller's `extra`. A checkpoint of a run with
    /// a policy average holds the average in `weights.safetensors` and the online head under
    /// `online.*` of `training.safetensors`; one without starts the average at its head.
    pub fn restore_training(&mut self, dir: &Path) -> Result<serde_json::Value> {
        self.fresh();
        checkpoint::load(dir, ModelKind::Ddqn, &mut self.vs)?;
        let j = dir.join(TRAINING_STATE);
        let bytes = std::fs::read(&j).map_err(|e| Error::io(&j, e))?;
        let state: serde_json::Value = serde_json::from_slice(&bytes)
            .map_err(|e| Error::checkpoint(dir, format!("{TRAINING_STATE}: {e}")))?;
        let field = |k: &str| {
            state[k].as_u64().ok_or_else(|| {
                Error::checkpoint(dir, format!("{TRAINING_STATE}: `{k}` is missing or not a count"))
            })
        };
        let (updates, adam_step) = (field("updates")?, field("adam_step")?);
        let stored: HashMap<String, Tensor> =
            Tensor::read_safetensors(dir.join(TRAINING_TENSORS))?.into_iter().collect();
        self.opt.restore(&stored, adam_step).map_err(|e| Error::checkpoint(dir, e.to_string()))?;
        if let Some(n) = &mut self.native {
            for (k, name) in native::NAMES.iter().enumerate() {
                let (m, v) =
                    (&stored[&format!("adam.m.{name}")], &stored[&format!("adam.v.{name}")]);
                n.set_adam(k, &tensor_values(m), &tensor_values(v), adam_step)
                    .map_err(|e| Error::checkpoint(dir, e.to_string()))?;
            }
        }
        copy_stored(dir, &stored, "target", self.target_vs.variables())?;
        // `weights.safetensors` is the policy: with an `online.*` head beside it, that is an
        // average, and the online head is the one to train on.
        let saved_head = self.online_head_values()?;
        let has_online =
            native::NAMES.iter().all(|n| stored.contains_key(&format!("{ONLINE_PREFIX}.{n}")));
        if has_online {
            let head = self.vs.variables().into_iter().filter(|(n, _)| has_prefix(n, HEAD_PREFIX));
            copy_stored(dir, &stored, ONLINE_PREFIX, head)?;
        }
        self.updates = updates;
        self.native_from_tensors().map_err(|e| Error::checkpoint(dir, e.to_string()))?;
        if let Some(a) = &mut self.average {
            for (k, values) in saved_head.iter().enumerate() {
                a.set(k, values).map_err(|e| Error::checkpoint(dir, e.to_string()))?;
            }
        }
        Ok(state["extra"].clone())
    }

    /// Reads DDQN checkpoint `dir`: configuration from its manifest, weights, version = step.
    pub fn load(dir: &Path) -> Result<Ddqn> {
        let manifest = checkpoint::load_manifest(dir)?;
        let mut ddqn = manifest.config.get("ddqn").cloned().unwrap_or_default();
        // Checkpoints written before the ego state existed hold grid-only heads.
        if let Some(o) = ddqn.as_object_mut() {
            o.entry("ego_state").or_insert(serde_json::Value::Bool(false));
        }
        let cfg: DdqnConfig = serde_json::from_value(ddqn)
            .map_err(|e| Error::checkpoint(dir, format!("config.ddqn: {e}")))?;
        let enc_cfg = encoder_config_of(&manifest, dir)?
            .ok_or_else(|| Error::checkpoint(dir, "manifest has no config.encoder"))?;
        let inner: EncoderOrigin = manifest
            .config
            .get("encoder_origin")
            .cloned()
            .map(serde_json::from_value)
            .transpose()
            .map_err(|e| Error::checkpoint(dir, format!("config.encoder_origin: {e}")))?
            .unwrap_or(EncoderOrigin::Random { seed: 0 });
        let origin = EncoderOrigin::Ddqn { path: dir.to_path_buf(), from: Box::new(inner) };
        let mut d = Ddqn::build(&cfg, &enc_cfg, origin)?;
        let m = checkpoint::load(dir, ModelKind::Ddqn, &mut d.vs)?;
        d.updates = m.step;
        d.sync_target();
        d.native_from_tensors()?;
        d.reset_average()?;
        Ok(d)
    }
}

pub(super) fn encoder_config_of(manifest: &Manifest, dir: &Path) -> Result<Option<EncoderConfig>> {
    manifest
        .config
        .get("encoder")
        .cloned()
        .map(serde_json::from_value::<EncoderConfig>)
        .transpose()
        .map_err(|e| Error::checkpoint(dir, format!("config.encoder: {e}")))
}
