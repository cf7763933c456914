//! Training: the vehicle split ([`split_by_vehicle`]), progress and reports, the training
//! samples, the loss, and [`train`].

use std::time::Instant;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tch::nn::{self, OptimizerConfig};
use tch::{Kind, Tensor};

use pmp_common::ngsim::Dataset;
use pmp_common::predict::BATCH_ROWS;

use super::inputs::{fill_history, fill_target, track};
use super::model::StableHasher;
use super::net::Net;
use super::{EvalReport, MnnConfig, MnnModel, Normalisation, evaluate_predictor};
use crate::checkpoint::DataFingerprint;
use crate::{Error, Result};

/// Splits the vehicles of `ds` into training and validation: about `val_fraction` of them
/// (at least one and at most all but one when there are two or more and `val_fraction > 0`)
/// go to validation. Returns track indices (into `ds.tracks`), each list ascending; no
/// vehicle is in both. Deterministic: the choice depends only on `seed` and the vehicle ids.
pub fn split_by_vehicle(ds: &Dataset, val_fraction: f64, seed: u64) -> (Vec<u32>, Vec<u32>) {
    let n = ds.tracks.len();
    let n_val = if n < 2 || val_fraction.is_nan() || val_fraction <= 0.0 {
        0
    } else {
        ((val_fraction.min(1.0) * n as f64).round() as usize).clamp(1, n - 1)
    };
    let mut keyed: Vec<(u64, u32)> = ds
        .tracks
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let mut h = StableHasher::new();
            h.write(&seed.to_le_bytes());
            h.write(&t.vehicle.to_le_bytes());
            (h.finish(), i as u32)
        })
        .collect();
    keyed.sort_unstable();
    let mut val: Vec<u32> = keyed[..n_val].iter().map(|&(_, i)| i).collect();
    let mut train: Vec<u32> = keyed[n_val..].iter().map(|&(_, i)| i).collect();
    val.sort_unstable();
    train.sort_unstable();
    (train, val)
}

/// Progress of training, reported after every batch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrainProgress {
    /// Epoch, from 1.
    pub epoch: usize,
    /// Batch within the epoch, from 1.
    pub batch: usize,
    /// Batches per epoch.
    pub batches: usize,
    /// Loss of this batch: displacement RMSE in metres over the loss horizon.
    pub loss: f64,
}

/// Losses of one epoch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    /// Epoch, from 1.
    pub epoch: usize,
    /// Training displacement RMSE over the loss horizon, metres (mean over the epoch's
    /// batches, weighted by their size, of the squared batch RMSE, square-rooted).
    pub train_rmse_m: f64,
    /// Validation displacement RMSE over the loss horizon after the epoch, metres.
    pub val_rmse_m: Option<f64>,
    /// Seconds since training started.
    pub elapsed_s: f64,
}

/// What [`train`] did and how well the model predicts held-out vehicles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// The configuration trained with.
    pub config: MnnConfig,
    /// The normalisation computed from the training vehicles.
    pub normalisation: Normalisation,
    /// Datasets trained on.
    pub data: Vec<DataFingerprint>,
    /// Training vehicles (all datasets).
    pub train_vehicles: usize,
    /// Validation vehicles (all datasets).
    pub val_vehicles: usize,
    /// Training start points drawn.
    pub train_samples: usize,
    /// Validation start points of the per-epoch validation loss.
    pub val_samples: usize,
    /// Per-epoch losses.
    pub epochs: Vec<EpochStats>,
    /// Seconds of training (without the final evaluation).
    pub train_s: f64,
    /// Seconds in all, with the final evaluation.
    pub elapsed_s: f64,
    /// Final RMSE at 1/2/3 s of the MNN and constant velocity on every row of the validation
    /// vehicles, pooled over the datasets (`None` without validation vehicles).
    pub validation: Option<EvalReport>,
    /// The same per dataset.
    pub validation_by_dataset: Vec<EvalReport>,
}

/// Start points of one set of tracks: normalised histories and recorded offsets.
struct Samples {
    hist: Vec<f32>,
    target: Vec<f32>,
    n: usize,
}

