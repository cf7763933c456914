//! A linear probe of the frozen encoder: how much of what a Q head needs can be read off the
//! embedding by a linear map. The DDQN freezes this encoder, so what it does not carry the
//! planner never sees (unless the ego state carries it).
//!
//! For samples of one window (the grid each recorded vehicle saw, as the imitation network is
//! trained on), ridge regressions from the embedding (plus a constant) are fitted on 80 % of
//! the vehicles and scored on the other 20 %:
//!
//! - the rule-based lateral and longitudinal decisions, one-hot, read by the argmax: accuracy
//!   against the majority class of the training vehicles;
//! - the vehicle's lateral offset from its lane centre, its speed, and the front-to-front gap
//!   to the nearest vehicle ahead in its lane (within 100 m; 100 m when none): R² on the held-out
//!   vehicles (0 is the training mean's).
//!
//! Each probe is run on the trained encoder and on an untrained one of the same architecture
//! (the initial weights of another seed): random convolutional features already carry much of
//! a grid's content, so the untrained column is the baseline the training must beat.

use serde::Serialize;
use tch::nn::Module;
use tch::{Kind, Tensor};

use pmp_common::env::Scenario;
use pmp_common::units::LANE_WIDTH_M;

use super::{ImitationConfig, ImitationModel, LATERAL_CLASSES, LONGITUDINAL_CLASSES, SampleSet};
use crate::Result;

/// Gap used when no vehicle is ahead in the lane within reach, metres.
const NO_LEADER_GAP_M: f32 = 100.0;

/// One probed quantity.
#[derive(Debug, Clone, Serialize)]
pub struct ProbeRow {
    /// What is read off the embedding.
    pub quantity: &'static str,
    /// `accuracy` (share of held-out samples) or `r2`.
    pub metric: &'static str,
    /// With the trained encoder.
    pub trained: f64,
    /// With an untrained encoder of the same architecture.
    pub untrained: f64,
    /// Without the embedding: the majority class (accuracy) or the training mean (R² = 0).
    pub baseline: f64,
}

/// What [`probe`] measured.
#[derive(Debug, Clone, Serialize)]
pub struct ProbeReport {
    /// The window probed.
    pub window: String,
    /// Samples of the fitting vehicles.
    pub train_samples: usize,
    /// Samples of the held-out vehicles.
    pub test_samples: usize,
    /// One row per quantity.
    pub rows: Vec<ProbeRow>,
    /// The scale of the trained encoder's embedding on the probed samples: what the DDQN's
    /// head sees beside the ego state, whose values are of order 1.
    pub embedding: EmbeddingScale,
}

/// Scale statistics of an embedding `[N, E]`.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct EmbeddingScale {
    /// Mean over samples of the embedding's L2 norm.
    pub mean_norm: f64,
    /// Mean over units of each unit's mean value.
    pub mean_value: f64,
    /// Mean over units of each unit's standard deviation over the samples.
    pub mean_unit_std: f64,
    /// Largest standard deviation of one unit.
    pub max_unit_std: f64,
    /// Units whose value never changes over the samples (dead ReLUs).
    pub constant_units: usize,
}

impl EmbeddingScale {
    /// The statistics of `z` (`[N, E]`, rows are samples).
    fn of(z: &Tensor) -> Result<EmbeddingScale> {
        let z = z.f_to_kind(Kind::Double)?;
        let mean_norm = z.f_square()?.f_sum_dim_intlist(1, false, Kind::Double)?.f_sqrt()?;
        let unit_mean = z.f_mean_dim(0, false, Kind::Double)?;
        let unit_std = z.f_std_dim(0, false, false)?;
        let stds: Vec<f64> = Vec::<f64>::try_from(&unit_std)?;
        Ok(EmbeddingScale {
            mean_norm: mean_norm.f_mean(Kind::Double)?.f_double_value(&[])?,
            mean_value: unit_mean.f_mean(Kind::Double)?.f_double_value(&[])?,
            mean_unit_std: unit_std.f_mean(Kind::Double)?.f_double_value(&[])?,
            max_unit_std: stds.iter().copied().fold(0.0, f64::max),
            constant_units: stds.iter().filter(|&&s| s < 1e-9).count(),
        })
    }
}

