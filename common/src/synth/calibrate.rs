//! How close a window is to NGSIM: the statistics the paper publishes per window (speeds,
//! the rule-based decision shares, the logged drivers' near collisions, sample counts),
//! measured on any [`Dataset`] and checked against the paper's tables with the tolerances of
//! the calibration (docs/design.md, "Synthetic traffic"); and distances between two windows'
//! distributions (two-sample Kolmogorov–Smirnov statistics), for a synthetic window beside a
//! real one.

use serde::{Deserialize, Serialize};

use super::{SynthConfig, SynthRow, TrafficParams, simulate};
use crate::Result;
use crate::action::ActionConfig;
use crate::evaluate::{HumanNearCollision, human_near_collision};
use crate::labels::{self, LabelConfig, Labels};
use crate::ngsim::stats::{self, Distribution};
use crate::ngsim::{Dataset, ParseReport, RawRow, nominal_start_ms};
use crate::paper;
use crate::reward::RewardConfig;
use crate::units::{FPS, LANE_WIDTH_M, M_PER_FT};

/// The paper prints US-101 07:50's mean speed as 4.827 m/s, the value of its I-80 17:15 row,
/// which its own quartiles (9.1 / 12.0 / 14.4) contradict. The mean of the real US-101 07:50
/// excerpt shipped in `data/ngsim` (11.585 m/s, quartiles 9.1 / 12.0 / 14.7, matching the
/// paper's) stands in for it.
pub const US101_0750_MEAN_SPEED: f64 = 11.585;

/// What one window looks like, in the quantities of the paper's tables.
#[derive(Debug, Clone, Serialize)]
pub struct WindowStats {
    /// Window name, e.g. `us-101:0805-0820`.
    pub window: String,
    /// Rows (the paper's "samples").
    pub rows: usize,
    /// Vehicles.
    pub vehicles: usize,
    /// Recorded duration, minutes.
    pub minutes: f64,
    /// Speed over all rows, m/s.
    pub velocity: Distribution,
    /// Rule-based decision shares, percent.
    pub rule: labels::Distribution,
    /// The logged drivers' near-collision shares.
    pub near_collision: HumanNearCollision,
    /// Lane changes (a change of `Lane_ID`) per vehicle-kilometre.
    pub lane_changes_per_km: f64,
}

impl WindowStats {
    /// Measures `ds` with the default label, action and reward settings (those of the study).
    pub fn measure(ds: &Dataset) -> WindowStats {
        let labels = Labels::compute(ds, &LabelConfig::default(), &ActionConfig::default());
        let near = human_near_collision(
            ds,
            &LabelConfig::default(),
            &ActionConfig::default(),
            &RewardConfig::default(),
        );
        WindowStats {
            window: ds.name.clone(),
            rows: ds.rows(),
            vehicles: ds.tracks.len(),
            minutes: f64::from(ds.frame_count) / f64::from(FPS) / 60.0,
            velocity: stats::summarize(ds).velocity,
            rule: labels::Distribution::of(&labels.rule),
            near_collision: near,
            lane_changes_per_km: Self::lane_changes_per_km(ds),
        }
    }

    /// Changes of `Lane_ID` per vehicle-kilometre travelled in `ds`.
    pub fn lane_changes_per_km(ds: &Dataset) -> f64 {
        let (mut changes, mut metres) = (0u64, 0.0f64);
        for t in &ds.tracks {
            let r = t.rows();
            changes += ds.lane[r.clone()].windows(2).filter(|w| w[0] != w[1]).count() as u64;
            if let (Some(&a), Some(&b)) = (ds.y[r.clone()].first(), ds.y[r].last()) {
                metres += f64::from(b - a).max(0.0);
            }
        }
        if metres > 0.0 { changes as f64 / (metres / 1000.0) } else { 0.0 }
    }
}

/// How far a measured value may be from its target.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", content = "value", rename_all = "snake_case")]
pub enum Tolerance {
    /// |value − target| ≤ this fraction of the target.
    Relative(f64),
    /// |value − target| ≤ this many percentage points.
    Points(f64),
    /// target / f ≤ value ≤ target · f.
    Factor(f64),
}

