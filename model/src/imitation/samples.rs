//! Training samples: how they are drawn ([`SampleSpec`]), one sample ([`Sample`]), the set
//! with its windows and vehicle split ([`SampleSet`]), and [`prepare`].

use std::collections::BTreeSet;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tch::Tensor;

use pmp_common::action::Action;
use pmp_common::env::{self, Scenario};
use pmp_common::grid::{
    CHANNELS, COLS, CompactGrid, ContextGrid, GridGeometry, GridMode, LEN, ROWS,
};

use super::{ImitationConfig, LATERAL_CLASSES, LONGITUDINAL_CLASSES, LabelSource};
use crate::checkpoint::DataFingerprint;
use crate::{Error, Result};

/// How samples are drawn from a scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleSpec {
    /// Which channels the grids fill.
    pub mode: GridMode,
    /// The decision that becomes the target.
    pub source: LabelSource,
    /// Cell sizes.
    pub grid: GridGeometry,
    /// Every `stride`-th frame of each vehicle (from its first frame with 3 s of history).
    pub stride: usize,
}

impl Default for SampleSpec {
    fn default() -> Self {
        ImitationConfig::default().sample_spec()
    }
}

/// One training sample: the grid a recorded vehicle saw at one frame, and its decisions.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sample {
    /// The grid, losslessly compact.
    pub grid: CompactGrid,
    /// The decision to imitate (rule-based or human, by the set's [`LabelSource`]).
    pub target: Action,
    /// The rule-based decision (cruise sub-sampling uses it whatever the label source).
    pub rule: Action,
    /// Index of the window in [`SampleSet::windows`] (or a caller's key for hand-made sets).
    pub window: u16,
    /// NGSIM vehicle id.
    pub vehicle: u32,
    /// Row of the (vehicle, frame) in its window's `Dataset`.
    pub row: u32,
}

impl Sample {
    /// Whether the rule-based decision is "same lane & cruise" (the class pruning thins out).
    #[inline]
    pub fn is_cruise(&self) -> bool {
        self.rule == Action::CRUISE
    }

    /// The vehicle's key across windows: (window, vehicle id).
    #[inline]
    pub fn vehicle_key(&self) -> (u16, u32) {
        (self.window, self.vehicle)
    }
}

/// Where the samples of one window came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleWindow {
    /// The window's data fingerprint.
    pub data: DataFingerprint,
    /// Id of the predictor whose cached predictions filled the future channels.
    pub predictor: String,
    /// Samples taken from it.
    pub samples: usize,
}

/// Samples of one grid mode and label source, with the windows they came from. About 456
/// bytes per sample (the US-101 excerpt's 147 k samples take 67 MB).
#[derive(Debug, Clone)]
pub struct SampleSet {
    mode: GridMode,
    source: LabelSource,
    pub(super) windows: Vec<SampleWindow>,
    pub(super) samples: Vec<Sample>,
}

impl SampleSet {
    /// An empty set.
    pub fn new(mode: GridMode, source: LabelSource) -> SampleSet {
        SampleSet { mode, source, windows: Vec::new(), samples: Vec::new() }
    }

    /// The samples of `tracks` (indices into `sc.ds.tracks`) of one scenario.
    pub fn from_scenario(sc: &Scenario, tracks: &[u32], spec: &SampleSpec) -> Result<SampleSet> {
        let mut set = SampleSet::new(spec.mode, spec.source);
        set.add_scenario(sc, tracks, spec)?;
        Ok(set)
    }