/// Per-sample targets: lateral class, longitudinal class, lane offset, speed, gap.
struct Targets {
    lateral: Vec<i64>,
    longitudinal: Vec<i64>,
    continuous: [Vec<f32>; 3],
}

const CONTINUOUS: [&str; 3] =
    ["lateral offset in the lane (m)", "speed (m/s)", "gap to the leader (m)"];

fn targets(sc: &Scenario, set: &SampleSet) -> Targets {
    let ds = &sc.ds;
    let half_lane = (LANE_WIDTH_M / 2.0) as f32;
    let mut t = Targets {
        lateral: Vec::with_capacity(set.len()),
        longitudinal: Vec::with_capacity(set.len()),
        continuous: [Vec::new(), Vec::new(), Vec::new()],
    };
    for s in set.samples() {
        let row = s.row as usize;
        t.lateral.push(s.target.lateral as i64);
        t.longitudinal.push(s.target.longitudinal as i64);
        let (x, y) = (ds.x[row], ds.y[row]);
        let centre = (f32::from(ds.lane[row].max(1)) - 0.5) * LANE_WIDTH_M as f32;
        t.continuous[0].push(x - centre);
        t.continuous[1].push(ds.speed[row]);
        let ti = ds.track_of_row[row] as usize;
        let track = &ds.tracks[ti];
        let frame = track.first_frame + (s.row - track.offset);
        let gap = ds
            .near(frame, y + NO_LEADER_GAP_M / 2.0, NO_LEADER_GAP_M / 2.0)
            .iter()
            .filter(|o| o.track as usize != ti && o.y > y && (o.x - x).abs() < half_lane)
            .map(|o| o.y - y)
            .fold(NO_LEADER_GAP_M, f32::min);
        t.continuous[2].push(gap);
    }
    t
}

/// The embeddings of `set` under `model`'s encoder, `[N, E + 1]` in f64 with a constant
/// column.
fn features(model: &ImitationModel, set: &SampleSet) -> Result<Tensor> {
    const BATCH: usize = 1024;
    let mut parts = Vec::new();
    let idx: Vec<usize> = (0..set.len()).collect();
    for chunk in idx.chunks(BATCH) {
        let grids = set.batch_tensor(chunk)?;
        let z = tch::no_grad(|| model.net().encoder.forward(&grids));
        parts.push(z.to_kind(Kind::Double));
    }
    let z = Tensor::f_cat(&parts, 0)?;
    let ones = Tensor::f_ones([z.size()[0], 1], (Kind::Double, z.device()))?;
    Ok(Tensor::f_cat(&[z, ones], 1)?)
}

/// Ridge regression `x → y` (`y` `[N, K]`): the weights `[E + 1, K]`.
fn ridge(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let xtx = x.f_tr()?.f_mm(x)?;
    let e = xtx.size()[0];
    // A small ridge, relative to the features' scale, keeps the solve well posed when
    // embedding units are dead (ReLU) or collinear.
    let scale = xtx.f_diagonal(0, 0, 1)?.f_mean(Kind::Double)?.f_double_value(&[])?.max(1e-12);
    let reg = Tensor::f_eye(e, (Kind::Double, x.device()))?.f_mul_scalar(1e-3 * scale)?;
    let xty = x.f_tr()?.f_mm(y)?;
    Ok(Tensor::f_linalg_solve(&xtx.f_add(&reg)?, &xty, true)?)
}

fn one_hot(classes: &[i64], k: usize) -> Result<Tensor> {
    let mut v = vec![0f64; classes.len() * k];
    for (i, &c) in classes.iter().enumerate() {
        v[i * k + c as usize] = 1.0;
    }
    Ok(Tensor::f_from_slice(&v)?.f_view([classes.len() as i64, k as i64])?)
}

