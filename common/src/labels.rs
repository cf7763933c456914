//! Rule-based and human decisions per (vehicle, frame), as docs/design.md reads the paper.
//!
//! - **Rule-based** (the imitation targets, and the basis of cruise sub-sampling): lateral is a
//!   lane change when the lane `lane_window_s` ahead differs from the lane `lane_window_s` back
//!   (left when the lane id falls), hard or soft by the size of the smoothed lateral speed;
//!   longitudinal compares the mean recorded speed over the next `future_window_s` with the
//!   current speed: brake below `brake_ratio`, else decelerate / cruise / accelerate by the
//!   thresholds around 1. Windows are clamped at the ends of a track.
//! - **Human**: the logged driver's own per-step (Δv, Δφ), from displacements smoothed over a
//!   short centred window against NGSIM's position noise, mapped to the nearest action of the
//!   [`ActionConfig`].
//!
//! A step is a *consensus* step when both decisions agree, a *conflict* step otherwise.

use serde::{Deserialize, Serialize};

use crate::action::{Action, ActionConfig, Lateral, Longitudinal};
use crate::ngsim::Dataset;
use crate::units::DT;

/// Thresholds of the decision rules. Defaults are calibrated on the real US-101 07:50 excerpt
/// against the paper's Table "Details of NGSIM traffic dataset" (see the README).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LabelConfig {
    /// Half-width of the lane-change window, seconds (paper: lane at t−4 s vs t+4 s). Default 4.
    pub lane_window_s: f64,
    /// Lateral speed (m/s, smoothed) from which a lane change counts as hard. Default 1.4
    /// (the paper's hard/soft split on the real excerpt).
    pub hard_lateral_speed: f64,
    /// Half-width of the centred window smoothing the lateral speed, frames. Default 5.
    pub lateral_smoothing: usize,
    /// Future window of the longitudinal rule, seconds (paper: 5 s). Default 5.
    pub future_window_s: f64,
    /// Brake when mean future speed < `brake_ratio` × current speed (paper: 0.8) *and* the
    /// mean future speed is at least `brake_min_drop` below the current speed. Default 0.8.
    pub brake_ratio: f64,
    /// Minimum drop (m/s) from the current speed to the mean future speed for a brake.
    /// The paper's 0.8 alone labels 7 % of the real US-101 07:50 excerpt as brake against the
    /// paper's 0.36 %; a 4 m/s drop (a mean deceleration of about 1.6 m/s² over 5 s)
    /// reproduces the paper's share, and the 0.8 ratio then separates decelerate from cruise
    /// with the paper's 6.2 %. Default 4.0.
    pub brake_min_drop: f64,
    /// Decelerate when the ratio is below this (and not a brake). Default 0.8.
    pub decelerate_ratio: f64,
    /// Accelerate when the ratio is above this. Default 1.17 (the paper's 13.65 % accelerate
    /// on the real excerpt).
    pub accelerate_ratio: f64,
    /// Floor of the current speed in the ratio (m/s), so that near-standstill noise does not
    /// dominate. Default 1.0.
    pub min_speed: f64,
    /// Half-width of the centred window smoothing positions for human decisions, frames.
    /// Default 5 (one second in all).
    pub human_smoothing: usize,
    /// Below this speed (m/s) the heading is not defined and the human lateral decision is
    /// "same lane". Default 1.0.
    pub heading_min_speed: f64,
}

impl Default for LabelConfig {
    fn default() -> Self {
        LabelConfig {
            lane_window_s: 4.0,
            hard_lateral_speed: 1.4,
            lateral_smoothing: 5,
            future_window_s: 5.0,
            brake_ratio: 0.8,
            brake_min_drop: 4.0,
            decelerate_ratio: 0.8,
            accelerate_ratio: 1.17,
            min_speed: 1.0,
            human_smoothing: 5,
            heading_min_speed: 1.0,
        }
    }
}

/// Rule-based and human decisions for every row of a dataset.
#[derive(Debug, Clone)]
pub struct Labels {
    /// Rule-based decision per row.
    pub rule: Vec<Action>,
    /// Human decision per row.
    pub human: Vec<Action>,
}

impl Labels {
    /// Computes both decisions for every row of `ds`.
    pub fn compute(ds: &Dataset, cfg: &LabelConfig, actions: &ActionConfig) -> Labels {
        Labels { rule: rule_decisions(ds, cfg), human: human_decisions(ds, cfg, actions) }
    }

    /// Whether the human and rule decisions agree at `row`.
    #[inline]
    pub fn consensus(&self, row: usize) -> bool {
        self.rule[row] == self.human[row]
    }
}