/// Draws at most `max` (0: all) start rows from `tracks` of each dataset that have `len`
/// recorded frames after them, and extracts their histories and targets.
fn samples(
    sets: &[(&Dataset, Vec<u32>)],
    cfg: &MnnConfig,
    norm: &Normalisation,
    len: usize,
    max: usize,
    rng: &mut StdRng,
) -> Result<Samples> {
    let mut candidates: Vec<(u32, u32)> = Vec::new();
    for (d, (ds, tracks)) in sets.iter().enumerate() {
        for &t in tracks {
            let r = track(ds, t)?.rows();
            candidates.extend((r.start..r.end.saturating_sub(len)).map(|r| (d as u32, r as u32)));
        }
    }
    if max > 0 && candidates.len() > max {
        candidates.partial_shuffle(rng, max);
        candidates.truncate(max);
        candidates.sort_unstable();
    }
    let n = candidates.len();
    let k = cfg.history;
    let mut hist = vec![0.0f32; n * k * 2];
    let mut target = vec![0.0f32; n * len * 2];
    hist.par_chunks_mut(k * 2).zip(target.par_chunks_mut(len * 2)).zip(&candidates).for_each(
        |((h, t), &(d, r))| {
            let ds = sets[d as usize].0;
            fill_history(ds, r as usize, k, norm, h);
            fill_target(ds, r as usize, len, t);
        },
    );
    Ok(Samples { hist, target, n })
}

impl Samples {
    fn tensors(&self, cfg: &MnnConfig, len: usize) -> Result<(Tensor, Tensor)> {
        let n = self.n as i64;
        Ok((
            Tensor::f_from_slice(&self.hist)?.f_view([n, cfg.history as i64, 2])?,
            Tensor::f_from_slice(&self.target)?.f_view([n, len as i64, 2])?,
        ))
    }
}

/// Displacement RMSE of `net` on `(hist, target)`, `[]` tensor (with autograd if enabled).
fn rmse_loss(net: &Net, hist: &Tensor, target: &Tensor, len: usize) -> Tensor {
    (net.offsets(hist, len) - target)
        .square()
        .sum_dim_intlist([2i64].as_slice(), false, Kind::Float)
        .mean(Kind::Float)
        .sqrt()
}

