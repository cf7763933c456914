//! A trained or loaded network: [`ImitationModel`] (save, load, predict, act) and
//! [`checkpoint_config`].

use std::path::{Path, PathBuf};

use tch::nn;
use tch::{Device, Tensor};

use pmp_common::action::{Action, Lateral, Longitudinal};
use pmp_common::grid::{CHANNELS, COLS, ContextGrid, LEN, ROWS};

use super::net::init_weights;
use super::training::argmax_rows;
use super::{ImitationConfig, ImitationNet, ImitationReport, REPORT_FILE};
use crate::checkpoint::{self, DataFingerprint, Manifest, ModelKind};
use crate::encoder::NativeEncoder;
use crate::{Error, Result};

/// A trained (or loaded) imitation network with its configuration.
#[derive(Debug)]
pub struct ImitationModel {
    pub(super) vs: nn::VarStore,
    pub(super) net: ImitationNet,
    pub(super) cfg: ImitationConfig,
    pub(super) data: Vec<DataFingerprint>,
    pub(super) epochs: u64,
    /// The encoder in native form ([`NativeEncoder`]) for prediction, made from the weights
    /// when the model is made (a model's weights do not change after); `None` for widths
    /// the native pass does not have.
    pub(super) native: Option<NativeEncoder>,
}

/// Reads the [`ImitationConfig`] (with its `encoder` and `grid_mode`) and the manifest of an
/// imitation checkpoint, without loading weights: what a DDQN needs to build a matching
/// encoder before [`checkpoint::load_partial`].
pub fn checkpoint_config(dir: &Path) -> Result<(ImitationConfig, Manifest)> {
    let manifest = checkpoint::load_manifest(dir)?;
    if manifest.kind != ModelKind::Imitation {
        return Err(Error::checkpoint(
            dir,
            format!("holds a {} model, expected an imitation model", manifest.kind),
        ));
    }
    let cfg: ImitationConfig = serde_json::from_value(manifest.config.clone())
        .map_err(|e| Error::checkpoint(dir, format!("imitation config: {e}")))?;
    cfg.validate()?;
    Ok((cfg, manifest))
}

impl ImitationModel {
    /// A fresh, untrained model of `cfg` (weights seeded by `cfg.seed`).
    pub fn new(cfg: &ImitationConfig) -> Result<ImitationModel> {
        cfg.validate()?;
        let vs = nn::VarStore::new(Device::Cpu);
        let net = ImitationNet::new(&vs.root(), cfg);
        init_weights(&vs, cfg.seed, None)?;
        let native = NativeEncoder::of(&net.encoder)?;
        Ok(ImitationModel { vs, net, cfg: cfg.clone(), data: Vec::new(), epochs: 0, native })
    }

    /// The configuration (architecture, grid mode, training settings).
    pub fn config(&self) -> &ImitationConfig {
        &self.cfg
    }

    /// The network.
    pub fn net(&self) -> &ImitationNet {
        &self.net
    }

    /// The variables (`encoder.*`, `lateral.*`, `longitudinal.*`).
    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// Epochs trained.
    pub fn epochs(&self) -> u64 {
        self.epochs
    }

    /// Data fingerprints of the windows trained on.
    pub fn data(&self) -> &[DataFingerprint] {
        &self.data
    }

    /// Writes the model as checkpoint `dir` ([`ModelKind::Imitation`]; step = epochs trained;
    /// config = the [`ImitationConfig`]; data fingerprints; the report's headline metrics) and
    /// `report.json` (the whole report) beside the manifest. Returns the directory.
    pub fn save(&self, dir: &Path, report: &ImitationReport) -> Result<PathBuf> {
        let config = serde_json::to_value(&self.cfg)
            .map_err(|e| Error::checkpoint(dir, format!("config: {e}")))?;
        let mut manifest = Manifest::new(ModelKind::Imitation, self.epochs, config);
        manifest.data = self.data.clone();
        manifest.metrics = report.metrics();
        let dir = checkpoint::save(dir, manifest, &self.vs)?;
        let json = serde_json::to_vec_pretty(report)
            .map_err(|e| Error::checkpoint(&dir, format!("report: {e}")))?;
        let tmp = dir.join(format!(".{REPORT_FILE}.tmp"));
        std::fs::write(&tmp, json).map_err(|e| Error::io(&tmp, e))?;
        let path = dir.join(REPORT_FILE);
        std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
        Ok(dir)
    }

