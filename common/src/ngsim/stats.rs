//! Summaries of a window: sizes, lanes, time span and the paper's velocity table.

use std::collections::BTreeMap;

use serde::Serialize;

use super::Dataset;

/// Mean, spread and quartiles of a quantity (the paper's Table "vehicle velocities").
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Distribution {
    /// Arithmetic mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
    /// 25th percentile.
    pub p25: f64,
    /// Median.
    pub p50: f64,
    /// 75th percentile.
    pub p75: f64,
}

impl Distribution {
    /// The distribution of `values` (linear interpolation between order statistics).
    pub fn of(values: &[f32]) -> Distribution {
        if values.is_empty() {
            return Distribution::default();
        }
        let n = values.len();
        let ranks_of = |p: f64| {
            let pos = p * (n - 1) as f64;
            (pos.floor() as usize, pos.ceil() as usize, pos - pos.floor())
        };
        let qs = [ranks_of(0.25), ranks_of(0.5), ranks_of(0.75)];
        let ranks: Vec<usize> = qs.iter().flat_map(|q| [q.0, q.1]).collect();
        let ((mean, var), found) = rayon::join(
            || {
                let n = n as f64;
                let mean = values.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
                let var = values.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / n;
                (mean, var)
            },
            || order_statistics(values, &ranks),
        );
        let q = |i: usize, (_, _, w): (usize, usize, f64)| {
            found[2 * i] * (1.0 - w) + found[2 * i + 1] * w
        };
        let (p25, p50, p75) = (q(0, qs[0]), q(1, qs[1]), q(2, qs[2]));
        Distribution { mean, std: var.sqrt(), p25, p50, p75 }
    }
}

/// An unsigned key of `v` that orders like [`f32::total_cmp`].
#[inline]
fn order_key(v: f32) -> u32 {
    let b = v.to_bits();
    if b >> 31 == 1 { !b } else { b | 1 << 31 }
}

/// The values of ranks `ranks` (0-based, in sorted order by [`f32::total_cmp`]; each below
/// `values.len()`) of `values`, by a two-pass radix selection: one pass counts the values by
/// the top 16 bits of their order key, a second collects the few buckets that hold the ranks,
/// which are then sorted. Exact, and without copying the whole input.
fn order_statistics(values: &[f32], ranks: &[usize]) -> Vec<f64> {
    const SHIFT: u32 = 16;
    let mut counts = vec![0u32; 1 << (32 - SHIFT)];
    for &v in values {
        counts[(order_key(v) >> SHIFT) as usize] += 1;
    }
    // The bucket of each rank, and the rank's position inside it.
    let mut wanted: Vec<(usize, usize)> = Vec::with_capacity(ranks.len());
    for &r in ranks {
        let mut before = 0usize;
        let mut bucket = counts.len() - 1;
        for (b, &c) in counts.iter().enumerate() {
            if before + c as usize > r {
                bucket = b;
                break;
            }
            before += c as usize;
        }
        wanted.push((bucket, r - before));
    }
    let mut buckets: Vec<usize> = wanted.iter().map(|w| w.0).collect();
    buckets.sort_unstable();
    buckets.dedup();
    let mut members: Vec<Vec<f32>> =
        buckets.iter().map(|&b| Vec::with_capacity(counts[b] as usize)).collect();
    for &v in values {
        let b = (order_key(v) >> SHIFT) as usize;
        if let Ok(i) = buckets.binary_search(&b) {
            members[i].push(v);
        }
    }
    for m in &mut members {
        m.sort_unstable_by(f32::total_cmp);
    }
    wanted
        .iter()
        .map(|&(b, k)| {
            let i = buckets.binary_search(&b).unwrap_or(0);
            members[i].get(k).map_or(f64::NAN, |&v| f64::from(v))
        })
        .collect()
}

/// What `pmp data inspect` reports for one window.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Window name.
    pub window: String,
    /// Site.
    pub location: String,
    /// Rows kept.
    pub rows: usize,
    /// Vehicles (tracks).
    pub vehicles: usize,
    /// Frames spanned.
    pub frames: u32,
    /// First and last frame id.
    pub frame_range: (u32, u32),
    /// Rows per `Lane_ID`.
    pub lanes: BTreeMap<u8, usize>,
    /// Local clock time of the first and last frame (`HH:MM:SS.s`).
    pub time_span: (String, String),
    /// Duration in seconds.
    pub duration_s: f64,
    /// Recorded speed (`v_Vel`), m/s.
    pub velocity: Distribution,
}

/// Local clock time of an epoch millisecond at a site.
pub fn clock(ds: &Dataset, epoch_ms: i64) -> String {
    let ms = epoch_ms - ds.location.local_midnight_ms();
    let (h, m) = (ms / 3_600_000, (ms / 60_000) % 60);
    let s = (ms % 60_000) as f64 / 1000.0;
    format!("{h:02}:{m:02}:{s:04.1}")
}

/// Summarises a window.
pub fn summarize(ds: &Dataset) -> Summary {
    // Counted in an array (one increment per row), then listed in lane order.
    let mut counts = [0usize; 256];
    for &l in &ds.lane {
        counts[usize::from(l)] += 1;
    }
    let lanes: BTreeMap<u8, usize> = (0..=u8::MAX).zip(counts).filter(|&(_, n)| n > 0).collect();
    let first = ds.first_frame;
    let last = (first + ds.frame_count).saturating_sub(1);
    let t0 = ds.origin_ms + 100 * i64::from(first);
    let t1 = ds.origin_ms + 100 * i64::from(last);
    Summary {
        window: ds.name.clone(),
        location: ds.location.to_string(),
        rows: ds.rows(),
        vehicles: ds.tracks.len(),
        frames: ds.frame_count,
        frame_range: (first, last),
        lanes,
        time_span: (clock(ds, t0), clock(ds, t1)),
        duration_s: (t1 - t0) as f64 / 1000.0,
        velocity: Distribution::of(&ds.speed),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The quartiles of `values` by sorting, as [`Distribution::of`] defines them.
    fn sorted_quartiles(values: &[f32]) -> (f64, f64, f64) {
        let mut s = values.to_vec();
        s.sort_by(f32::total_cmp);
        let q = |p: f64| {
            let pos = p * (s.len() - 1) as f64;
            let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
            f64::from(s[lo]) * (1.0 - (pos - lo as f64)) + f64::from(s[hi]) * (pos - lo as f64)
        };
        (q(0.25), q(0.5), q(0.75))
    }

    #[test]
    fn quantiles_match_a_sorted_reference() {
        let values: Vec<f32> = (0..1001).map(|i| ((i * 7919) % 1001) as f32 * 0.5).collect();
        let d = Distribution::of(&values);
        assert_eq!((d.p25, d.p50, d.p75), sorted_quartiles(&values));
        // Negative values, ties and values spread over many buckets.
        let spread: Vec<f32> =
            (0..5000).map(|i| ((i * 7919) % 5000) as f32 * 0.37 - 600.0 + (i % 3) as f32).collect();
        let d = Distribution::of(&spread);
        assert_eq!((d.p25, d.p50, d.p75), sorted_quartiles(&spread));
        assert_eq!(Distribution::of(&[-1.5]).p75, -1.5);
        let even = Distribution::of(&[4.0, 1.0, 3.0, 2.0]);
        assert_eq!((even.p25, even.p50, even.p75, even.mean), (1.75, 2.5, 3.25, 2.5));
        assert_eq!(Distribution::of(&[]).mean, 0.0);
    }
}
