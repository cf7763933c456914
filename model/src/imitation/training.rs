//! Training: evaluation passes without gradients, the pruning after the first epoch and the
//! cruise rule of the later epochs, and [`train`].

use std::collections::BTreeSet;
use std::time::Instant;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Tensor};

use super::net::{bce, init_weights, one_hot};
use super::report::{LATERAL_NAMES, LONGITUDINAL_NAMES};
use super::samples::grids_tensor;
use super::{
    EpochStats, HeadReport, ImitationConfig, ImitationModel, ImitationNet, ImitationReport,
    LATERAL_CLASSES, LONGITUDINAL_CLASSES, PruningStats, SampleSet,
};
use crate::encoder::NativeEncoder;
use crate::{Error, Result};

/// Samples per forward pass when evaluating (no gradients).
const EVAL_BATCH: usize = 1024;

// ---------------------------------------------------------------------------------------------
// Evaluation
// ---------------------------------------------------------------------------------------------

/// Loss and confusion matrices of a pass over some samples.
pub(super) struct Evaluation {
    loss: f64,
    samples: usize,
    lateral: [[u64; LATERAL_CLASSES]; LATERAL_CLASSES],
    longitudinal: [[u64; LONGITUDINAL_CLASSES]; LONGITUDINAL_CLASSES],
    /// Per sample (in `idx` order): both heads right.
    pub(super) correct: Vec<bool>,
}

impl Evaluation {
    pub(super) fn accuracy<const C: usize>(m: &[[u64; C]; C]) -> f64 {
        let total: u64 = m.iter().flatten().sum();
        let right: u64 = (0..C).map(|i| m[i][i]).sum();
        if total == 0 { 0.0 } else { right as f64 / total as f64 }
    }
}

pub(super) fn argmax_rows(t: &Tensor) -> Result<Vec<i64>> {
    Ok(Vec::<i64>::try_from(&t.f_argmax(1, false)?)?)
}

/// The loss of constant predictions `lat` / `lon` (class shares, clamped away from 0 and 1)
/// over every sample of `set`.
fn prior_loss(set: &SampleSet, lat: &[f64], lon: &[f64]) -> f64 {
    let head = |p: &[f64], truth: usize| {
        let sum: f64 = p
            .iter()
            .enumerate()
            .map(|(c, &q)| {
                let q = q.clamp(1e-7, 1.0 - 1e-7);
                if c == truth { -q.ln() } else { -(1.0 - q).ln() }
            })
            .sum();
        sum / p.len() as f64
    };
    let total: f64 = set
        .samples
        .iter()
        .map(|s| head(lat, s.target.lateral as usize) + head(lon, s.target.longitudinal as usize))
        .sum();
    total / set.len().max(1) as f64
}

/// Runs `net` over samples `idx` without gradients.
pub(super) fn evaluate(
    net: &ImitationNet,
    set: &SampleSet,
    idx: &[usize],
    device: Device,
) -> Result<Evaluation> {
    let mut ev = Evaluation {
        loss: 0.0,
        samples: idx.len(),
        lateral: [[0; LATERAL_CLASSES]; LATERAL_CLASSES],
        longitudinal: [[0; LONGITUDINAL_CLASSES]; LONGITUDINAL_CLASSES],
        correct: Vec::with_capacity(idx.len()),
    };
    let mut buf = Vec::new();
    let mut loss_sum = 0.0;
    // The encoder's native forward pass on the CPU (the weights do not move while this runs).
    let native = if device == Device::Cpu { NativeEncoder::of(&net.encoder)? } else { None };
    for chunk in idx.chunks(EVAL_BATCH) {
        set.decode_into(chunk, &mut buf)?;
        let (lat_t, lon_t) = one_hot(set, chunk)?;
        let (a, b) = net.logits_of_values(native.as_ref(), &buf, chunk.len(), device)?;
        let (a, b, loss) = tch::no_grad(|| -> Result<(Tensor, Tensor, f64)> {
            let loss = bce(&a, &b, &lat_t.f_to_device(device)?, &lon_t.f_to_device(device)?)?;
            Ok((a, b, loss.f_double_value(&[])?))
        })?;
        loss_sum += loss * chunk.len() as f64;
        let (pa, pb) = (argmax_rows(&a)?, argmax_rows(&b)?);
        for (k, &i) in chunk.iter().enumerate() {
            let s = &set.samples[i];
            let (ta, tb) = (s.target.lateral as usize, s.target.longitudinal as usize);
            let (qa, qb) = (pa[k] as usize, pb[k] as usize);
            if qa >= LATERAL_CLASSES || qb >= LONGITUDINAL_CLASSES {
                return Err(Error::invalid(
                    "prediction",
                    format!("class {qa} / {qb} out of range"),
                ));
            }
            ev.lateral[ta][qa] += 1;
            ev.longitudinal[tb][qb] += 1;
            ev.correct.push(ta == qa && tb == qb);
        }
    }
    ev.loss = if idx.is_empty() { 0.0 } else { loss_sum / idx.len() as f64 };
    Ok(ev)
}