fn frames(seconds: f64) -> usize {
    (seconds / DT).round() as usize
}

/// Rule-based decisions for every row of `ds`.
pub fn rule_decisions(ds: &Dataset, cfg: &LabelConfig) -> Vec<Action> {
    let mut out = vec![Action::CRUISE; ds.rows()];
    let lw = frames(cfg.lane_window_s);
    let fw = frames(cfg.future_window_s).max(1);
    let sm = cfg.lateral_smoothing.max(1);
    for t in &ds.tracks {
        let rows = t.rows();
        let (a, n) = (rows.start, rows.len());
        let lane = &ds.lane[rows.clone()];
        let x = &ds.x[rows.clone()];
        let v = &ds.speed[rows.clone()];
        // Prefix sums of speed for the future-window means.
        let mut prefix = Vec::with_capacity(n + 1);
        prefix.push(0.0f64);
        for &s in v {
            let last = prefix[prefix.len() - 1];
            prefix.push(last + f64::from(s));
        }
        for i in 0..n {
            let past = lane[i.saturating_sub(lw)];
            let future = lane[(i + lw).min(n - 1)];
            let lateral = if future == past {
                Lateral::SameLane
            } else {
                let (lo, hi) = (i.saturating_sub(sm), (i + sm).min(n - 1));
                let vx =
                    if hi > lo { f64::from(x[hi] - x[lo]) / ((hi - lo) as f64 * DT) } else { 0.0 };
                let hard = vx.abs() >= cfg.hard_lateral_speed;
                match (future < past, hard) {
                    (true, true) => Lateral::HardLeft,
                    (true, false) => Lateral::SoftLeft,
                    (false, true) => Lateral::HardRight,
                    (false, false) => Lateral::SoftRight,
                }
            };
            let end = (i + fw).min(n - 1);
            let current = f64::from(v[i]).max(cfg.min_speed);
            let mean_future = if end > i {
                (prefix[end + 1] - prefix[i + 1]) / (end - i) as f64
            } else {
                f64::from(v[i])
            };
            let ratio = mean_future.max(0.0) / current;
            let longitudinal = if end == i {
                Longitudinal::Cruise
            } else if ratio < cfg.brake_ratio && current - mean_future >= cfg.brake_min_drop {
                Longitudinal::Brake
            } else if ratio < cfg.decelerate_ratio {
                Longitudinal::Decelerate
            } else if ratio > cfg.accelerate_ratio {
                Longitudinal::Accelerate
            } else {
                Longitudinal::Cruise
            };
            out[a + i] = Action::new(lateral, longitudinal);
        }
    }
    out
}

/// Smoothed speed and heading series of one track from centred moving averages of positions.
pub(crate) fn smoothed_kinematics(x: &[f32], y: &[f32], half: usize) -> (Vec<f64>, Vec<f64>) {
    let n = x.len();
    let mut speed = vec![0.0; n];
    let mut heading = vec![0.0; n];
    if n < 2 {
        return (speed, heading);
    }
    // Velocity at i from the displacement across a centred window (clamped at the ends).
    for i in 0..n {
        let lo = i.saturating_sub(half);
        let hi = (i + half).min(n - 1);
        let (lo, hi) =
            if hi == lo { (lo.saturating_sub(1), (hi + 1).min(n - 1)) } else { (lo, hi) };
        let span = (hi - lo) as f64 * DT;
        let dx = f64::from(x[hi] - x[lo]) / span;
        let dy = f64::from(y[hi] - y[lo]) / span;
        speed[i] = dx.hypot(dy);
        heading[i] = dx.atan2(dy);
    }
    (speed, heading)
}

/// Human decisions for every row of `ds`: the logged (Δv, Δφ) from `t` to `t + 1` and the
/// lateral speed at `t`, smoothed, mapped to the nearest action (the lateral part by Δφ or by
/// lateral speed, as the action set's [`crate::action::Steering`] reads lateral actions).
pub fn human_decisions(ds: &Dataset, cfg: &LabelConfig, actions: &ActionConfig) -> Vec<Action> {
    let mut out = vec![Action::CRUISE; ds.rows()];
    for t in &ds.tracks {
        let rows = t.rows();
        let a = rows.start;
        let (speed, heading) =
            smoothed_kinematics(&ds.x[rows.clone()], &ds.y[rows.clone()], cfg.human_smoothing);
        let n = speed.len();
        for i in 0..n {
            let j = (i + 1).min(n - 1);
            let k = if j == i { i.saturating_sub(1) } else { i };
            let dv = speed[j] - speed[k];
            let dphi = if speed[j].min(speed[k]) < cfg.heading_min_speed {
                0.0
            } else {
                wrap_angle(heading[j] - heading[k])
            };
            let lateral_speed = speed[i] * heading[i].sin();
            out[a + i] = Action::new(
                actions.nearest_lateral_of(dphi, lateral_speed),
                actions.nearest_longitudinal(dv),
            );
        }
    }
    out
}