impl Tolerance {
    /// Whether `value` is within the tolerance of `target`.
    pub fn holds(self, value: f64, target: f64) -> bool {
        match self {
            Tolerance::Relative(r) => (value - target).abs() <= r * target.abs(),
            Tolerance::Points(p) => (value - target).abs() <= p,
            Tolerance::Factor(f) => value >= target / f && value <= target * f,
        }
    }

    /// The tolerance as a table cell: `±15 %`, `±3 pt`, `×/÷ 1.5`.
    pub fn describe(self) -> String {
        match self {
            Tolerance::Relative(r) => format!("±{:.0} %", 100.0 * r),
            Tolerance::Points(p) => format!("±{p} pt"),
            Tolerance::Factor(f) => format!("×/÷ {f}"),
        }
    }
}

/// One statistic of a window against the paper's value.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    /// What is compared, e.g. `speed p50 (m/s)`.
    pub quantity: &'static str,
    /// The measured value.
    pub value: f64,
    /// The paper's value (for sample counts: scaled to the window's duration).
    pub target: f64,
    /// The tolerance of the calibration.
    pub tolerance: Tolerance,
    /// Whether the value is within it.
    pub pass: bool,
}

/// The calibration's checks of `s` against the paper's tables for its window: speed mean and
/// quartiles within 15 %, same-lane share within 3 points, accelerate and decelerate shares
/// within a factor of 1.5, brake within a factor of 2, the logged drivers' near-collision
/// shares within a factor of 2 (published for the two test windows only), and the sample
/// count, scaled to 15 minutes, within 20 % of the paper's. Empty for a window the paper
/// does not tabulate.
pub fn checks(s: &WindowStats) -> Vec<Check> {
    let mut out = Vec::new();
    let mut push = |quantity, value: f64, target: f64, tolerance: Tolerance| {
        out.push(Check {
            quantity,
            value,
            target,
            tolerance,
            pass: tolerance.holds(value, target),
        });
    };
    if let Some(v) = paper::lookup(&paper::VELOCITY, &s.window) {
        let mean = if s.window == "us-101:0750-0805" { US101_0750_MEAN_SPEED } else { v[0] };
        let speed = Tolerance::Relative(0.15);
        push("speed mean (m/s)", s.velocity.mean, mean, speed);
        push("speed p25 (m/s)", s.velocity.p25, v[2], speed);
        push("speed p50 (m/s)", s.velocity.p50, v[3], speed);
        push("speed p75 (m/s)", s.velocity.p75, v[4], speed);
    }
    if let Some(d) = paper::lookup(&paper::LABELS, &s.window) {
        push("same lane (%)", s.rule.same_lane, d.same_lane, Tolerance::Points(3.0));
        push("accelerate (%)", s.rule.accelerate, d.accelerate, Tolerance::Factor(1.5));
        push("decelerate (%)", s.rule.decelerate, d.decelerate, Tolerance::Factor(1.5));
        push("brake (%)", s.rule.brake, d.brake, Tolerance::Factor(2.0));
        if s.minutes > 0.0 {
            let per_15 = s.rows as f64 * 15.0 / s.minutes;
            push("samples per 15 min", per_15, d.samples as f64, Tolerance::Relative(0.2));
        }
    }
    if let Some((_, c, f)) = paper::HUMAN_NEAR_COLLISION.iter().find(|(w, _, _)| *w == s.window) {
        let nc = &s.near_collision;
        push("near collision, consensus (%)", nc.consensus_pct, *c, Tolerance::Factor(2.0));
        push("near collision, conflict (%)", nc.conflict_pct, *f, Tolerance::Factor(2.0));
    }
    out
}