fn column(v: &[f32]) -> Result<Tensor> {
    let v: Vec<f64> = v.iter().map(|&x| f64::from(x)).collect();
    Ok(Tensor::f_from_slice(&v)?.f_view([v.len() as i64, 1])?)
}

/// Accuracy of the argmax of a one-hot regression, and the majority class's.
fn classify(
    (xa, xb): (&Tensor, &Tensor),
    (ya, yb): (&[i64], &[i64]),
    k: usize,
) -> Result<(f64, f64)> {
    let w = ridge(xa, &one_hot(ya, k)?)?;
    let pred: Vec<i64> = Vec::<i64>::try_from(xb.f_mm(&w)?.f_argmax(1, false)?)?;
    let hit = pred.iter().zip(yb).filter(|(p, y)| p == y).count();
    let mut counts = vec![0usize; k];
    for &c in ya {
        counts[c as usize] += 1;
    }
    let majority = counts.iter().enumerate().max_by_key(|(_, n)| **n).map_or(0, |(c, _)| c);
    let base = yb.iter().filter(|&&y| y as usize == majority).count();
    let n = yb.len().max(1) as f64;
    Ok((hit as f64 / n, base as f64 / n))
}

/// R² on the held-out samples of a linear regression fitted on the others.
fn regress((xa, xb): (&Tensor, &Tensor), (ya, yb): (&[f32], &[f32])) -> Result<f64> {
    let w = ridge(xa, &column(ya)?)?;
    let pred: Vec<f64> = Vec::<f64>::try_from(xb.f_mm(&w)?.f_view([-1])?)?;
    let mean = ya.iter().map(|&v| f64::from(v)).sum::<f64>() / ya.len().max(1) as f64;
    let (mut sse, mut sst) = (0.0, 0.0);
    for (p, &y) in pred.iter().zip(yb) {
        let y = f64::from(y);
        sse += (y - p).powi(2);
        sst += (y - mean).powi(2);
    }
    Ok(if sst > 0.0 { 1.0 - sse / sst } else { 0.0 })
}

/// Probes `model`'s encoder on at most `max_samples` samples of `sc` (drawn with `seed`,
/// split by vehicle).
pub fn probe(
    model: &ImitationModel,
    sc: &Scenario,
    max_samples: usize,
    seed: u64,
) -> Result<ProbeReport> {
    let spec = model.config().sample_spec();
    let tracks: Vec<u32> = (0..sc.ds.tracks.len() as u32).collect();
    let set = SampleSet::from_scenario(sc, &tracks, &spec)?.subsample(max_samples, seed);
    let (train, test) = set.split_by_vehicle(0.2, seed)?;
    let untrained = ImitationModel::new(&ImitationConfig {
        seed: model.config().seed.wrapping_add(1_000_003),
        ..model.config().clone()
    })?;
    let (ta, tb) = (targets(sc, &train), targets(sc, &test));
    let mut rows: Vec<ProbeRow> = Vec::new();
    let mut embedding = EmbeddingScale::default();
    let mut add = |m: &ImitationModel, first: bool| -> Result<()> {
        let (xa, xb) = (features(m, &train)?, features(m, &test)?);
        if first {
            let e = xa.size()[1] - 1;
            embedding = EmbeddingScale::of(&xa.f_narrow(1, 0, e)?)?;
        }
        let lat = classify((&xa, &xb), (&ta.lateral, &tb.lateral), LATERAL_CLASSES)?;
        let lon = classify((&xa, &xb), (&ta.longitudinal, &tb.longitudinal), LONGITUDINAL_CLASSES)?;
        let mut values = vec![(lat.0, lat.1), (lon.0, lon.1)];
        for k in 0..CONTINUOUS.len() {
            values.push((regress((&xa, &xb), (&ta.continuous[k], &tb.continuous[k]))?, 0.0));
        }
        let names = ["lateral decision", "longitudinal decision"].into_iter().chain(CONTINUOUS);
        for (i, (name, (v, base))) in names.zip(values).enumerate() {
            if first {
                let metric = if i < 2 { "accuracy" } else { "r2" };
                rows.push(ProbeRow {
                    quantity: name,
                    metric,
                    trained: v,
                    untrained: 0.0,
                    baseline: base,
                });
            } else {
                rows[i].untrained = v;
            }
        }
        Ok(())
    };
    add(model, true)?;
    add(&untrained, false)?;
    Ok(ProbeReport {
        window: sc.ds.name.clone(),
        train_samples: train.len(),
        test_samples: test.len(),
        rows,
        embedding,
    })
}