    /// Adds the samples of `tracks` of another window (built in parallel over tracks, kept in
    /// track order). The spec's mode and source must be the set's.
    pub fn add_scenario(&mut self, sc: &Scenario, tracks: &[u32], spec: &SampleSpec) -> Result<()> {
        if spec.mode != self.mode || spec.source != self.source {
            return Err(Error::invalid(
                "samples",
                format!(
                    "a {} / {} set cannot take {} / {} samples",
                    self.mode, self.source, spec.mode, spec.source
                ),
            ));
        }
        if spec.stride == 0 {
            return Err(Error::invalid("samples", "stride must be at least 1"));
        }
        spec.grid.validate()?;
        let window = u16::try_from(self.windows.len())
            .map_err(|_| Error::invalid("samples", "more than 65535 windows in one set"))?;
        let ds = &sc.ds;
        let per_track: Vec<Result<Vec<Sample>>> = tracks
            .par_iter()
            .map(|&track| {
                let vehicle = ds
                    .tracks
                    .get(track as usize)
                    .ok_or_else(|| {
                        Error::invalid("track", format!("{track} is not a track of {}", ds.name))
                    })?
                    .vehicle;
                let mut out = Vec::new();
                let mut failed: Option<Error> = None;
                env::logged_observations(sc, track, spec.mode, &spec.grid, |k, row, grid| {
                    if failed.is_some() || !(k as usize).is_multiple_of(spec.stride) {
                        return;
                    }
                    let (Some(&rule), Some(&human)) =
                        (sc.labels.rule.get(row), sc.labels.human.get(row))
                    else {
                        failed = Some(Error::invalid("labels", format!("no labels for row {row}")));
                        return;
                    };
                    match CompactGrid::encode(grid) {
                        Ok(grid) => out.push(Sample {
                            grid,
                            target: match spec.source {
                                LabelSource::Rule => rule,
                                LabelSource::Human => human,
                            },
                            rule,
                            window,
                            vehicle,
                            row: row as u32,
                        }),
                        Err(e) => failed = Some(e.into()),
                    }
                })?;
                match failed {
                    Some(e) => Err(e),
                    None => Ok(out),
                }
            })
            .collect();
        let before = self.samples.len();
        // One allocation of the final size: growing by doubling would hold the old and the
        // new buffer beside every track's samples (a full-density window has millions).
        self.samples.reserve(per_track.iter().map(|r| r.as_ref().map_or(0, Vec::len)).sum());
        for r in per_track {
            self.samples.extend(r?);
        }
        self.windows.push(SampleWindow {
            data: DataFingerprint::of(ds),
            predictor: sc.preds.model_id().to_string(),
            samples: self.samples.len() - before,
        });
        Ok(())
    }

    /// Adds one hand-made sample (tests, synthetic data); `window` is only a key here.
    pub fn push(
        &mut self,
        grid: &ContextGrid,
        target: Action,
        rule: Action,
        window: u16,
        vehicle: u32,
        row: u32,
    ) -> Result<()> {
        let grid = CompactGrid::encode(grid)?;
        self.samples.push(Sample { grid, target, rule, window, vehicle, row });
        Ok(())
    }

    /// The grid mode of every sample.
    pub fn mode(&self) -> GridMode {
        self.mode
    }

    /// The label source of every target.
    pub fn source(&self) -> LabelSource {
        self.source
    }

    /// The windows the samples came from.
    pub fn windows(&self) -> &[SampleWindow] {
        &self.windows
    }

    /// The samples.
    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether the set holds no sample.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The distinct vehicles, as (window, vehicle id).
    pub fn vehicles(&self) -> BTreeSet<(u16, u32)> {
        self.samples.iter().map(Sample::vehicle_key).collect()
    }

    /// Samples per lateral and per longitudinal target class.
    pub fn class_counts(&self) -> ([u64; LATERAL_CLASSES], [u64; LONGITUDINAL_CLASSES]) {
        counts(self.samples.iter())
    }

    /// Samples whose rule-based decision is "same lane & cruise".
    pub fn cruise_count(&self) -> usize {
        self.samples.iter().filter(|s| s.is_cruise()).count()
    }

    fn with_samples(&self, samples: Vec<Sample>) -> SampleSet {
        SampleSet { mode: self.mode, source: self.source, windows: self.windows.clone(), samples }
    }

    /// Splits by vehicle: a seeded shuffle of the distinct vehicles puts
    /// `round(n × val_fraction)` of them (at least one, and at most `n − 1`, when the fraction
    /// is positive and there are two or more) into the second set and the rest into the first.
    /// No vehicle is in both; the same seed gives the same split. Returns (train, validation).
    pub fn split_by_vehicle(&self, val_fraction: f64, seed: u64) -> Result<(SampleSet, SampleSet)> {
        self.clone().into_split_by_vehicle(val_fraction, seed)
    }