/// How far `checks` are from their targets: the sum over checks of the squared distance in
/// units of the tolerance (relative and point tolerances linearly, factors in log space), so
/// that every check within its tolerance contributes at most 1; beyond two tolerances a
/// check grows linearly (a Huber loss).
pub fn loss(checks: &[Check]) -> f64 {
    checks
        .iter()
        .map(|c| {
            let d = match c.tolerance {
                Tolerance::Relative(r) => (c.value - c.target) / (r * c.target.abs()).max(1e-9),
                Tolerance::Points(p) => (c.value - c.target) / p,
                Tolerance::Factor(f) => {
                    let floor = 1e-3 * c.target.abs().max(1e-6);
                    (c.value.max(floor) / c.target.max(floor)).ln() / f.ln()
                }
            };
            // Huber beyond two tolerances: one statistic the model cannot reach (the I-80
            // near collisions) must not outweigh all the others.
            let a = d.abs();
            if a <= 2.0 { a * a } else { 4.0 * a - 4.0 }
        })
        .sum()
}

/// One parameter the fit moves, with its range.
struct Knob {
    name: &'static str,
    lo: f64,
    hi: f64,
    get: fn(&TrafficParams) -> f64,
    set: fn(&mut TrafficParams, f64),
}

/// The parameters [`fit`] moves: demand, desired and bottleneck speeds, the bottleneck's
/// oscillation, the IDM means and
/// spreads, the comfortable deceleration, reaction time, noise and the recording error.
const KNOBS: [Knob; 19] = [
    Knob {
        name: "desired_speed_mps",
        lo: 8.0,
        hi: 22.0,
        get: |p| p.desired_speed_mps,
        set: |p, v| p.desired_speed_mps = v,
    },
    Knob {
        name: "bottleneck_speed_mps",
        lo: 1.5,
        hi: 16.0,
        get: |p| p.bottleneck_speed_mps.unwrap_or(16.0),
        set: |p, v| p.bottleneck_speed_mps = Some(v),
    },
    Knob {
        name: "bottleneck_start",
        lo: -0.3,
        hi: 0.95,
        get: |p| p.bottleneck_start,
        set: |p, v| p.bottleneck_start = v,
    },
    Knob {
        name: "bottleneck_end",
        lo: 0.05,
        hi: 2.0,
        get: |p| p.bottleneck_end,
        set: |p, v| p.bottleneck_end = v,
    },
    Knob {
        name: "bottleneck_lane_spread",
        lo: 0.0,
        hi: 0.5,
        get: |p| p.bottleneck_lane_spread,
        set: |p, v| p.bottleneck_lane_spread = v,
    },
    Knob {
        name: "bottleneck_wave_amp",
        lo: 0.0,
        hi: 0.8,
        get: |p| p.bottleneck_wave_amp,
        set: |p, v| p.bottleneck_wave_amp = v,
    },
    Knob {
        name: "bottleneck_wave_period_s",
        lo: 60.0,
        hi: 600.0,
        get: |p| p.bottleneck_wave_period_s,
        set: |p, v| p.bottleneck_wave_period_s = v,
    },
    Knob {
        name: "inflow_veh_per_h_per_lane",
        lo: 500.0,
        hi: 2600.0,
        get: |p| p.inflow_veh_per_h_per_lane,
        set: |p, v| p.inflow_veh_per_h_per_lane = v,
    },
    Knob {
        name: "time_headway_s",
        lo: 0.5,
        hi: 2.6,
        get: |p| p.time_headway_s,
        set: |p, v| p.time_headway_s = v,
    },
    Knob { name: "min_gap_m", lo: 0.5, hi: 4.5, get: |p| p.min_gap_m, set: |p, v| p.min_gap_m = v },
    Knob {
        name: "max_accel_mps2",
        lo: 0.4,
        hi: 2.0,
        get: |p| p.max_accel_mps2,
        set: |p, v| p.max_accel_mps2 = v,
    },
    Knob {
        name: "max_accel_spread",
        lo: 0.05,
        hi: 0.35,
        get: |p| p.max_accel_spread,
        set: |p, v| p.max_accel_spread = v,
    },
    Knob {
        name: "comfort_decel_mps2",
        lo: 1.0,
        hi: 4.0,
        get: |p| p.comfort_decel_mps2,
        set: |p, v| p.comfort_decel_mps2 = v,
    },
    Knob {
        name: "reaction_time_s",
        lo: 0.05,
        hi: 1.5,
        get: |p| p.reaction_time_s,
        set: |p, v| p.reaction_time_s = v,
    },
    Knob {
        name: "accel_noise_mps2",
        lo: 0.05,
        hi: 0.6,
        get: |p| p.accel_noise_mps2,
        set: |p, v| p.accel_noise_mps2 = v,
    },
    Knob {
        name: "position_error_m",
        lo: 0.05,
        hi: 3.0,
        get: |p| p.position_error_m,
        set: |p, v| p.position_error_m = v,
    },
    Knob {
        name: "route_share",
        lo: 0.02,
        hi: 0.6,
        get: |p| p.route_share,
        set: |p, v| p.route_share = v,
    },
    Knob {
        name: "lane_change_threshold_mps2",
        lo: 0.02,
        hi: 1.0,
        get: |p| p.lane_change_threshold_mps2,
        set: |p, v| p.lane_change_threshold_mps2 = v,
    },
    Knob {
        name: "lateral_wander_ft",
        lo: 0.3,
        hi: 3.0,
        get: |p| p.lateral_wander_ft,
        set: |p, v| p.lateral_wander_ft = v,
    },
];