/// Trains an MNN on the training vehicles of `datasets` (each split by
/// [`split_by_vehicle`] with the configuration's fraction and seed) and evaluates it on their
/// validation vehicles. `progress` is called after every batch. Runs on the calling thread;
/// never call it from an async runtime.
///
/// The tensors are small (a batch × 32 neurons per step), so the run is bound by libtorch's
/// per-operation overhead, and intra-op threads only add synchronisation: on a busy 2-core
/// machine a run with libtorch's default threads took 14 times as long as with one
/// (208 s against 15 s). This function leaves the setting alone (it is process-wide); a
/// caller that trains the MNN may call `tch::set_num_threads(1)` first.
pub fn train(
    cfg: &MnnConfig,
    datasets: &[Dataset],
    progress: &mut dyn FnMut(&TrainProgress),
) -> Result<(MnnModel, TrainReport)> {
    cfg.validate()?;
    let started = Instant::now();
    if datasets.is_empty() {
        return Err(Error::invalid("mnn training data", "no dataset given"));
    }
    let splits: Vec<(Vec<u32>, Vec<u32>)> =
        datasets.iter().map(|ds| split_by_vehicle(ds, cfg.val_fraction, cfg.seed)).collect();
    let train_sets: Vec<(&Dataset, Vec<u32>)> =
        datasets.iter().zip(&splits).map(|(ds, s)| (ds, s.0.clone())).collect();
    let val_sets: Vec<(&Dataset, Vec<u32>)> =
        datasets.iter().zip(&splits).map(|(ds, s)| (ds, s.1.clone())).collect();
    let norm_sets: Vec<(&Dataset, &[u32])> =
        train_sets.iter().map(|(ds, t)| (*ds, t.as_slice())).collect();
    let norm = Normalisation::of(&norm_sets)?;

    let mut model = MnnModel::new(cfg, norm)?;
    model.data = datasets.iter().map(DataFingerprint::of).collect();
    let len = cfg.loss_horizon;
    let mut rng = StdRng::seed_from_u64(cfg.seed ^ 0x6d6e_6e5f_6461_7461);
    let train_s = samples(&train_sets, cfg, &norm, len, cfg.max_samples, &mut rng)?;
    if train_s.n == 0 {
        return Err(Error::invalid(
            "mnn training data",
            format!("no training vehicle has {len} frames recorded after a row"),
        ));
    }
    let val_s = samples(&val_sets, cfg, &norm, len, cfg.max_val_samples, &mut rng)?;
    let (train_hist, train_target) = train_s.tensors(cfg, len)?;
    let (val_hist, val_target) = val_s.tensors(cfg, len)?;

    let mut opt = nn::Adam::default().build(&model.vs, cfg.learning_rate)?;
    let batches = train_s.n.div_ceil(cfg.batch_size);
    let mut order: Vec<i64> = (0..train_s.n as i64).collect();
    let mut epochs = Vec::with_capacity(cfg.epochs);
    for epoch in 1..=cfg.epochs {
        order.shuffle(&mut rng);
        let (mut sq, mut count) = (0.0f64, 0usize);
        for (b, idx) in order.chunks(cfg.batch_size).enumerate() {
            let done = ((epoch - 1) * batches + b) as f64 / (cfg.epochs * batches).max(1) as f64;
            let cosine = 0.5 * (1.0 + (std::f64::consts::PI * done).cos());
            opt.set_lr(
                cfg.learning_rate
                    * (cfg.final_lr_fraction + (1.0 - cfg.final_lr_fraction) * cosine),
            );
            let idx_t = Tensor::from_slice(idx);
            let hist = train_hist.index_select(0, &idx_t);
            let target = train_target.index_select(0, &idx_t);
            let loss = rmse_loss(&model.net, &hist, &target, len);
            if cfg.grad_clip > 0.0 {
                opt.backward_step_clip_norm(&loss, cfg.grad_clip);
            } else {
                opt.backward_step(&loss);
            }
            let l = loss.f_double_value(&[])?;
            if !l.is_finite() {
                return Err(Error::invalid(
                    "mnn training",
                    format!(
                        "loss became {l} in epoch {epoch}, batch {}; lower the learning rate",
                        b + 1
                    ),
                ));
            }
            sq += l * l * idx.len() as f64;
            count += idx.len();
            progress(&TrainProgress { epoch, batch: b + 1, batches, loss: l });
        }
        let val_rmse_m = if val_s.n == 0 {
            None
        } else {
            Some(tch::no_grad(|| -> Result<f64> {
                let mut s = 0.0;
                for start in (0..val_s.n).step_by(BATCH_ROWS) {
                    let m = BATCH_ROWS.min(val_s.n - start) as i64;
                    let h = val_hist.narrow(0, start as i64, m);
                    let t = val_target.narrow(0, start as i64, m);
                    let l = rmse_loss(&model.net, &h, &t, len).f_double_value(&[])?;
                    s += l * l * m as f64;
                }
                Ok((s / val_s.n as f64).sqrt())
            })?)
        };
        model.step = epoch as u64;
        let stats = EpochStats {
            epoch,
            train_rmse_m: (sq / count.max(1) as f64).sqrt(),
            val_rmse_m,
            elapsed_s: started.elapsed().as_secs_f64(),
        };
        tracing::debug!(?stats, "mnn epoch");
        epochs.push(stats);
    }
    let train_secs = started.elapsed().as_secs_f64();

    let predictor = model.predictor()?;
    let mut by_dataset = Vec::new();
    for (ds, val) in &val_sets {
        if !val.is_empty() {
            by_dataset.push(evaluate_predictor(&predictor, ds, Some(val))?);
        }
    }
    let report = TrainReport {
        config: cfg.clone(),
        normalisation: norm,
        data: model.data.clone(),
        train_vehicles: train_sets.iter().map(|(_, t)| t.len()).sum(),
        val_vehicles: val_sets.iter().map(|(_, t)| t.len()).sum(),
        train_samples: train_s.n,
        val_samples: val_s.n,
        epochs,
        train_s: train_secs,
        elapsed_s: started.elapsed().as_secs_f64(),
        validation: EvalReport::pool(&by_dataset),
        validation_by_dataset: by_dataset,
    };
    Ok((model, report))
}
