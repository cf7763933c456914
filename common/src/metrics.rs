//! The paper's evaluation metrics ("Performance Evaluation Metrics"), split into consensus and
//! conflict steps.
//!
//! - Average acceleration: the mean of the ego's `(v_{t+1} − v_t) / Δt` over steps, m/s².
//! - Uncomfortable %: the share of steps whose action is a jerk after the previous step's action
//!   ([`Action::is_jerk_after`]); an episode's first step has no previous action, is not a jerk,
//!   but counts as a step.
//! - Near collision %: the share of steps where [`crate::reward::near_collision`] holds at the
//!   ego's position 0.1 s ahead.
//! - Off-road %: the share of steps whose ego position is off the road.
//!
//! A step is a *consensus* step when the logged driver's human decision equals the rule-based
//! decision at that step, a *conflict* step otherwise; every metric is reported for both and for
//! all steps. Empty sets report 0, not NaN, with `steps = 0`.
//!
//! Sums of f64 are kept exactly (a list of non-overlapping partials, as in Shewchuk's algorithm)
//! and rounded once at the end, so that [`MetricsAccumulator::merge`] of accumulators filled in
//! parallel gives bit for bit what one accumulator over all steps gives, whatever the split.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::action::Action;

/// What the metrics need to know about one step of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepOutcome {
    /// Whether the human decision equals the rule-based decision at this step.
    pub consensus: bool,
    /// The ego's `(v_{t+1} − v_t) / Δt` over this step, m/s².
    pub accel: f64,
    /// Whether this step's action is a jerk after the previous step's (see [`jerk`]).
    pub jerk: bool,
    /// Whether some vehicle is in a negative region of Algorithm 2 at the ego 0.1 s ahead.
    pub near_collision: bool,
    /// Whether the ego is off the road after this step.
    pub off_road: bool,
    /// The step's total reward.
    pub reward: f64,
    /// Algorithm 2's terms and the ego against its recorded vehicle.
    pub detail: Detail,
}

/// What the metrics report beside the paper's: Algorithm 2's reward term by term and how the
/// ego drives against its recorded vehicle. Per step in a [`StepOutcome`], summed in an
/// [`EpisodeCounts`], averaged per step in a [`MetricSet`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Detail {
    /// Algorithm 2's distance term `r_dis`.
    pub r_dis: f64,
    /// Algorithm 2's imitation term `r_imit`.
    pub r_imit: f64,
    /// Algorithm 2's off-road term `r_off_road`.
    pub r_off_road: f64,
    /// Distance from the ego to its recorded vehicle's position at the same frame, m.
    pub log_gap_m: f64,
    /// Its lateral part, |x_ego − x_recorded|, m (Algorithm 2 weighs it 2.5× the longitudinal).
    pub lateral_gap_m: f64,
    /// Its longitudinal part, |y_ego − y_recorded|, m.
    pub longitudinal_gap_m: f64,
    /// The ego's speed minus its recorded vehicle's at the same frame, m/s.
    pub speed_diff: f64,
    /// 100 when this step's jerk comes from the lateral index (it moved by more than one place
    /// from the previous step's), else 0: its mean is the lateral share of the steps, in %.
    pub jerk_lateral_pct: f64,
    /// 100 when this step's jerk comes from the longitudinal index, else 0 (a step can count on
    /// both axes).
    pub jerk_longitudinal_pct: f64,
    /// 100 when this step is a near collision with vehicles behind the ego only (none ahead or
    /// alongside), else 0: its mean is the share of steps whose near collision comes from the
    /// rear, in %. Replayed traffic does not react, so these are mostly recorded followers
    /// that an ego lagging its recorded vehicle has fallen back onto.
    pub near_collision_rear_pct: f64,
}

impl Detail {
    const LEN: usize = 10;

    fn to_array(self) -> [f64; Self::LEN] {
        [
            self.r_dis,
            self.r_imit,
            self.r_off_road,
            self.log_gap_m,
            self.speed_diff,
            self.jerk_lateral_pct,
            self.jerk_longitudinal_pct,
            self.lateral_gap_m,
            self.longitudinal_gap_m,
            self.near_collision_rear_pct,
        ]
    }