/// Seeds each candidate of [`fit`] is simulated with (from `cfg.seed` on): the statistics of
/// a few minutes of stop-and-go traffic vary from one realisation to the next, and a fit to
/// one realisation would chase its noise.
const FIT_SEEDS: u64 = 2;

/// Measures `cfg` with `params` on [`FIT_SEEDS`] seeds and returns the mean loss.
fn evaluate(cfg: &SynthConfig, params: &TrafficParams) -> Result<f64> {
    let mut total = 0.0;
    for k in 0..FIT_SEEDS {
        let c = SynthConfig { params: Some(params.clone()), seed: cfg.seed + k, ..cfg.clone() };
        let ds = dataset(&c)?;
        total += loss(&checks(&WindowStats::measure(&ds)));
    }
    Ok(total / FIT_SEEDS as f64)
}

/// The start of [`fit`] and [`refine`]: `cfg.resolved_params()` with every knob clamped into
/// its range, and its loss.
fn start(cfg: &SynthConfig) -> Result<(TrafficParams, f64)> {
    let mut p = cfg.resolved_params();
    for k in &KNOBS {
        let v = (k.get)(&p).clamp(k.lo, k.hi);
        (k.set)(&mut p, v);
    }
    let loss = evaluate(cfg, &p)?;
    Ok((p, loss))
}

/// Fits the traffic parameters of `cfg`'s window to the paper's tables: a (1+1) evolution
/// strategy over [`KNOBS`] (log space for scales) with the one-fifth success rule, on common random
/// numbers (every candidate is simulated with the same [`FIT_SEEDS`] seeds), starting from
/// `cfg.resolved_params()`. `progress` sees each improvement (iteration, loss). Returns the
/// best parameters and their loss.
pub fn fit(
    cfg: &SynthConfig,
    iterations: usize,
    seed: u64,
    mut progress: impl FnMut(usize, f64),
) -> Result<(TrafficParams, f64)> {
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let (mut best, mut best_loss) = start(cfg)?;
    progress(0, best_loss);
    let mut step = 0.15f64;
    for it in 1..=iterations {
        let mut cand = best.clone();
        for k in &KNOBS {
            let z: f64 = rng.sample(StandardNormal);
            let v = (k.get)(&cand);
            // Scales move in log space; a knob whose range reaches zero moves linearly.
            let v =
                if k.lo > 0.0 { v * (step * z).exp() } else { v + 0.5 * step * z * (k.hi - k.lo) };
            let v = v.clamp(k.lo, k.hi);
            (k.set)(&mut cand, v);
        }
        if cand.validate().is_err() {
            continue;
        }
        let l = evaluate(cfg, &cand)?;
        if l < best_loss {
            best = cand;
            best_loss = l;
            step = (step * 1.5).min(0.5);
            progress(it, best_loss);
        } else {
            step = (step * 1.5f64.powf(-0.25)).max(0.01);
        }
    }
    Ok((best, best_loss))
}

