//! Evaluation against constant velocity: [`EvalReport`], [`evaluate`] and
//! [`evaluate_predictor`].

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use pmp_common::ngsim::Dataset;
use pmp_common::predict::{BATCH_ROWS, ConstantVelocity, HORIZON, Predictor};
use pmp_common::units::DT;

use super::inputs::track;
use super::{EVAL_HORIZONS, MnnModel, MnnPredictor};
use crate::Result;

/// RMSE in metres at 1, 2 and 3 s of the MNN and of constant velocity on the same rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Dataset names (several when pooled).
    pub datasets: Vec<String>,
    /// Vehicles evaluated.
    pub vehicles: usize,
    /// Horizons, seconds (`EVAL_HORIZONS` frames).
    pub horizons_s: [f64; 3],
    /// Rows counted at each horizon (those with a recorded position that far ahead).
    pub counts: [u64; 3],
    /// MNN displacement RMSE, metres (NaN serialised as `null` where no row counts).
    pub mnn_rmse_m: [f64; 3],
    /// [`ConstantVelocity::default`] displacement RMSE on the same rows, metres.
    pub cv_rmse_m: [f64; 3],
    /// The constant-velocity baseline's id.
    pub cv_id: String,
    /// The MNN's id ([`Predictor::id`]).
    pub model_id: String,
}

impl EvalReport {
    /// Whether the MNN is strictly better than constant velocity at every horizon.
    pub fn mnn_beats_cv(&self) -> bool {
        self.mnn_rmse_m.iter().zip(&self.cv_rmse_m).all(|(m, c)| m < c)
    }

    /// One report over the rows of all `reports` (errors pooled, not averaged).
    pub fn pool(reports: &[EvalReport]) -> Option<EvalReport> {
        let first = reports.first()?;
        let mut out = first.clone();
        out.datasets = reports.iter().flat_map(|r| r.datasets.clone()).collect();
        out.vehicles = reports.iter().map(|r| r.vehicles).sum();
        for h in 0..3 {
            let count: u64 = reports.iter().map(|r| r.counts[h]).sum();
            let pooled = |f: &dyn Fn(&EvalReport) -> f64| {
                let s: f64 = reports
                    .iter()
                    .filter(|r| r.counts[h] > 0)
                    .map(|r| f(r).powi(2) * r.counts[h] as f64)
                    .sum();
                if count == 0 { f64::NAN } else { (s / count as f64).sqrt() }
            };
            out.mnn_rmse_m[h] = pooled(&|r| r.mnn_rmse_m[h]);
            out.cv_rmse_m[h] = pooled(&|r| r.cv_rmse_m[h]);
            out.counts[h] = count;
        }
        Some(out)
    }
}

impl std::fmt::Display for EvalReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({} vehicles): RMSE m", self.datasets.join(", "), self.vehicles)?;
        for h in 0..3 {
            write!(
                f,
                "{} {} s MNN {:.3} CV {:.3}",
                if h == 0 { "" } else { ";" },
                self.horizons_s[h],
                self.mnn_rmse_m[h],
                self.cv_rmse_m[h]
            )?;
        }
        Ok(())
    }
}

/// Sums of squared displacement errors and counts at the [`EVAL_HORIZONS`].
type ErrorSums = ([f64; 3], [u64; 3]);

/// Squared-error sums of `p` over `rows` of `ds` at the [`EVAL_HORIZONS`] (a row counts at a
/// horizon when its track is recorded that far ahead), predicted in parallel batches.
fn error_sums(ds: &Dataset, rows: &[u32], p: &dyn Predictor) -> Result<ErrorSums> {
    rows.par_chunks(BATCH_ROWS)
        .map(|chunk| -> Result<ErrorSums> {
            let mut out = vec![[0.0f32; 2]; chunk.len() * HORIZON];
            p.predict(ds, chunk, &mut out)?;
            let (mut sums, mut counts) = ([0.0; 3], [0; 3]);
            for (&r, pred) in chunk.iter().zip(out.chunks_exact(HORIZON)) {
                let r = r as usize;
                let end = ds.tracks[ds.track_of_row[r] as usize].rows().end;
                for (h, &tau) in EVAL_HORIZONS.iter().enumerate() {
                    if r + tau < end {
                        let [dx, dy] = pred[tau - 1];
                        let ex = f64::from(ds.x[r]) + f64::from(dx) - f64::from(ds.x[r + tau]);
                        let ey = f64::from(ds.y[r]) + f64::from(dy) - f64::from(ds.y[r + tau]);
                        sums[h] += ex * ex + ey * ey;
                        counts[h] += 1;
                    }
                }
            }
            Ok((sums, counts))
        })
        .try_reduce(
            || ([0.0; 3], [0; 3]),
            |(mut s, mut c), (s2, c2)| {
                for h in 0..3 {
                    s[h] += s2[h];
                    c[h] += c2[h];
                }
                Ok((s, c))
            },
        )
}

/// RMSE of the MNN and of [`ConstantVelocity::default`] at 1, 2 and 3 s on the rows of
/// `tracks` (indices into `ds.tracks`; `None`: every track), the same rows for both. Rows
/// count as in [`pmp_common::predict::rmse_by_horizon`], without the cache's centimetre
/// rounding.
pub fn evaluate(model: &MnnModel, ds: &Dataset, tracks: Option<&[u32]>) -> Result<EvalReport> {
    evaluate_predictor(&model.predictor()?, ds, tracks)
}

/// [`evaluate`] with a ready predictor (saves copying the weights once per call).
pub fn evaluate_predictor(
    mnn: &MnnPredictor,
    ds: &Dataset,
    tracks: Option<&[u32]>,
) -> Result<EvalReport> {
    let all: Vec<u32>;
    let tracks = match tracks {
        Some(t) => t,
        None => {
            all = (0..ds.tracks.len() as u32).collect();
            &all
        }
    };
    let mut rows = Vec::new();
    for &t in tracks {
        let tr = track(ds, t)?;
        // Rows without a recorded position 1 s ahead count at no horizon.
        let r = tr.rows();
        rows.extend((r.start..r.end.saturating_sub(EVAL_HORIZONS[0])).map(|r| r as u32));
    }
    let cv = ConstantVelocity::default();
    let (ms, counts) = error_sums(ds, &rows, mnn)?;
    let (cs, _) = error_sums(ds, &rows, &cv)?;
    let rmse = |s: [f64; 3]| {
        std::array::from_fn(|h| {
            if counts[h] == 0 { f64::NAN } else { (s[h] / counts[h] as f64).sqrt() }
        })
    };
    Ok(EvalReport {
        datasets: vec![ds.name.clone()],
        vehicles: tracks.len(),
        horizons_s: EVAL_HORIZONS.map(|t| t as f64 * DT),
        counts,
        mnn_rmse_m: rmse(ms),
        cv_rmse_m: rmse(cs),
        cv_id: cv.id(),
        model_id: mnn.id(),
    })
}