// ---------------------------------------------------------------------------------------------
// Pruning
// ---------------------------------------------------------------------------------------------

/// The paper's step 2: the samples of `idx` that `correct` (aligned with `idx`) does not mark
/// as predicted right.
pub(super) fn drop_correct(idx: &[usize], correct: &[bool]) -> Vec<usize> {
    idx.iter().zip(correct).filter(|(_, c)| !**c).map(|(&i, _)| i).collect()
}

/// The 1-in-`every` cruise rule of the later epochs, with its counter `k_cruise` kept across
/// epochs.
#[derive(Debug, Clone)]
pub(super) struct CruiseSampler {
    every: u64,
    k_cruise: u64,
}

impl CruiseSampler {
    pub(super) fn new(every: usize) -> CruiseSampler {
        CruiseSampler { every: every.max(1) as u64, k_cruise: 0 }
    }

    /// The samples of `order` this epoch uses: every non-cruise one, and a cruise one when
    /// `k_cruise % every == 0` (the counter grows with every cruise sample met).
    pub(super) fn select(&mut self, set: &SampleSet, order: &[usize]) -> Vec<usize> {
        let mut out = Vec::with_capacity(order.len());
        for &i in order {
            if set.samples[i].is_cruise() {
                let keep = self.k_cruise.is_multiple_of(self.every);
                self.k_cruise += 1;
                if !keep {
                    continue;
                }
            }
            out.push(i);
        }
        out
    }
}
// ---------------------------------------------------------------------------------------------
// Training
// ---------------------------------------------------------------------------------------------

/// What [`train`] reports while it runs.
#[derive(Debug, Clone, PartialEq)]
pub enum TrainProgress {
    /// A gradient step.
    Batch {
        /// 1-based epoch.
        epoch: usize,
        /// Epochs in all.
        epochs: usize,
        /// 1-based batch of the epoch.
        batch: usize,
        /// Batches of the epoch.
        batches: usize,
        /// This batch's loss.
        loss: f64,
    },
    /// The pruning after epoch 1 is done.
    Pruned(PruningStats),
    /// An epoch is done (validated).
    Epoch(EpochStats),
}