/// One coordinate step of [`refine`] for `k`: ×/÷ 1.2 for a knob whose range is positive,
/// ± a tenth of the range for one whose range reaches zero.
fn nudge(k: &Knob, v: f64, up: bool) -> f64 {
    let v = if k.lo > 0.0 {
        if up { v * 1.2 } else { v / 1.2 }
    } else {
        let d = 0.1 * (k.hi - k.lo);
        if up { v + d } else { v - d }
    };
    v.clamp(k.lo, k.hi)
}

/// Refines `cfg`'s traffic parameters by coordinate descent over [`KNOBS`], after [`fit`] or
/// from a hand-set start (`cfg.resolved_params()`): each sweep tries every knob one step up and
/// one step down ([`nudge`]) and keeps the first move that lowers the loss on the same
/// [`FIT_SEEDS`] seeds (common random numbers); it stops after `sweeps` sweeps or a sweep
/// without a move. An evolution strategy moves every knob at once and rarely finds the
/// moves that need one knob alone (a higher open-road speed with a stronger oscillation of
/// the bottleneck); this does. `progress` sees each move (knob, new value, loss). Returns the
/// best parameters and their loss.
pub fn refine(
    cfg: &SynthConfig,
    sweeps: usize,
    mut progress: impl FnMut(&str, f64, f64),
) -> Result<(TrafficParams, f64)> {
    let (mut best, mut best_loss) = start(cfg)?;
    for _ in 0..sweeps {
        let mut moved = false;
        for k in &KNOBS {
            for up in [true, false] {
                let v = (k.get)(&best);
                let next = nudge(k, v, up);
                if next == v {
                    continue;
                }
                let mut cand = best.clone();
                (k.set)(&mut cand, next);
                if cand.validate().is_err() {
                    continue;
                }
                let l = evaluate(cfg, &cand)?;
                if l < best_loss {
                    best = cand;
                    best_loss = l;
                    moved = true;
                    progress(k.name, next, l);
                    break;
                }
            }
        }
        if !moved {
            break;
        }
    }
    Ok((best, best_loss))
}

/// The names of the parameters [`fit`] moves.
pub fn fitted_parameters() -> impl Iterator<Item = &'static str> {
    KNOBS.iter().map(|k| k.name)
}

/// Simulates `cfg` and indexes the rows in memory, as parsing the written file would (up to
/// the file's three decimals).
pub fn dataset(cfg: &SynthConfig) -> Result<Dataset> {
    let rows = simulate(cfg)?;
    rows_to_dataset(cfg, &rows)
}

/// Indexes simulated rows as a [`Dataset`] of `cfg`'s window.
pub fn rows_to_dataset(cfg: &SynthConfig, rows: &[SynthRow]) -> Result<Dataset> {
    let raw: Vec<RawRow> = rows
        .iter()
        .enumerate()
        .map(|(k, r)| RawRow {
            vehicle: r.vehicle,
            frame: r.frame,
            time_ms: r.global_time,
            x: (r.local_x * M_PER_FT) as f32,
            y: (r.local_y * M_PER_FT) as f32,
            length: (f64::from(r.v_length) * M_PER_FT) as f32,
            width: (f64::from(r.v_width) * M_PER_FT) as f32,
            speed: (f64::from(r.v_vel) * M_PER_FT) as f32,
            accel: (f64::from(r.v_acc) * M_PER_FT) as f32,
            class: r.v_class,
            lane: r.lane_id,
            file: 0,
            line: u32::try_from(k + 1).unwrap_or(u32::MAX),
        })
        .collect();
    let origin = nominal_start_ms(cfg.location, cfg.window_start());
    let mut report = ParseReport::default();
    Dataset::from_rows(cfg.location, origin, raw, &mut report, false)
}