    fn from_array(a: [f64; Self::LEN]) -> Detail {
        Detail {
            r_dis: a[0],
            r_imit: a[1],
            r_off_road: a[2],
            log_gap_m: a[3],
            speed_diff: a[4],
            jerk_lateral_pct: a[5],
            jerk_longitudinal_pct: a[6],
            lateral_gap_m: a[7],
            longitudinal_gap_m: a[8],
            near_collision_rear_pct: a[9],
        }
    }

    fn scaled(self, k: f64) -> Detail {
        Detail::from_array(self.to_array().map(|v| v * k))
    }
}

/// Whether `action` is a jerk after `prev`; the first step of an episode (`prev = None`) is not.
pub fn jerk(prev: Option<Action>, action: Action) -> bool {
    prev.is_some_and(|p| action.is_jerk_after(p))
}

/// The acceleration `(v_next − v) / dt` in m/s² (speeds in m/s, `dt` in s).
pub fn accel(v: f64, v_next: f64, dt: f64) -> f64 {
    (v_next - v) / dt
}

/// The metrics of one set of steps.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MetricSet {
    /// Number of steps in the set.
    pub steps: u64,
    /// Mean acceleration, m/s² (0 for an empty set).
    pub avg_accel: f64,
    /// Percentage of steps that are jerks (0 for an empty set).
    pub uncomfortable_pct: f64,
    /// Percentage of steps with a near collision (0 for an empty set).
    pub near_collision_pct: f64,
    /// Percentage of steps off the road (0 for an empty set).
    pub off_road_pct: f64,
    /// Mean reward per step (0 for an empty set).
    pub mean_reward: f64,
    /// Means per step of Algorithm 2's terms and of the ego against its recorded vehicle (0
    /// for an empty set; absent from metrics written before it: 0).
    #[serde(default)]
    pub detail: Detail,
}

/// The metrics of an evaluation: consensus steps, conflict steps and all steps.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Metrics {
    /// Steps where the human decision equals the rule-based one.
    pub consensus: MetricSet,
    /// Steps where they differ.
    pub conflict: MetricSet,
    /// All steps.
    pub all: MetricSet,
    /// Number of episodes (an episode still open at [`MetricsAccumulator::finish`] counts).
    pub episodes: u64,
}

/// Counts and sums of one set of steps within one episode.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct EpisodeCounts {
    /// Steps.
    pub steps: u64,
    /// Steps that are jerks.
    pub jerks: u64,
    /// Steps with a near collision.
    pub near_collisions: u64,
    /// Steps off the road.
    pub off_road: u64,
    /// Sum of the steps' accelerations, m/s².
    pub accel_sum: f64,
    /// Sum of the steps' rewards.
    pub reward_sum: f64,
    /// Sums of the steps' [`Detail`]s.
    #[serde(default)]
    pub detail_sum: Detail,
}

impl EpisodeCounts {
    fn add(&mut self, other: &EpisodeCounts) {
        self.steps += other.steps;
        self.jerks += other.jerks;
        self.near_collisions += other.near_collisions;
        self.off_road += other.off_road;
        self.accel_sum += other.accel_sum;
        self.reward_sum += other.reward_sum;
        let (a, b) = (self.detail_sum.to_array(), other.detail_sum.to_array());
        self.detail_sum = Detail::from_array(std::array::from_fn(|i| a[i] + b[i]));
    }
}

/// The counts of one episode, per consensus and conflict steps: the unit a bootstrap resamples.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    /// Consensus steps of the episode.
    pub consensus: EpisodeCounts,
    /// Conflict steps of the episode.
    pub conflict: EpisodeCounts,
}

impl EpisodeMetrics {
    /// The counts of one subset (`All` adds consensus and conflict).
    pub fn subset(&self, subset: Subset) -> EpisodeCounts {
        match subset {
            Subset::Consensus => self.consensus,
            Subset::Conflict => self.conflict,
            Subset::All => {
                let mut c = self.consensus;
                c.add(&self.conflict);
                c
            }
        }
    }
}