impl ProbeReport {
    /// The report as a text table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "linear probe of the encoder on {} ({} fitting samples, {} held-out)\n",
            self.window, self.train_samples, self.test_samples
        );
        s.push_str(&format!(
            "  {:<34} {:>9} {:>10} {:>10} {:>10}\n",
            "quantity", "metric", "trained", "untrained", "baseline"
        ));
        for r in &self.rows {
            s.push_str(&format!(
                "  {:<34} {:>9} {:>10.3} {:>10.3} {:>10.3}\n",
                r.quantity, r.metric, r.trained, r.untrained, r.baseline
            ));
        }
        let e = &self.embedding;
        s.push_str(&format!(
            "  embedding: mean norm {:.3}, mean unit value {:.3}, unit std mean {:.3} (largest {:.3}), {} constant units\n",
            e.mean_norm, e.mean_value, e.mean_unit_std, e.max_unit_std, e.constant_units
        ));
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrix(rows: &[[f64; 3]]) -> Tensor {
        let v: Vec<f64> = rows.iter().flatten().copied().collect();
        Tensor::from_slice(&v).view([rows.len() as i64, 3])
    }

    #[test]
    fn ridge_recovers_a_linear_map_and_a_separable_class() {
        // Features (a, b, 1); y = 2a − b + 3 exactly.
        let rows: Vec<[f64; 3]> =
            (0..40).map(|i| [f64::from(i % 7), f64::from((i * 3) % 11), 1.0]).collect();
        let y: Vec<f32> = rows.iter().map(|r| (2.0 * r[0] - r[1] + 3.0) as f32).collect();
        let x = matrix(&rows);
        let r2 = regress((&x, &x), (&y, &y)).unwrap();
        assert!(r2 > 0.999, "R² {r2}");
        // Class = which of a < 2, 2 ≤ a < 5, a ≥ 5: one-hot least squares reads it off a
        // one-hot-like encoding of the same rows.
        let classes: Vec<i64> = rows
            .iter()
            .map(|r| {
                if r[0] < 2.0 {
                    0
                } else if r[0] < 5.0 {
                    1
                } else {
                    2
                }
            })
            .collect();
        let enc: Vec<[f64; 3]> = classes
            .iter()
            .map(|&c| [f64::from(u8::from(c == 0)), f64::from(u8::from(c == 1)), 1.0])
            .collect();
        let xe = matrix(&enc);
        let (acc, base) = classify((&xe, &xe), (&classes, &classes), 3).unwrap();
        assert_eq!(acc, 1.0);
        assert!(base < 1.0 && base > 0.3, "majority {base}");
    }

    #[test]
    fn embedding_scale_reads_norms_spreads_and_dead_units() {
        // Two samples of three units; units 0 and 2 never change.
        let z = matrix(&[[3.0, 0.0, 1.0], [3.0, 4.0, 1.0]]);
        let e = EmbeddingScale::of(&z).unwrap();
        let norms = [10f64.sqrt(), 26f64.sqrt()];
        assert!((e.mean_norm - (norms[0] + norms[1]) / 2.0).abs() < 1e-9, "{e:?}");
        assert!((e.mean_value - (3.0 + 2.0 + 1.0) / 3.0).abs() < 1e-9, "{e:?}");
        // Population standard deviations: 0, 2, 0.
        assert!((e.mean_unit_std - 2.0 / 3.0).abs() < 1e-9, "{e:?}");
        assert!((e.max_unit_std - 2.0).abs() < 1e-9, "{e:?}");
        assert_eq!(e.constant_units, 2);
    }
}