/// Two-sample Kolmogorov–Smirnov statistic: the largest distance between the empirical
/// distribution functions of `a` and `b` (0 when either is empty). NaNs are ignored.
pub fn ks_statistic(a: &[f64], b: &[f64]) -> f64 {
    let sorted = |v: &[f64]| {
        let mut v: Vec<f64> = v.iter().copied().filter(|x| !x.is_nan()).collect();
        v.sort_unstable_by(f64::total_cmp);
        v
    };
    let (a, b) = (sorted(a), sorted(b));
    if a.is_empty() || b.is_empty() {
        return 0.0;
    }
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (mut i, mut j, mut d) = (0usize, 0usize, 0.0f64);
    while i < a.len() && j < b.len() {
        let x = a[i].min(b[j]);
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        d = d.max((i as f64 / na - j as f64 / nb).abs());
    }
    d
}

/// The per-row samples a window's distributions are compared on.
#[derive(Debug, Clone, Default)]
pub struct Samples {
    /// Speed, m/s, every row.
    pub speed: Vec<f64>,
    /// Acceleration from the speed series (central difference over ±0.5 s), m/s², every row
    /// with both neighbours; NGSIM's own `v_Acc` is noisier and clipped, so both windows are
    /// differentiated the same way.
    pub accel: Vec<f64>,
    /// Time headway to the nearest vehicle ahead in the same lane (|Δx| below half a lane),
    /// seconds, for moving vehicles (≥ 1 m/s) with a leader within 100 m.
    pub time_headway: Vec<f64>,
}

impl Samples {
    /// Collects the samples of `ds`.
    pub fn of(ds: &Dataset) -> Samples {
        let mut s = Samples::default();
        let half = usize::try_from(FPS / 2).unwrap_or(5);
        for (ti, t) in ds.tracks.iter().enumerate() {
            let r = t.rows();
            let v = &ds.speed[r.clone()];
            s.speed.extend(v.iter().map(|&x| f64::from(x)));
            for k in half..v.len().saturating_sub(half) {
                s.accel.push(f64::from(v[k + half] - v[k - half]));
            }
            for k in 0..t.len as usize {
                let row = t.offset as usize + k;
                let (x, y, speed) = (ds.x[row], ds.y[row], ds.speed[row]);
                if speed < 1.0 {
                    continue;
                }
                let lead = ds
                    .near(t.first_frame + k as u32, y + 50.0, 50.0)
                    .iter()
                    .filter(|o| {
                        o.track as usize != ti
                            && o.y > y
                            && (o.x - x).abs() < (LANE_WIDTH_M / 2.0) as f32
                    })
                    .map(|o| o.y - y)
                    .fold(f32::INFINITY, f32::min);
                if lead.is_finite() {
                    s.time_headway.push(f64::from(lead / speed));
                }
            }
        }
        s
    }
}

/// Kolmogorov–Smirnov distances between two windows' distributions.
#[derive(Debug, Clone, Serialize)]
pub struct Distances {
    /// Speed.
    pub speed: f64,
    /// Acceleration.
    pub accel: f64,
    /// Time headway.
    pub time_headway: f64,
}

/// The distances between `a`'s and `b`'s samples.
pub fn distances(a: &Samples, b: &Samples) -> Distances {
    Distances {
        speed: ks_statistic(&a.speed, &b.speed),
        accel: ks_statistic(&a.accel, &b.accel),
        time_headway: ks_statistic(&a.time_headway, &b.time_headway),
    }
}

/// `n` evenly spaced quantiles (from the minimum to the maximum) of `v`, NaNs ignored; empty
/// when `v` is.
pub fn quantiles(v: &[f64], n: usize) -> Vec<f64> {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| !x.is_nan()).collect();
    if v.is_empty() || n == 0 {
        return Vec::new();
    }
    v.sort_unstable_by(f64::total_cmp);
    let last = (v.len() - 1) as f64;
    (0..n)
        .map(|i| {
            let pos = if n == 1 { 0.5 * last } else { last * i as f64 / (n - 1) as f64 };
            let (lo, w) = (pos.floor() as usize, pos - pos.floor());
            let hi = (lo + 1).min(v.len() - 1);
            v[lo] * (1.0 - w) + v[hi] * w
        })
        .collect()
}