    /// Loads an imitation checkpoint written by [`ImitationModel::save`].
    pub fn load(dir: &Path) -> Result<ImitationModel> {
        let (cfg, _) = checkpoint_config(dir)?;
        let mut vs = nn::VarStore::new(Device::Cpu);
        let net = ImitationNet::new(&vs.root(), &cfg);
        let manifest = checkpoint::load(dir, ModelKind::Imitation, &mut vs)?;
        let native = NativeEncoder::of(&net.encoder)?;
        Ok(ImitationModel { vs, net, cfg, data: manifest.data, epochs: manifest.step, native })
    }

    /// Reads the `report.json` of a checkpoint directory.
    pub fn load_report(dir: &Path) -> Result<ImitationReport> {
        let path = dir.join(REPORT_FILE);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        serde_json::from_slice(&bytes)
            .map_err(|e| Error::checkpoint(dir, format!("{REPORT_FILE}: {e}")))
    }

    /// Class probabilities (sigmoid outputs) of grids `[N, 60, 13, 3]` (or one grid
    /// `[60, 13, 3]`): (`[N, 5]` lateral, `[N, 4]` longitudinal), without gradients. Fails on
    /// another shape.
    pub fn predict(&self, grids: &Tensor) -> Result<(Tensor, Tensor)> {
        let size = grids.size();
        let shape = [CHANNELS as i64, ROWS as i64, COLS as i64];
        let x = match size.as_slice() {
            [n, c, r, l] if [*c, *r, *l] == shape && *n > 0 => grids.shallow_clone(),
            [c, r, l] if [*c, *r, *l] == shape => grids.f_unsqueeze(0)?,
            _ => {
                return Err(Error::invalid(
                    "grids",
                    format!("shape {size:?}; expected [N, {CHANNELS}, {ROWS}, {COLS}]"),
                ));
            }
        };
        let n = x.size()[0] as usize;
        let (a, b) = self.logits(&crate::torch::f32_values(&x)?, n)?;
        Ok((a.f_sigmoid()?, b.f_sigmoid()?))
    }

    /// Logits of `n` grids' values, through the native encoder where there is one.
    fn logits(&self, values: &[f32], n: usize) -> Result<(Tensor, Tensor)> {
        let native = if self.vs.device() == Device::Cpu { self.native.as_ref() } else { None };
        self.net.logits_of_values(native, values, n, self.vs.device())
    }

    /// The actions (argmax per head) of a batch of grids.
    pub fn act_batch(&self, grids: &[ContextGrid]) -> Result<Vec<Action>> {
        if grids.is_empty() {
            return Ok(Vec::new());
        }
        let mut buf = Vec::with_capacity(grids.len() * LEN);
        for g in grids {
            buf.extend_from_slice(g.values());
        }
        // The argmax of the logits is the argmax of the probabilities.
        let (a, b) = self.logits(&buf, grids.len())?;
        let (pa, pb) = (argmax_rows(&a)?, argmax_rows(&b)?);
        pa.iter()
            .zip(&pb)
            .map(|(&l, &g)| {
                let lat = Lateral::from_index(l as usize);
                let lon = Longitudinal::from_index(g as usize);
                match (lat, lon) {
                    (Some(lat), Some(lon)) => Ok(Action::new(lat, lon)),
                    _ => Err(Error::invalid("prediction", format!("class {l} / {g} out of range"))),
                }
            })
            .collect()
    }

    /// The action (argmax per head) for one grid; [`Action::CRUISE`] (with a warning in the
    /// log) should libtorch fail.
    pub fn act(&self, grid: &ContextGrid) -> Action {
        match self.act_batch(std::slice::from_ref(grid)) {
            Ok(a) => a.first().copied().unwrap_or(Action::CRUISE),
            Err(e) => {
                tracing::warn!(error = %e, "imitation model failed to act; cruising");
                Action::CRUISE
            }
        }
    }
}
