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
        let n = values.len() as f64;
        let mean = values.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = values.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / n;
        // Order statistics by selection (O(n)) rather than a full sort.
        let mut work: Vec<f32> = values.to_vec();
        let mut nth = |k: usize| -> f64 {
            let (_, v, _) = work.select_nth_unstable_by(k, f32::total_cmp);
            f64::from(*v)
        };
        let mut q = |p: f64| {
            let pos = p * (values.len() - 1) as f64;
            let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
            let w = pos - lo as f64;
            let a = nth(lo);
            let b = if hi == lo { a } else { nth(hi) };
            a * (1.0 - w) + b * w
        };
        let (p25, p50, p75) = (q(0.25), q(0.5), q(0.75));
        Distribution { mean, std: var.sqrt(), p25, p50, p75 }
    }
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
    let mut lanes = BTreeMap::new();
    for &l in &ds.lane {
        *lanes.entry(l).or_insert(0usize) += 1;
    }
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