/// A synthetic window beside a real one: the distances between their distributions, their
/// lane-change rates, and the quantiles to draw both distribution functions.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// The synthetic window's name.
    pub synthetic: String,
    /// The real window's name.
    pub real: String,
    /// Kolmogorov–Smirnov distances.
    pub ks: Distances,
    /// Samples per distribution: (synthetic, real), in the order speed, acceleration, time
    /// headway.
    pub samples: [(usize, usize); 3],
    /// Lane changes per vehicle-kilometre: (synthetic, real).
    pub lane_changes_per_km: (f64, f64),
    /// 101 quantiles of each distribution, synthetic then real: `[speed, accel, headway]`.
    pub quantiles: [[Vec<f64>; 2]; 3],
}

/// Compares `synthetic` with `real`.
pub fn compare(synthetic: &Dataset, real: &Dataset) -> Comparison {
    let (a, b) = (Samples::of(synthetic), Samples::of(real));
    let lc = |ds: &Dataset| WindowStats::lane_changes_per_km(ds);
    let q = |x: &[f64], y: &[f64]| [quantiles(x, 101), quantiles(y, 101)];
    Comparison {
        synthetic: synthetic.name.clone(),
        real: real.name.clone(),
        ks: distances(&a, &b),
        samples: [
            (a.speed.len(), b.speed.len()),
            (a.accel.len(), b.accel.len()),
            (a.time_headway.len(), b.time_headway.len()),
        ],
        lane_changes_per_km: (lc(synthetic), lc(real)),
        quantiles: [
            q(&a.speed, &b.speed),
            q(&a.accel, &b.accel),
            q(&a.time_headway, &b.time_headway),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ks_statistic_is_the_largest_gap_of_the_distribution_functions() {
        assert_eq!(ks_statistic(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]), 0.0);
        assert_eq!(ks_statistic(&[1.0, 2.0], &[3.0, 4.0]), 1.0);
        // F_a jumps to 1/2 at 1 and 1 at 3; F_b is 0 until 2, then 1: the largest gap is 1/2.
        assert!((ks_statistic(&[1.0, 3.0], &[2.0]) - 0.5).abs() < 1e-12);
        assert_eq!(ks_statistic(&[], &[1.0]), 0.0);
    }

    #[test]
    fn tolerances_hold_where_they_say() {
        assert!(Tolerance::Relative(0.15).holds(11.4, 10.0));
        assert!(!Tolerance::Relative(0.15).holds(11.6, 10.0));
        assert!(Tolerance::Points(3.0).holds(87.5, 90.45));
        assert!(!Tolerance::Points(3.0).holds(87.4, 90.45));
        assert!(
            Tolerance::Factor(2.0).holds(0.18, 0.36) && Tolerance::Factor(2.0).holds(0.72, 0.36)
        );
        assert!(!Tolerance::Factor(2.0).holds(0.17, 0.36));
    }

    #[test]
    fn quantiles_span_the_sorted_values() {
        let v = [5.0, 1.0, 3.0, f64::NAN, 2.0, 4.0];
        assert_eq!(quantiles(&v, 5), vec![1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(quantiles(&v, 3), vec![1.0, 3.0, 5.0]);
        assert!(quantiles(&[], 3).is_empty());
    }

    #[test]
    fn loss_counts_each_check_in_units_of_its_tolerance() {
        let c = |value, target, tolerance| Check {
            quantity: "q",
            value,
            target,
            tolerance,
            pass: Tolerance::holds(tolerance, value, target),
        };
        let at_edge = [
            c(11.5, 10.0, Tolerance::Relative(0.15)),
            c(87.0, 90.0, Tolerance::Points(3.0)),
            c(3.0, 2.0, Tolerance::Factor(1.5)),
        ];
        assert!((loss(&at_edge) - 3.0).abs() < 1e-9);
        assert_eq!(loss(&[c(10.0, 10.0, Tolerance::Relative(0.15))]), 0.0);
        // A share of zero against a published one is far off, not infinitely.
        let l = loss(&[c(0.0, 2.0, Tolerance::Factor(2.0))]);
        assert!(l.is_finite() && l > 30.0, "{l}");
    }
}