/// Wraps an angle difference to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut a = a % two_pi;
    if a > std::f64::consts::PI {
        a -= two_pi;
    } else if a <= -std::f64::consts::PI {
        a += two_pi;
    }
    a
}

/// Shares of each decision, in percent, in the layout of the paper's Table "Details of NGSIM
/// traffic dataset".
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Distribution {
    /// Follow same lane.
    pub same_lane: f64,
    /// Hard left.
    pub hard_left: f64,
    /// Soft left.
    pub soft_left: f64,
    /// Hard right.
    pub hard_right: f64,
    /// Soft right.
    pub soft_right: f64,
    /// Accelerate.
    pub accelerate: f64,
    /// Brake.
    pub brake: f64,
    /// Cruise.
    pub cruise: f64,
    /// Decelerate.
    pub decelerate: f64,
    /// Same lane and cruise.
    pub same_lane_cruise: f64,
    /// Samples counted.
    pub samples: u64,
}

impl Distribution {
    /// The distribution of `decisions`.
    pub fn of(decisions: &[Action]) -> Distribution {
        let mut lat = [0u64; 5];
        let mut lon = [0u64; 4];
        let mut slc = 0u64;
        for a in decisions {
            lat[a.lateral as usize] += 1;
            lon[a.longitudinal as usize] += 1;
            if *a == Action::CRUISE {
                slc += 1;
            }
        }
        let n = decisions.len().max(1) as f64;
        let pct = |c: u64| 100.0 * c as f64 / n;
        Distribution {
            same_lane: pct(lat[Lateral::SameLane as usize]),
            hard_left: pct(lat[Lateral::HardLeft as usize]),
            soft_left: pct(lat[Lateral::SoftLeft as usize]),
            hard_right: pct(lat[Lateral::HardRight as usize]),
            soft_right: pct(lat[Lateral::SoftRight as usize]),
            accelerate: pct(lon[Longitudinal::Accelerate as usize]),
            brake: pct(lon[Longitudinal::Brake as usize]),
            cruise: pct(lon[Longitudinal::Cruise as usize]),
            decelerate: pct(lon[Longitudinal::Decelerate as usize]),
            same_lane_cruise: pct(slc),
            samples: decisions.len() as u64,
        }
    }

    /// The rows of the table as (label, value) pairs, in the paper's order.
    pub fn rows(&self) -> [(&'static str, f64); 10] {
        [
            ("Follow same lane", self.same_lane),
            ("Hard left", self.hard_left),
            ("Soft left", self.soft_left),
            ("Hard right", self.hard_right),
            ("Soft right", self.soft_right),
            ("Accelerate", self.accelerate),
            ("Brake", self.brake),
            ("Cruise", self.cruise),
            ("Decelerate", self.decelerate),
            ("Same lane & cruise", self.same_lane_cruise),
        ]
    }
}

/// The paper's rule-based distribution for US-101 07:50–08:05 (Table "Details of NGSIM
/// traffic dataset"), for side-by-side reports.
pub const PAPER_US101_0750: Distribution = Distribution {
    same_lane: 90.45,
    hard_left: 0.26,
    soft_left: 4.13,
    hard_right: 0.12,
    soft_right: 5.04,
    accelerate: 13.65,
    brake: 0.36,
    cruise: 79.79,
    decelerate: 6.20,
    same_lane_cruise: 70.62,
    samples: 1_180_598,
};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ngsim::{Dataset, Location, ParseReport, RawRow};

    fn track(vehicle: u32, xs: &[f32], ys: &[f32], lanes: &[u8], speeds: &[f32]) -> Vec<RawRow> {
        (0..xs.len())
            .map(|i| RawRow {
                vehicle,
                frame: 1 + i as u32,
                time_ms: 100 * (1 + i as i64),
                x: xs[i],
                y: ys[i],
                length: 4.5,
                width: 2.0,
                speed: speeds[i],
                accel: 0.0,
                class: 2,
                lane: lanes[i],
                file: 0,
                line: 1 + i as u32,
            })
            .collect()
    }

    fn dataset(rows: Vec<RawRow>) -> Dataset {
        Dataset::from_rows(Location::Us101, 0, rows, &mut ParseReport::default(), false).unwrap()
    }