/// An exact sum of f64 values: non-overlapping partials whose exact sum is the exact sum of
/// everything added (Shewchuk 1997, as in Python's `math.fsum`). Rounding happens only in
/// [`ExactSum::value`], so the result does not depend on the order of additions. Non-finite
/// inputs are kept apart, where IEEE addition of ±∞ and NaN is itself order-free.
#[derive(Debug, Clone, Default)]
struct ExactSum {
    partials: Vec<f64>,
    special: f64,
}

impl ExactSum {
    fn add(&mut self, mut x: f64) {
        if !x.is_finite() {
            self.special += x;
            return;
        }
        let mut kept = 0;
        for i in 0..self.partials.len() {
            let mut y = self.partials[i];
            if x.abs() < y.abs() {
                std::mem::swap(&mut x, &mut y);
            }
            let hi = x + y;
            let lo = y - (hi - x);
            if lo != 0.0 {
                self.partials[kept] = lo;
                kept += 1;
            }
            x = hi;
        }
        self.partials.truncate(kept);
        self.partials.push(x);
    }

    fn add_sum(&mut self, other: &ExactSum) {
        for &p in &other.partials {
            self.add(p);
        }
        self.special += other.special;
    }

    /// The exact sum rounded to nearest (ties to even), as `math.fsum` rounds it.
    fn value(&self) -> f64 {
        if self.special != 0.0 {
            return self.special;
        }
        let p = &self.partials;
        let Some(mut n) = p.len().checked_sub(1) else { return 0.0 };
        let mut hi = p[n];
        let mut lo = 0.0;
        while n > 0 {
            n -= 1;
            let x = hi;
            let y = p[n];
            hi = x + y;
            let yr = hi - x;
            lo = y - yr;
            if lo != 0.0 {
                break;
            }
        }
        // Half-way case: the partials below decide the rounding direction.
        if n > 0 && ((lo < 0.0 && p[n - 1] < 0.0) || (lo > 0.0 && p[n - 1] > 0.0)) {
            let y = lo * 2.0;
            let x = hi + y;
            if y == x - hi {
                hi = x;
            }
        }
        hi
    }
}

/// Integer counts and exact sums of one set of steps.
#[derive(Debug, Clone, Default)]
struct Totals {
    steps: u64,
    jerks: u64,
    near_collisions: u64,
    off_road: u64,
    accel: ExactSum,
    reward: ExactSum,
    detail: [ExactSum; Detail::LEN],
}

impl Totals {
    fn add_step(&mut self, s: &StepOutcome) {
        self.steps += 1;
        self.jerks += u64::from(s.jerk);
        self.near_collisions += u64::from(s.near_collision);
        self.off_road += u64::from(s.off_road);
        self.accel.add(s.accel);
        self.reward.add(s.reward);
        for (sum, v) in self.detail.iter_mut().zip(s.detail.to_array()) {
            sum.add(v);
        }
    }

    fn merge(&mut self, other: &Totals) {
        self.steps += other.steps;
        self.jerks += other.jerks;
        self.near_collisions += other.near_collisions;
        self.off_road += other.off_road;
        self.accel.add_sum(&other.accel);
        self.reward.add_sum(&other.reward);
        for (sum, o) in self.detail.iter_mut().zip(&other.detail) {
            sum.add_sum(o);
        }
    }

    fn counts(&self) -> EpisodeCounts {
        EpisodeCounts {
            steps: self.steps,
            jerks: self.jerks,
            near_collisions: self.near_collisions,
            off_road: self.off_road,
            accel_sum: self.accel.value(),
            reward_sum: self.reward.value(),
            detail_sum: Detail::from_array(std::array::from_fn(|i| self.detail[i].value())),
        }
    }

    fn metric_set(&self) -> MetricSet {
        metric_set(&self.counts())
    }
}

/// Ratios of one set's counts; 0 for an empty set.
fn metric_set(c: &EpisodeCounts) -> MetricSet {
    if c.steps == 0 {
        return MetricSet::default();
    }
    let n = c.steps as f64;
    let pct = |k: u64| 100.0 * k as f64 / n;
    MetricSet {
        steps: c.steps,
        avg_accel: c.accel_sum / n,
        uncomfortable_pct: pct(c.jerks),
        near_collision_pct: pct(c.near_collisions),
        off_road_pct: pct(c.off_road),
        mean_reward: c.reward_sum / n,
        detail: c.detail_sum.scaled(1.0 / n),
    }
}

