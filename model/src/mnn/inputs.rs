//! What the network reads: the [`Normalisation`] of the increments, and per row the padded
//! history of normalised increments and the recorded offsets ahead.

use serde::{Deserialize, Serialize};

use pmp_common::ngsim::Dataset;

use crate::{Error, Result};

/// Per-axis statistics of the training increments (metres per frame): the network sees
/// `(Δ − mean) / std` and its outputs are mapped back by `Δ = y · std + mean`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// Mean `(Δx, Δy)`, metres per frame.
    pub mean: [f32; 2],
    /// Standard deviation `(Δx, Δy)`, metres per frame (positive).
    pub std: [f32; 2],
}

impl Normalisation {
    /// Statistics of every increment of the `tracks` (indices into `ds.tracks`) of each
    /// dataset. The standard deviation is floored at 1 mm per frame.
    pub fn of(sets: &[(&Dataset, &[u32])]) -> Result<Normalisation> {
        let (mut n, mut sum, mut sq) = (0u64, [0.0f64; 2], [0.0f64; 2]);
        for (ds, tracks) in sets {
            for &t in *tracks {
                let tr = track(ds, t)?;
                let rows = tr.rows();
                for r in rows.start + 1..rows.end {
                    let d = [
                        f64::from(ds.x[r]) - f64::from(ds.x[r - 1]),
                        f64::from(ds.y[r]) - f64::from(ds.y[r - 1]),
                    ];
                    for a in 0..2 {
                        sum[a] += d[a];
                        sq[a] += d[a] * d[a];
                    }
                    n += 1;
                }
            }
        }
        if n < 2 {
            return Err(Error::invalid(
                "mnn training data",
                format!("{n} position increments; at least 2 are needed"),
            ));
        }
        let nf = n as f64;
        let mean = [sum[0] / nf, sum[1] / nf];
        let std = [0, 1].map(|a| ((sq[a] / nf - mean[a] * mean[a]).max(0.0)).sqrt().max(1e-3));
        Normalisation { mean: mean.map(|m| m as f32), std: std.map(|s| s as f32) }.checked()
    }

    pub(super) fn checked(self) -> Result<Normalisation> {
        let ok = self.mean.iter().all(|m| m.is_finite())
            && self.std.iter().all(|s| s.is_finite() && *s > 0.0);
        if ok {
            Ok(self)
        } else {
            Err(Error::invalid(
                "mnn normalisation",
                format!("mean {:?}, std {:?}: must be finite with std > 0", self.mean, self.std),
            ))
        }
    }
}

/// The track of index `t`, or an error naming it.
pub(super) fn track(ds: &Dataset, t: u32) -> Result<&pmp_common::ngsim::Track> {
    ds.tracks.get(t as usize).ok_or_else(|| {
        Error::invalid(
            "track index",
            format!("{t} is outside dataset `{}` ({} tracks)", ds.name, ds.tracks.len()),
        )
    })
}

/// Writes the `history` normalised increments ending at row `r` to `dst` (`history × 2`,
/// oldest first), padded at a track start as the module documentation says
/// ([`pmp_common::predict::mnn::fill_history`]).
pub(super) fn fill_history(
    ds: &Dataset,
    r: usize,
    history: usize,
    norm: &Normalisation,
    dst: &mut [f32],
) {
    pmp_common::predict::mnn::fill_history(ds, r, history, norm.mean, norm.std, dst);
}

/// Writes the recorded offsets of rows `r + 1 ..= r + len` relative to row `r` to `dst`
/// (`len × 2`). The caller guarantees the rows exist in the same track.
pub(super) fn fill_target(ds: &Dataset, r: usize, len: usize, dst: &mut [f32]) {
    for k in 0..len {
        dst[2 * k] = (f64::from(ds.x[r + 1 + k]) - f64::from(ds.x[r])) as f32;
        dst[2 * k + 1] = (f64::from(ds.y[r + 1 + k]) - f64::from(ds.y[r])) as f32;
    }
}
