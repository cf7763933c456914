//! A model and its predictor: [`MnnModel`] (new, save, load) and [`MnnPredictor`], the
//! lock-free [`Predictor`] of the prediction cache (its id: [`pmp_common::predict::mnn::model_id`]).

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use pmp_common::ngsim::Dataset;
use pmp_common::predict::mnn::NativeMnn;
use pmp_common::predict::{BATCH_ROWS, HORIZON, Predictor, check_batch};

use super::inputs::fill_history;
use super::net::{Net, initial_values, param_shapes};
use super::{MnnConfig, Normalisation, REPORT_FILE, TrainReport};
use crate::checkpoint::{self, DataFingerprint, Manifest, ModelKind};
use crate::{Error, Result};

/// A trained (or freshly initialised) MNN: its variables, normalisation and configuration.
pub struct MnnModel {
    pub(super) vs: VarStore,
    pub(super) net: Net,
    cfg: MnnConfig,
    norm: Normalisation,
    /// Datasets it was trained on.
    pub(super) data: Vec<DataFingerprint>,
    /// Epochs trained.
    pub(super) step: u64,
}

impl std::fmt::Debug for MnnModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MnnModel")
            .field("cfg", &self.cfg)
            .field("norm", &self.norm)
            .field("step", &self.step)
            .finish_non_exhaustive()
    }
}

/// What a saved model's manifest stores as its configuration.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StoredConfig {
    mnn: MnnConfig,
    normalisation: Normalisation,
}

impl MnnModel {
    /// A new model of `cfg` with weights drawn from `cfg.seed` and normalisation `norm`.
    pub fn new(cfg: &MnnConfig, norm: Normalisation) -> Result<MnnModel> {
        cfg.validate()?;
        let norm = norm.checked()?;
        let vs = VarStore::new(Device::Cpu);
        let mut rng = StdRng::seed_from_u64(cfg.seed ^ 0x6d6e_6e5f_696e_6974);
        let root = vs.root();
        let mut vars = std::collections::HashMap::new();
        for (name, shape, values) in initial_values(cfg, &mut rng) {
            let init = Tensor::f_from_slice(&values)?.f_view(shape.as_slice())?;
            // Store names are `scope.leaf`; a variable's own name cannot hold a dot.
            let var = match name.rsplit_once('.') {
                Some((scope, leaf)) => (&root / scope).f_var_copy(leaf, &init)?,
                None => root.f_var_copy(&name, &init)?,
            };
            vars.insert(name, var);
        }
        let net = Net::from_params(cfg, &norm, |n| {
            vars.get(n)
                .map(Tensor::shallow_clone)
                .unwrap_or_else(|| Tensor::zeros([0], (Kind::Float, Device::Cpu)))
        });
        Ok(MnnModel { vs, net, cfg: cfg.clone(), norm, data: Vec::new(), step: 0 })
    }

    /// Its configuration.
    pub fn config(&self) -> &MnnConfig {
        &self.cfg
    }

    /// Its input normalisation.
    pub fn normalisation(&self) -> Normalisation {
        self.norm
    }

    /// Epochs it was trained for.
    pub fn epochs_trained(&self) -> u64 {
        self.step
    }

    /// Fingerprints of the datasets it was trained on.
    pub fn data(&self) -> &[DataFingerprint] {
        &self.data
    }

    /// Its variables (names sorted), as plain `f32` values with their shapes.
    fn params(&self) -> Result<Vec<(String, Vec<i64>, Vec<f32>)>> {
        let mut vars: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars.into_iter()
            .map(|(n, t)| {
                let t = t.detach().to_kind(Kind::Float).contiguous();
                let values = Vec::<f32>::try_from(&t.view([-1]))?;
                Ok((n, t.size(), values))
            })
            .collect()
    }

    /// A [`Predictor`] with a copy of the current weights.
    pub fn predictor(&self) -> Result<MnnPredictor> {
        let params = self.params()?;
        let id = pmp_common::predict::mnn::model_id(
            self.cfg.shape(),
            self.norm.mean,
            self.norm.std,
            &params,
        );
        Ok(MnnPredictor { id, cfg: self.cfg.clone(), norm: self.norm, params })
    }