/// Collects [`StepOutcome`]s episode by episode into [`Metrics`], keeping per-episode counts for
/// a bootstrap over episodes ([`bootstrap_ci`]).
#[derive(Debug, Clone, Default)]
pub struct MetricsAccumulator {
    consensus: Totals,
    conflict: Totals,
    episodes: Vec<EpisodeMetrics>,
    open_consensus: Totals,
    open_conflict: Totals,
}

impl MetricsAccumulator {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one step to the open episode.
    pub fn add(&mut self, s: &StepOutcome) {
        if s.consensus {
            self.consensus.add_step(s);
            self.open_consensus.add_step(s);
        } else {
            self.conflict.add_step(s);
            self.open_conflict.add_step(s);
        }
    }

    /// Ends the open episode; an episode without steps is not recorded.
    pub fn end_episode(&mut self) {
        if self.open_consensus.steps + self.open_conflict.steps == 0 {
            return;
        }
        self.episodes.push(self.open_episode());
        self.open_consensus = Totals::default();
        self.open_conflict = Totals::default();
    }

    fn open_episode(&self) -> EpisodeMetrics {
        EpisodeMetrics {
            consensus: self.open_consensus.counts(),
            conflict: self.open_conflict.counts(),
        }
    }

    /// Adds everything `other` holds, as if its steps had been added here after ending this
    /// accumulator's open episode: `other`'s ended episodes follow this one's, and `other`'s
    /// open episode becomes this one's open episode. Totals are exact, so merging accumulators
    /// filled in parallel gives the same [`Metrics`] as one accumulator over all steps.
    pub fn merge(&mut self, other: &MetricsAccumulator) {
        self.end_episode();
        self.consensus.merge(&other.consensus);
        self.conflict.merge(&other.conflict);
        self.episodes.extend_from_slice(&other.episodes);
        self.open_consensus = other.open_consensus.clone();
        self.open_conflict = other.open_conflict.clone();
    }

    /// The ended episodes, in order (call [`MetricsAccumulator::end_episode`] first to include
    /// the open one).
    pub fn episodes(&self) -> &[EpisodeMetrics] {
        &self.episodes
    }

    /// The metrics of every step added so far; an open episode with steps counts as an episode.
    pub fn finish(&self) -> Metrics {
        let mut all = self.consensus.clone();
        all.merge(&self.conflict);
        let open = u64::from(self.open_consensus.steps + self.open_conflict.steps > 0);
        Metrics {
            consensus: self.consensus.metric_set(),
            conflict: self.conflict.metric_set(),
            all: all.metric_set(),
            episodes: self.episodes.len() as u64 + open,
        }
    }
}

/// The statistic a bootstrap estimates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stat {
    /// [`MetricSet::avg_accel`].
    AvgAccel,
    /// [`MetricSet::uncomfortable_pct`].
    UncomfortablePct,
    /// [`MetricSet::near_collision_pct`].
    NearCollisionPct,
    /// [`MetricSet::off_road_pct`].
    OffRoadPct,
    /// [`MetricSet::mean_reward`].
    MeanReward,
}

impl Stat {
    /// The statistic's value in a metric set.
    pub fn of(self, m: &MetricSet) -> f64 {
        match self {
            Stat::AvgAccel => m.avg_accel,
            Stat::UncomfortablePct => m.uncomfortable_pct,
            Stat::NearCollisionPct => m.near_collision_pct,
            Stat::OffRoadPct => m.off_road_pct,
            Stat::MeanReward => m.mean_reward,
        }
    }
}

/// Which steps a statistic is taken over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Subset {
    /// Consensus steps.
    Consensus,
    /// Conflict steps.
    Conflict,
    /// All steps.
    All,
}