    #[test]
    fn a_left_lane_change_is_labelled_left_within_four_seconds() {
        // 200 frames at 10 m/s; the lane changes from 3 to 2 at frame 100 while x moves left
        // 3.66 m over 20 frames (1.83 m/s, above the 1.4 m/s hard threshold).
        let n = 200;
        let ys: Vec<f32> = (0..n).map(|i| i as f32).collect();
        let xs: Vec<f32> = (0..n)
            .map(|i| {
                let s = ((i as f32 - 90.0) / 20.0).clamp(0.0, 1.0);
                9.0 - 3.66 * s
            })
            .collect();
        let lanes: Vec<u8> = (0..n).map(|i| if i < 100 { 3 } else { 2 }).collect();
        let ds = dataset(track(1, &xs, &ys, &lanes, &vec![10.0; n]));
        let rule = rule_decisions(&ds, &LabelConfig::default());
        // 4 s = 40 frames on either side of the crossing.
        assert_eq!(rule[50].lateral, Lateral::SameLane);
        assert_eq!(rule[61].lateral, Lateral::SoftLeft); // lane at 101 differs, x still flat
        assert_eq!(rule[100].lateral, Lateral::HardLeft); // mid-manoeuvre: 1.83 m/s
        assert_eq!(rule[139].lateral, Lateral::SoftLeft);
        assert_eq!(rule[140].lateral, Lateral::SameLane);
        assert!(rule.iter().all(|a| a.longitudinal == Longitudinal::Cruise));
    }

    #[test]
    fn longitudinal_rule_follows_the_future_mean_speed() {
        let n = 300;
        // Constant 10 m/s, then a drop to 5 m/s at frame 150.
        let speeds: Vec<f32> = (0..n).map(|i| if i < 150 { 10.0 } else { 5.0 }).collect();
        let mut ys = vec![0.0f32; n];
        for i in 1..n {
            ys[i] = ys[i - 1] + speeds[i] * 0.1;
        }
        let ds = dataset(track(1, &vec![5.0; n], &ys, &vec![2; n], &speeds));
        let rule = rule_decisions(&ds, &LabelConfig::default());
        assert_eq!(rule[10].longitudinal, Longitudinal::Cruise);
        // At 140 the next 50 frames average (9*10 + 41*5)/50 = 5.9: ratio 0.59, drop 4.1 → brake.
        assert_eq!(rule[140].longitudinal, Longitudinal::Brake);
        // At 120: (29*10 + 21*5)/50 = 7.9 → ratio 0.79 but a drop of 2.1 m/s → decelerate.
        assert_eq!(rule[120].longitudinal, Longitudinal::Decelerate);
        // At 110: (39*10 + 11*5)/50 = 8.9 → 0.89 → cruise (between 0.8 and 1.17).
        assert_eq!(rule[110].longitudinal, Longitudinal::Cruise);
        // At 149 the current speed is still 10: mean 5 → brake.
        assert_eq!(rule[149].longitudinal, Longitudinal::Brake);
        assert_eq!(rule[200].longitudinal, Longitudinal::Cruise);
    }

    #[test]
    fn human_decisions_map_logged_changes_to_the_nearest_action() {
        let n = 100;
        // Accelerating at 1 m/s² in a straight line: Δv = 0.1 m/s per step = accelerate.
        let mut ys = vec![0.0f32; n];
        let mut v = 5.0f32;
        for i in 1..n {
            v += 0.1;
            ys[i] = ys[i - 1] + v * 0.1;
        }
        let ds = dataset(track(1, &vec![5.0; n], &ys, &vec![2; n], &vec![5.0; n]));
        let human = human_decisions(&ds, &LabelConfig::default(), &ActionConfig::default());
        assert_eq!(human[50], Action::new(Lateral::SameLane, Longitudinal::Accelerate));
    }

    #[test]
    fn distribution_sums_to_one_hundred_per_axis() {
        let acts: Vec<Action> = (0..20).filter_map(Action::from_index).collect();
        let d = Distribution::of(&acts);
        let lat = d.same_lane + d.hard_left + d.soft_left + d.hard_right + d.soft_right;
        let lon = d.accelerate + d.brake + d.cruise + d.decelerate;
        assert!((lat - 100.0).abs() < 1e-9 && (lon - 100.0).abs() < 1e-9);
        assert!((d.same_lane_cruise - 5.0).abs() < 1e-9);
    }

    #[test]
    fn wraps_angles() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.1) + 0.1).abs() < 1e-12);
    }
}