/// Trains the imitation network on `train` and evaluates it on `val` (other vehicles: the two
/// sets must share no vehicle, and both must be in `cfg`'s grid mode and label source).
///
/// `cfg.max_samples` / `cfg.max_val_samples` cap the sets first (seeded subsets). Epoch 1 uses
/// every training sample, then the pruning of the module doc runs, then epochs 2.. use the
/// remaining samples with 1 in `cfg.cruise_keep_every` cruise samples. If pruning leaves
/// nothing, training stops there. Adam with `cfg.lr`, batches of `cfg.batch_size`, samples
/// shuffled each epoch by `cfg.seed`. libtorch runs with the calling thread's thread count
/// (`tch::set_num_threads`; one thread makes a run reproducible bit for bit).
pub fn train(
    cfg: &ImitationConfig,
    train: &SampleSet,
    val: &SampleSet,
    progress: &mut dyn FnMut(&TrainProgress),
) -> Result<(ImitationModel, ImitationReport)> {
    let started = Instant::now();
    cfg.validate()?;
    for (name, set) in [("training", train), ("validation", val)] {
        if set.mode() != cfg.grid_mode || set.source() != cfg.label_source {
            return Err(Error::invalid(
                "imitation samples",
                format!(
                    "the {name} set holds {} grids with {} labels; the config asks for {} grids with {} labels",
                    set.mode(),
                    set.source(),
                    cfg.grid_mode,
                    cfg.label_source
                ),
            ));
        }
        if set.is_empty() {
            return Err(Error::invalid("imitation samples", format!("the {name} set is empty")));
        }
    }
    // Vehicles by (window fingerprint, id): the sets may list their windows differently.
    let ids = |set: &SampleSet| -> BTreeSet<(String, u32)> {
        let name = |w: u16| {
            set.windows.get(w as usize).map_or_else(
                || format!("#{w}"),
                |x| format!("{} {}", x.data.window, x.data.fingerprint),
            )
        };
        set.vehicles().into_iter().map(|(w, v)| (name(w), v)).collect()
    };
    if let Some((w, v)) = ids(train).intersection(&ids(val)).next() {
        return Err(Error::invalid(
            "imitation samples",
            format!("vehicle {v} of window {w} is in both the training and the validation set"),
        ));
    }
    let capped = |set: &'_ SampleSet, max: Option<usize>, salt: u64| -> Option<SampleSet> {
        max.filter(|&m| set.len() > m).map(|m| set.subsample(m, cfg.seed ^ salt))
    };
    let (train_cap, val_cap) =
        (capped(train, cfg.max_samples, 0x7a11), capped(val, cfg.max_val_samples, 0x0a11));
    let train_set = train_cap.as_ref().unwrap_or(train);
    let val_set = val_cap.as_ref().unwrap_or(val);
    let (train_lat, train_lon) = train_set.class_counts();
    let n = train_set.len() as f64;
    let lat_prior: Vec<f64> = train_lat.iter().map(|&c| c as f64 / n).collect();
    let lon_prior: Vec<f64> = train_lon.iter().map(|&c| c as f64 / n).collect();

    let device = Device::Cpu;
    let vs = nn::VarStore::new(device);
    let net = ImitationNet::new(&vs.root(), cfg);
    init_weights(&vs, cfg.seed, Some((&lat_prior, &lon_prior)))?;
    let mut opt = nn::Adam::default().build(&vs, cfg.lr)?;
    let mut rng = StdRng::seed_from_u64(cfg.seed.wrapping_add(1));

    let val_idx: Vec<usize> = (0..val_set.len()).collect();
    let initial_val_loss = evaluate(&net, val_set, &val_idx, device)?.loss;
    let prior_val_loss = prior_loss(val_set, &lat_prior, &lon_prior);

    let mut pool: Vec<usize> = (0..train_set.len()).collect();
    let mut sampler = CruiseSampler::new(cfg.cruise_keep_every);
    let mut epochs = Vec::with_capacity(cfg.epochs);
    let mut pruning = None;
    let mut buf = Vec::new();
    let mut last = None;
    for epoch in 1..=cfg.epochs {
        let t0 = Instant::now();
        if epoch == 2 {
            let before = pool.len();
            if cfg.prune_correct {
                let ev = evaluate(&net, train_set, &pool, device)?;
                pool = drop_correct(&pool, &ev.correct);
            }
            let p = PruningStats {
                before,
                removed: before - pool.len(),
                after: pool.len(),
                cruise_after: pool.iter().filter(|&&i| train_set.samples[i].is_cruise()).count(),
            };
            progress(&TrainProgress::Pruned(p.clone()));
            pruning = Some(p);
        }
        let mut order = pool.clone();
        order.shuffle(&mut rng);
        let used = if epoch == 1 { order } else { sampler.select(train_set, &order) };
        if used.is_empty() {
            tracing::info!(epoch, "imitation: no training samples left after pruning; stopping");
            break;
        }
        let cruise_samples = used.iter().filter(|&&i| train_set.samples[i].is_cruise()).count();
        let batches = used.len().div_ceil(cfg.batch_size);
        let mut loss_sum = 0.0;
        for (b, chunk) in used.chunks(cfg.batch_size).enumerate() {
            train_set.decode_into(chunk, &mut buf)?;
            let x = grids_tensor(&buf, chunk.len())?.f_to_device(device)?;
            let (lat_t, lon_t) = one_hot(train_set, chunk)?;
            let loss = net.loss(&x, &lat_t.f_to_device(device)?, &lon_t.f_to_device(device)?)?;
            opt.zero_grad();
            loss.f_backward()?;
            opt.step();
            let l = loss.f_double_value(&[])?;
            if !l.is_finite() {
                return Err(Error::invalid(
                    "imitation training",
                    format!("loss {l} at epoch {epoch}, batch {}", b + 1),
                ));
            }
            loss_sum += l * chunk.len() as f64;
            progress(&TrainProgress::Batch {
                epoch,
                epochs: cfg.epochs,
                batch: b + 1,
                batches,
                loss: l,
            });
        }
        let ev = evaluate(&net, val_set, &val_idx, device)?;
        let stats = EpochStats {
            epoch,
            samples: used.len(),
            cruise_samples,
            train_loss: loss_sum / used.len() as f64,
            val_loss: ev.loss,
            val_lateral_accuracy: Evaluation::accuracy(&ev.lateral),
            val_longitudinal_accuracy: Evaluation::accuracy(&ev.longitudinal),
            seconds: t0.elapsed().as_secs_f64(),
        };
        tracing::debug!(?stats, "imitation epoch");
        progress(&TrainProgress::Epoch(stats.clone()));
        epochs.push(stats);
        last = Some(ev);
    }

    let ev = match last {
        Some(ev) => ev,
        None => evaluate(&net, val_set, &val_idx, device)?,
    };
    let joint = ev.correct.iter().filter(|c| **c).count() as f64 / ev.samples.max(1) as f64;
    let report = ImitationReport {
        config: cfg.clone(),
        data: train_set.windows().to_vec(),
        train_samples: train_set.len(),
        val_samples: val_set.len(),
        train_vehicles: train_set.vehicles().len(),
        val_vehicles: val_set.vehicles().len(),
        initial_val_loss,
        prior_val_loss,
        epochs,
        pruning,
        lateral: HeadReport::new(LATERAL_NAMES, &ev.lateral, &train_lat),
        longitudinal: HeadReport::new(LONGITUDINAL_NAMES, &ev.longitudinal, &train_lon),
        joint_accuracy: joint,
        seconds: started.elapsed().as_secs_f64(),
    };
    let native = NativeEncoder::of(&net.encoder)?;
    let model = ImitationModel {
        vs,
        net,
        cfg: cfg.clone(),
        data: train_set.windows().iter().map(|w| w.data.clone()).collect(),
        epochs: report.epochs.len() as u64,
        native,
    };
    Ok((model, report))
}