/// The statistic pooled over `episodes` (steps of all episodes together, as [`Metrics`] has it;
/// equal to [`MetricsAccumulator::finish`]'s value up to the rounding of per-episode sums).
pub fn pooled(episodes: &[EpisodeMetrics], stat: Stat, subset: Subset) -> f64 {
    let mut c = EpisodeCounts::default();
    for e in episodes {
        c.add(&e.subset(subset));
    }
    stat.of(&metric_set(&c))
}

/// Percentile bootstrap confidence interval of `stat` over `subset`, resampling whole episodes
/// with replacement (steps within an episode are correlated; episodes are the independent unit).
///
/// Each resample draws `episodes.len()` episodes and pools their steps, as [`pooled`] does; a
/// resample without steps in the subset scores 0, like an empty [`MetricSet`]. `level` is the
/// coverage (0.95 for a 95 % interval), clamped to `[0, 1]`; NaN is taken as 0.95. The bounds
/// interpolate linearly between order statistics. No episodes give `(0, 0)`; no resamples give
/// the point estimate twice. Deterministic for a `seed`.
pub fn bootstrap_ci(
    episodes: &[EpisodeMetrics],
    stat: Stat,
    subset: Subset,
    resamples: usize,
    seed: u64,
    level: f64,
) -> (f64, f64) {
    if episodes.is_empty() {
        return (0.0, 0.0);
    }
    if resamples == 0 {
        let p = pooled(episodes, stat, subset);
        return (p, p);
    }
    let level = if level.is_nan() { 0.95 } else { level.clamp(0.0, 1.0) };
    let counts: Vec<EpisodeCounts> = episodes.iter().map(|e| e.subset(subset)).collect();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut values = Vec::with_capacity(resamples);
    for _ in 0..resamples {
        let mut c = EpisodeCounts::default();
        for _ in 0..counts.len() {
            c.add(&counts[rng.random_range(0..counts.len())]);
        }
        values.push(stat.of(&metric_set(&c)));
    }
    values.sort_by(f64::total_cmp);
    let alpha = (1.0 - level) / 2.0;
    (quantile(&values, alpha), quantile(&values, 1.0 - alpha))
}

/// Quantile `q` of sorted, non-empty `v`, interpolating between order statistics.
fn quantile(v: &[f64], q: f64) -> f64 {
    let pos = q * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    let frac = pos - lo as f64;
    v[lo] + (v[hi] - v[lo]) * frac
}

/// A plain-text table in the paper's layout: a "Consensus cases" and a "Conflict cases" section,
/// one row per policy, columns average acceleration (m/s^2), uncomfortable (%), near collision
/// (%) and steps; three decimals as in the paper.
pub fn table(rows: &[(String, Metrics)]) -> String {
    use std::fmt::Write;
    const HEADS: [&str; 4] =
        ["Average acceleration (m/s^2)", "Uncomfortable (%)", "Near collision (%)", "Steps"];
    let name_w = rows.iter().map(|(n, _)| n.chars().count()).chain([16]).max().unwrap_or(16);
    let mut out = String::new();
    // Writing to a String cannot fail; the results are ignored for that reason.
    let _ = write!(out, "{:<name_w$}", "");
    for h in HEADS {
        let _ = write!(out, "  {h:>w$}", w = h.len());
    }
    out.push('\n');
    let width = name_w + HEADS.iter().map(|h| h.len() + 2).sum::<usize>();
    for (title, pick) in [
        ("Consensus cases", (|m: &Metrics| m.consensus) as fn(&Metrics) -> MetricSet),
        ("Conflict cases", |m: &Metrics| m.conflict),
    ] {
        let _ = writeln!(out, "{}", "-".repeat(width));
        let _ = writeln!(out, "{title}");
        for (name, m) in rows {
            let s = pick(m);
            let _ = writeln!(
                out,
                "{name:<name_w$}  {:>w0$.3}  {:>w1$.3}  {:>w2$.3}  {:>w3$}",
                s.avg_accel,
                s.uncomfortable_pct,
                s.near_collision_pct,
                s.steps,
                w0 = HEADS[0].len(),
                w1 = HEADS[1].len(),
                w2 = HEADS[2].len(),
                w3 = HEADS[3].len(),
            );
        }
    }
    out
}

#[cfg(test)]
mod tests;