    /// Writes the model as checkpoint `dir` ([`checkpoint::save`], kind
    /// [`ModelKind::Predictor`]; configuration and normalisation in the manifest's config,
    /// the report's final validation in its metrics) and `report` as [`REPORT_FILE`] inside it.
    pub fn save(&self, dir: &Path, report: &TrainReport) -> Result<PathBuf> {
        let config =
            serde_json::to_value(StoredConfig { mnn: self.cfg.clone(), normalisation: self.norm })
                .map_err(|e| Error::checkpoint(dir, format!("config: {e}")))?;
        let mut manifest = Manifest::new(ModelKind::Predictor, self.step, config);
        manifest.data = self.data.clone();
        manifest.metrics = serde_json::to_value(&report.validation)
            .map_err(|e| Error::checkpoint(dir, format!("metrics: {e}")))?;
        let path = checkpoint::save(dir, manifest, &self.vs)?;
        let json = serde_json::to_vec_pretty(report)
            .map_err(|e| Error::checkpoint(dir, format!("report: {e}")))?;
        let tmp = path.join(format!(".{REPORT_FILE}.tmp"));
        std::fs::write(&tmp, json).map_err(|e| Error::io(&tmp, e))?;
        let dst = path.join(REPORT_FILE);
        std::fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))?;
        Ok(path)
    }

    /// Loads checkpoint `dir` written by [`MnnModel::save`]. A checkpoint of another kind, or
    /// one whose tensors do not fit the stored configuration, is an error naming the mismatch.
    pub fn load(dir: &Path) -> Result<MnnModel> {
        let manifest = checkpoint::load_manifest(dir)?;
        let stored = serde_json::from_value::<StoredConfig>(manifest.config.clone());
        let (cfg, norm) = match stored {
            Ok(s) => (s.mnn, s.normalisation),
            // Let the checkpoint's kind check report a checkpoint of another model.
            Err(_) if manifest.kind != ModelKind::Predictor => {
                (MnnConfig::default(), Normalisation { mean: [0.0; 2], std: [1.0; 2] })
            }
            Err(e) => return Err(Error::checkpoint(dir, format!("MNN configuration: {e}"))),
        };
        let mut model = MnnModel::new(&cfg, norm)?;
        let manifest = checkpoint::load(dir, ModelKind::Predictor, &mut model.vs)?;
        model.data = manifest.data;
        model.step = manifest.step;
        Ok(model)
    }
}

/// Runs `net` on `n` histories without autograd; offsets `[n, HORIZON, 2]` flattened.
fn predict_with(net: &Net, cfg: &MnnConfig, hist: &[f32], n: usize) -> Result<Vec<f32>> {
    tch::no_grad(|| -> Result<Vec<f32>> {
        let h = Tensor::f_from_slice(hist)?.f_view([n as i64, cfg.history as i64, 2])?;
        let off = net.offsets(&h, HORIZON).contiguous().view([-1]);
        Ok(Vec::<f32>::try_from(&off)?)
    })
}

/// The MNN as a [`Predictor`]: a copy of a model's weights as plain `f32` values (so it is
/// `Send + Sync` without a lock; see the module documentation).
#[derive(Clone)]
pub struct MnnPredictor {
    id: String,
    cfg: MnnConfig,
    norm: Normalisation,
    params: Vec<(String, Vec<i64>, Vec<f32>)>,
}

impl std::fmt::Debug for MnnPredictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MnnPredictor")
            .field("id", &self.id)
            .field("norm", &self.norm)
            .field("params", &self.params.len())
            .finish_non_exhaustive()
    }
}

impl MnnPredictor {
    fn net(&self) -> Result<Net> {
        let mut tensors = std::collections::HashMap::new();
        for (name, shape, values) in &self.params {
            tensors.insert(name.as_str(), Tensor::f_from_slice(values)?.f_view(shape.as_slice())?);
        }
        for (name, _) in param_shapes(&self.cfg) {
            if !tensors.contains_key(name.as_str()) {
                return Err(Error::invalid(
                    "mnn predictor",
                    format!("parameter `{name}` is missing"),
                ));
            }
        }
        Ok(Net::from_params(&self.cfg, &self.norm, |n| {
            tensors
                .get(n)
                .map(Tensor::shallow_clone)
                .unwrap_or_else(|| Tensor::zeros([0], (Kind::Float, Device::Cpu)))
        }))
    }

    /// The same predictor without libtorch ([`NativeMnn`], what the Gymnasium environment
    /// loads from a checkpoint): the same id and, to float rounding, the same predictions.
    pub fn native(&self) -> Result<NativeMnn> {
        Ok(NativeMnn::new(self.cfg.shape(), self.norm.mean, self.norm.std, &self.params)?)
    }

    /// [`Predictor::predict`] with this crate's error type.
    pub fn predict_rows(&self, ds: &Dataset, rows: &[u32], out: &mut [[f32; 2]]) -> Result<()> {
        check_batch(ds, rows, out.len())?;
        if rows.is_empty() {
            return Ok(());
        }
        let net = self.net()?;
        let k = self.cfg.history;
        let mut hist = vec![0.0f32; BATCH_ROWS.min(rows.len()) * k * 2];
        for (chunk, dst) in rows.chunks(BATCH_ROWS).zip(out.chunks_mut(BATCH_ROWS * HORIZON)) {
            let hist = &mut hist[..chunk.len() * k * 2];
            for (&r, h) in chunk.iter().zip(hist.chunks_exact_mut(k * 2)) {
                fill_history(ds, r as usize, k, &self.norm, h);
            }
            let off = predict_with(&net, &self.cfg, hist, chunk.len())?;
            for (o, p) in dst.iter_mut().zip(off.chunks_exact(2)) {
                *o = [p[0], p[1]];
            }
        }
        Ok(())
    }
}

impl Predictor for MnnPredictor {
    fn id(&self) -> String {
        self.id.clone()
    }

    fn predict(&self, ds: &Dataset, rows: &[u32], out: &mut [[f32; 2]]) -> pmp_common::Result<()> {
        self.predict_rows(ds, rows, out).map_err(|e| match e {
            Error::Common(e) => e,
            e => pmp_common::Error::invalid(format!("MNN prediction ({})", self.id), e.to_string()),
        })
    }
}

/// The stable hash of model ids and of the vehicle split.
pub(super) use pmp_common::predict::mnn::StableHasher;