    /// Like [`SampleSet::split_by_vehicle`], consuming the set (no copy of the samples).
    pub fn into_split_by_vehicle(
        self,
        val_fraction: f64,
        seed: u64,
    ) -> Result<(SampleSet, SampleSet)> {
        if !(val_fraction.is_finite() && (0.0..1.0).contains(&val_fraction)) {
            return Err(Error::invalid("val_fraction", format!("{val_fraction} is not in [0, 1)")));
        }
        let mut keys: Vec<(u16, u32)> = self.vehicles().into_iter().collect();
        keys.shuffle(&mut StdRng::seed_from_u64(seed ^ SPLIT_SALT));
        let n = keys.len();
        let mut n_val = (n as f64 * val_fraction).round() as usize;
        if val_fraction > 0.0 && n >= 2 {
            n_val = n_val.clamp(1, n - 1);
        }
        let val_keys: BTreeSet<(u16, u32)> = keys[..n_val.min(n)].iter().copied().collect();
        let SampleSet { mode, source, windows, samples: mut train } = self;
        // In place: the validation samples move out and the rest stay where they are, both in
        // their order, so the peak is the set plus its validation part, not twice the set.
        let val: Vec<Sample> =
            train.extract_if(.., |s| val_keys.contains(&s.vehicle_key())).collect();
        let set = |samples| SampleSet { mode, source, windows: windows.clone(), samples };
        Ok((set(train), set(val)))
    }

    /// A seeded random subset of at most `max` samples, in the original order.
    pub fn subsample(&self, max: usize, seed: u64) -> SampleSet {
        if self.samples.len() <= max {
            return self.clone();
        }
        let mut rng = StdRng::seed_from_u64(seed);
        let mut idx = rand::seq::index::sample(&mut rng, self.samples.len(), max).into_vec();
        idx.sort_unstable();
        self.with_samples(idx.into_iter().map(|i| self.samples[i].clone()).collect())
    }

    /// Decodes the grids of samples `idx` into `buf` (`idx.len() × 2340` values, the batch
    /// layout `[N, 60, 13, 3]`).
    pub fn decode_into(&self, idx: &[usize], buf: &mut Vec<f32>) -> Result<()> {
        buf.resize(idx.len() * LEN, 0.0);
        let mut grid = ContextGrid::new();
        for (k, &i) in idx.iter().enumerate() {
            let s = self.samples.get(i).ok_or_else(|| {
                Error::invalid("samples", format!("index {i} of a set of {}", self.samples.len()))
            })?;
            s.grid.decode(&mut grid)?;
            buf[k * LEN..(k + 1) * LEN].copy_from_slice(grid.values());
        }
        Ok(())
    }

    /// The grids of samples `idx` as a `[N, 60, 13, 3]` float tensor.
    pub fn batch_tensor(&self, idx: &[usize]) -> Result<Tensor> {
        let mut buf = Vec::new();
        self.decode_into(idx, &mut buf)?;
        grids_tensor(&buf, idx.len())
    }
}

/// Mixed into the split seed, so that the split's shuffle is not the training order's.
const SPLIT_SALT: u64 = 0x5eed_5b17_0000_0001;

pub(super) fn grids_tensor(buf: &[f32], n: usize) -> Result<Tensor> {
    Ok(Tensor::f_from_slice(buf)?.f_view([n as i64, CHANNELS as i64, ROWS as i64, COLS as i64])?)
}

fn counts<'a>(
    samples: impl Iterator<Item = &'a Sample>,
) -> ([u64; LATERAL_CLASSES], [u64; LONGITUDINAL_CLASSES]) {
    let (mut lat, mut lon) = ([0u64; LATERAL_CLASSES], [0u64; LONGITUDINAL_CLASSES]);
    for s in samples {
        lat[s.target.lateral as usize] += 1;
        lon[s.target.longitudinal as usize] += 1;
    }
    (lat, lon)
}

/// Builds the samples of every track of every scenario with `cfg`'s grid mode, label source,
/// geometry and stride, and splits them by vehicle with `cfg.val_fraction` and `cfg.seed`.
/// Returns (train, validation).
pub fn prepare(cfg: &ImitationConfig, scenarios: &[&Scenario]) -> Result<(SampleSet, SampleSet)> {
    cfg.validate()?;
    let spec = cfg.sample_spec();
    let mut all = SampleSet::new(spec.mode, spec.source);
    for sc in scenarios {
        let tracks: Vec<u32> = (0..sc.ds.tracks.len() as u32).collect();
        all.add_scenario(sc, &tracks, &spec)?;
    }
    all.into_split_by_vehicle(cfg.val_fraction, cfg.seed)
}
