//! Synthetic NGSIM: a microscopic traffic simulation written in the real NGSIM file layouts.
//!
//! It serves as the embedded default data (so that the system runs without the 1.5 GB export)
//! and as full-scale benchmark data (a 15-minute window of about 1.5 M rows).
//!
//! # Model
//!
//! - **Road**: the site's straight section ([`Location::section_length_m`]) with
//!   [`Location::road_lanes`] lanes of 12 ft, lane 1 on the left. The simulated road is longer
//!   than the recorded section: vehicles are inserted [`RUN_IN_M`] upstream of `Local_Y = 0`
//!   and removed [`RUN_OUT_M`] beyond its end, so that the recorded tracks start and end in
//!   traffic that has already settled, and the last recorded vehicles still see leaders.
//! - **Car following**: the Intelligent Driver Model (Treiber, Hennecke & Helbing 2000),
//!   `a = a_max (1 − (v/v0)^4 − (s*/s)^2)`, `s* = s0 + v T + v Δv / (2 √(a_max b))`, with
//!   per-driver desired speed `v0`, time gap `T`, minimum gap `s0`, acceleration `a_max` and
//!   comfortable deceleration `b`, blended with the constant-acceleration heuristic as in the
//!   ACC model (Kesting, Treiber & Helbing 2010) so that a driver who is cut in front of does
//!   not brake at the limit when the newcomer is no slower. A small Ornstein–Uhlenbeck
//!   acceleration noise makes `v_Acc` look measured rather than computed. Vehicles are updated
//!   in parallel, every 0.1 s (one NGSIM frame), with ballistic integration; speeds never go
//!   negative and positions never go back, which keeps every track monotone in `Local_Y`.
//! - **Lane changes**: MOBIL (Kesting, Treiber & Helbing 2007): a driver changes lane when its
//!   own acceleration gain plus `politeness ×` the gain of the old and new followers exceeds a
//!   threshold, and neither it nor the new follower would have to brake harder than a safe
//!   deceleration. Discretionary changes rarely pay inside a queue, so a share of drivers has
//!   a *route* (a lane to reach by the end of the section, for an exit or a connecting road)
//!   and adds a bias towards it that grows along the section; and the bottleneck slows the
//!   right lanes more than the left ones, as a merge on the right would. The change is a
//!   smooth lateral motion (a quintic profile over 3–5 s), during which the vehicle is an
//!   obstacle in both lanes and follows the nearer of both leaders. `Lane_ID` is derived from
//!   `Local_X` as in NGSIM, so it switches halfway through the manoeuvre.
//! - **Demand and bottleneck**: vehicles arrive per lane as a Poisson stream whose rate
//!   depends on the congestion level, and enter only where the gap at the entry is safe. For
//!   medium and high congestion the desired speed drops to a lower "bottleneck" speed over the
//!   last part of the section (think of a merge or a slow downstream queue). In medium
//!   congestion the demand stays below that zone's capacity: dense, slow traffic in the zone
//!   with short-lived queues upstream. In high congestion the demand exceeds it, and a queue
//!   forms that reaches back to the entry, as in the morning NGSIM windows.
//! - **Vehicles**: mostly cars (class 2, 13.5–19 ft), a few motorcycles (class 1, ~7 ft) and
//!   trucks (class 3, 30–60 ft), with per-driver parameters drawn around the level's means.
//!   Lateral positions wander slowly within the lane (two slow sinusoids per driver), like the
//!   lane keeping seen in NGSIM.
//!
//! The road is pre-filled with traffic near the level's steady state and run for a warm-up
//! period before frame 1 is recorded. Everything random comes from one `StdRng` seeded with
//! [`SynthConfig::seed`], so the same configuration always gives the same rows.
//!
//! # Output
//!
//! Rows are in NGSIM units (feet, ft/s, ft/s²), sorted by vehicle then frame, gap-free, with
//! `Global_Time = local midnight + window start + 100 ms × Frame_ID`, so that the parser puts
//! them into the named window ([`crate::ngsim::window_name`]). [`write`] emits either layout
//! ([`SynthFormat`]); [`write_file`] simulates and writes a file, gzip-compressed when the
//! name ends in `.gz`.
//!
//! The level defaults ([`TrafficParams::for_congestion`]) are calibrated so that the mean
//! recorded speed falls in the paper's velocity table (low ≈ 10–14 m/s, medium ≈ 7–10 m/s,
//! high ≈ 3–7 m/s) and a 15-minute high-congestion US-101 window holds about as many rows as
//! a full NGSIM window (≈ 1.5 M).

use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Exp, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::ngsim::{EXPORT_COLUMNS, Location, nominal_start_ms};
use crate::units::{DT, FPS, LANE_WIDTH_M, M_PER_FT};
use crate::{Error, Result};

/// Road simulated upstream of the recorded section, metres: vehicles are inserted here, so
/// that they reach `Local_Y = 0` already adapted to the traffic ahead.
pub const RUN_IN_M: f64 = 80.0;
/// Road simulated beyond the recorded section, metres: the last recorded vehicles still have
/// leaders, as in the real freeway.
pub const RUN_OUT_M: f64 = 80.0;
/// Longest simulation accepted, minutes (rows are held in memory, ~72 bytes each, about
/// 110 MB per high-congestion US-101 window).
pub const MAX_MINUTES: f64 = 120.0;

/// Hardest physically possible braking, m/s² (IDM emergencies are clipped to it).
const MAX_DECEL: f64 = 9.0;
/// Distance over which the desired speed falls to the bottleneck speed, metres; a sudden
/// drop would make free vehicles brake at the limit.
const BOTTLENECK_RAMP_M: f64 = 60.0;
/// Arrivals that may wait at the entry per lane; beyond that the demand is simply not met
/// (it only matters when the entry is blocked by a queue).
const PENDING_CAP: usize = 20;
/// A driver reconsiders its lane every this many frames (staggered by vehicle id), which is
/// how often humans look, and keeps the cost of MOBIL small.
const MOBIL_PERIOD: u64 = 10;
/// Smallest bumper-to-bumper distance the integrator lets happen, metres; a last-resort
/// guard for the rare case where IDM cannot brake in time after a cut-in.
const MIN_SPACE_M: f64 = 0.3;
/// Correlation time of the acceleration noise, seconds.
const NOISE_TAU_S: f64 = 1.0;
/// Margin between the vehicle's side and the lane marking that the lateral wander keeps,
/// metres.
const WANDER_MARGIN_M: f64 = 0.15;

/// Traffic level of a synthetic window, after the paper's velocity table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Congestion {
    /// Light traffic: free flow at moderate speed, mean ≈ 10–14 m/s.
    Low,
    /// Dense, slow traffic through a bottleneck that is not quite saturated, mean ≈ 7–10 m/s.
    #[default]
    Medium,
    /// A queue behind a saturated bottleneck reaching back to the entry, mean ≈ 3–7 m/s.
    High,
}

impl Congestion {
    /// Every level, from light to heavy.
    pub const ALL: [Congestion; 3] = [Congestion::Low, Congestion::Medium, Congestion::High];

    /// Parses `low`, `medium` or `high` (case-insensitive).
    pub fn parse(s: &str) -> Option<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "low" => Some(Congestion::Low),
            "medium" => Some(Congestion::Medium),
            "high" => Some(Congestion::High),
            _ => None,
        }
    }

    /// The lowercase name, as accepted by [`Congestion::parse`] and serde.
    pub fn name(self) -> &'static str {
        match self {
            Congestion::Low => "low",
            Congestion::Medium => "medium",
            Congestion::High => "high",
        }
    }
}

impl std::fmt::Display for Congestion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// IDM, MOBIL, demand and vehicle-mix parameters of the simulation. Defaults depend on the
/// congestion level ([`TrafficParams::for_congestion`]); the values below are "low / medium /
/// high". `Default` is the medium set, so a partial `params` table in a config file fills
/// its missing fields from the medium level, whatever `congestion` says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrafficParams {
    /// Mean desired speed `v0` on the open road, m/s (default 14.0 / 15.0 / 13.0).
    pub desired_speed_mps: f64,
    /// Relative spread (standard deviation / mean) of the drivers' desired speeds; the same
    /// factor scales a driver's bottleneck speed (default 0.12 for every level).
    pub desired_speed_spread: f64,
    /// Mean IDM time gap `T`, seconds (default 1.5 / 1.5 / 2.2). High congestion uses long
    /// gaps so that the queue's density matches NGSIM's (≈ 160 vehicles on US-101 at once)
    /// rather than the tighter packing a short `T` would give at 5 m/s.
    pub time_headway_s: f64,
    /// Mean IDM minimum gap `s0` at standstill, metres (default 2.0 / 2.5 / 4.0).
    pub min_gap_m: f64,
    /// Mean IDM maximum acceleration `a`, m/s² (default 1.2 / 1.0 / 1.0).
    pub max_accel_mps2: f64,
    /// IDM comfortable deceleration `b`, m/s² (default 2.0 for every level).
    pub comfort_decel_mps2: f64,
    /// Coolness `c` of the ACC model, the weight of the constant-acceleration heuristic
    /// against plain IDM after cut-ins; 0 gives plain IDM (default 0.99 for every level).
    pub coolness: f64,
    /// MOBIL politeness factor `p` (default 0.3 for every level).
    pub politeness: f64,
    /// MOBIL switching threshold `Δa_th`, m/s² (default 0.2 / 0.1 / 0.1).
    pub lane_change_threshold_mps2: f64,
    /// MOBIL safe deceleration `b_safe`: no lane change may force the new follower (or the
    /// changer) to brake harder, m/s² (default 3.0 for every level).
    pub safe_decel_mps2: f64,
    /// Share of drivers with a route: they must reach a given lane (drawn uniformly) by the
    /// end of the section, for an exit or a connecting road. They are what keeps lane
    /// changes going inside queues, where discretionary changes rarely pay (default 0.15).
    pub route_share: f64,
    /// MOBIL bias towards a driver's route lane at the end of the section, m/s²; it grows
    /// linearly from a fifth of that at the entry. It must outweigh the cost of squeezing into
    /// a queue (default 3.0).
    pub route_bias_mps2: f64,
    /// Shortest duration of a lane change's lateral motion, seconds (default 3.0).
    pub lane_change_min_s: f64,
    /// Longest duration of a lane change's lateral motion, seconds (default 5.0).
    pub lane_change_max_s: f64,
    /// Time after a lane change before the same driver considers another, seconds (default
    /// 8.0).
    pub lane_change_cooldown_s: f64,
    /// Demand: Poisson arrival rate at the entry, vehicles per hour and lane (default 700 /
    /// 900 / 1800). Above the bottleneck's capacity the entry is limited by the safe gap.
    pub inflow_veh_per_h_per_lane: f64,
    /// Where the bottleneck starts, as a fraction of the section length (default 0.4 / 0.4 /
    /// 0.5, unused without a bottleneck); it lasts to the end of the simulated road.
    pub bottleneck_start: f64,
    /// Mean desired speed inside the bottleneck, m/s; `None`: no bottleneck (default none /
    /// 9.0 / 10.0). In high congestion the queue upstream, not this speed, sets the pace.
    pub bottleneck_speed_mps: Option<f64>,
    /// Relative difference of the bottleneck speed between the leftmost lane (`1 + spread`)
    /// and the rightmost (`1 − spread`), linear in between: the merge that causes the
    /// bottleneck slows the right lanes most, and the resulting speed differences add
    /// discretionary lane changes (default 0.15 for every level).
    pub bottleneck_lane_spread: f64,
    /// Standard deviation of the Ornstein–Uhlenbeck acceleration noise, m/s² (default 0.15 /
    /// 0.12 / 0.12).
    pub accel_noise_mps2: f64,
    /// Amplitude of the slow lateral wander within the lane, feet (default 0.8 for every
    /// level).
    pub lateral_wander_ft: f64,
    /// Share of trucks (class 3) (default 0.03).
    pub truck_share: f64,
    /// Share of motorcycles (class 1) (default 0.01).
    pub motorcycle_share: f64,
    /// Simulated time before frame 1 is recorded, seconds (default 90 / 120 / 120).
    pub warmup_s: f64,
}

impl Default for TrafficParams {
    fn default() -> Self {
        TrafficParams::for_congestion(Congestion::Medium)
    }
}

impl TrafficParams {
    /// The calibrated defaults of a congestion level.
    pub fn for_congestion(c: Congestion) -> Self {
        let common = TrafficParams {
            desired_speed_mps: 15.0,
            desired_speed_spread: 0.12,
            time_headway_s: 1.5,
            min_gap_m: 2.5,
            max_accel_mps2: 1.0,
            comfort_decel_mps2: 2.0,
            coolness: 0.99,
            politeness: 0.3,
            lane_change_threshold_mps2: 0.1,
            safe_decel_mps2: 3.0,
            route_share: 0.15,
            route_bias_mps2: 3.0,
            lane_change_min_s: 3.0,
            lane_change_max_s: 5.0,
            lane_change_cooldown_s: 8.0,
            inflow_veh_per_h_per_lane: 900.0,
            bottleneck_start: 0.4,
            bottleneck_speed_mps: Some(9.0),
            bottleneck_lane_spread: 0.15,
            accel_noise_mps2: 0.12,
            lateral_wander_ft: 0.8,
            truck_share: 0.03,
            motorcycle_share: 0.01,
            warmup_s: 120.0,
        };
        match c {
            Congestion::Low => TrafficParams {
                desired_speed_mps: 14.0,
                min_gap_m: 2.0,
                max_accel_mps2: 1.2,
                lane_change_threshold_mps2: 0.2,
                inflow_veh_per_h_per_lane: 700.0,
                bottleneck_speed_mps: None,
                accel_noise_mps2: 0.15,
                warmup_s: 90.0,
                ..common
            },
            Congestion::Medium => common,
            Congestion::High => TrafficParams {
                desired_speed_mps: 13.0,
                time_headway_s: 2.2,
                min_gap_m: 4.0,
                inflow_veh_per_h_per_lane: 1800.0,
                bottleneck_start: 0.5,
                bottleneck_speed_mps: Some(10.0),
                ..common
            },
        }
    }

    /// Checks every field; the error names the first invalid one.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("desired_speed_mps", self.desired_speed_mps),
            ("time_headway_s", self.time_headway_s),
            ("min_gap_m", self.min_gap_m),
            ("max_accel_mps2", self.max_accel_mps2),
            ("comfort_decel_mps2", self.comfort_decel_mps2),
            ("safe_decel_mps2", self.safe_decel_mps2),
            ("lane_change_min_s", self.lane_change_min_s),
            ("lane_change_max_s", self.lane_change_max_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(name, format!("must be a positive number, got {v}")));
            }
        }
        let non_negative = [
            ("desired_speed_spread", self.desired_speed_spread),
            ("coolness", self.coolness),
            ("politeness", self.politeness),
            ("route_bias_mps2", self.route_bias_mps2),
            ("lane_change_threshold_mps2", self.lane_change_threshold_mps2),
            ("lane_change_cooldown_s", self.lane_change_cooldown_s),
            ("inflow_veh_per_h_per_lane", self.inflow_veh_per_h_per_lane),
            ("accel_noise_mps2", self.accel_noise_mps2),
            ("lateral_wander_ft", self.lateral_wander_ft),
            ("warmup_s", self.warmup_s),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(name, format!("must be a number ≥ 0, got {v}")));
            }
        }
        if self.desired_speed_spread > 0.3 {
            return Err(invalid(
                "desired_speed_spread",
                format!("must be at most 0.3, got {}", self.desired_speed_spread),
            ));
        }
        if self.coolness > 1.0 {
            return Err(invalid("coolness", format!("must be in 0..=1, got {}", self.coolness)));
        }
        if self.lane_change_max_s < self.lane_change_min_s {
            return Err(invalid(
                "lane_change_max_s",
                format!(
                    "must be ≥ lane_change_min_s ({}), got {}",
                    self.lane_change_min_s, self.lane_change_max_s
                ),
            ));
        }
        if !(0.0..0.9).contains(&self.bottleneck_lane_spread) {
            return Err(invalid(
                "bottleneck_lane_spread",
                format!("must be in 0..0.9, got {}", self.bottleneck_lane_spread),
            ));
        }
        if !(0.0..=1.0).contains(&self.bottleneck_start) {
            return Err(invalid(
                "bottleneck_start",
                format!("must be a fraction in 0..=1, got {}", self.bottleneck_start),
            ));
        }
        if let Some(v) = self.bottleneck_speed_mps
            && !(v.is_finite() && v > 0.0)
        {
            return Err(invalid(
                "bottleneck_speed_mps",
                format!("must be a positive number, got {v}"),
            ));
        }
        for (name, v) in [
            ("truck_share", self.truck_share),
            ("motorcycle_share", self.motorcycle_share),
            ("route_share", self.route_share),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(name, format!("must be a fraction in 0..=1, got {v}")));
            }
        }
        if self.truck_share + self.motorcycle_share > 1.0 {
            return Err(invalid(
                "truck_share",
                "truck_share + motorcycle_share must be at most 1".to_string(),
            ));
        }
        if self.warmup_s > 3600.0 {
            return Err(invalid(
                "warmup_s",
                format!("must be at most 3600, got {}", self.warmup_s),
            ));
        }
        Ok(())
    }
}

fn invalid(field: &str, message: String) -> Error {
    Error::invalid(format!("synth.{field}"), message)
}

/// What to simulate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    /// Site whose geometry (lanes, section length) and recording day are used (default
    /// `us-101`).
    pub location: Location,
    /// Traffic level (default `medium`).
    pub congestion: Congestion,
    /// Recorded duration, minutes; 15 is one NGSIM window (default 15.0, at most
    /// [`MAX_MINUTES`]).
    pub minutes: f64,
    /// Seed of the random generator; the same configuration and seed give identical rows
    /// (default 1).
    pub seed: u64,
    /// Start of the recorded window in minutes after local midnight, which sets
    /// `Global_Time` so that the rows parse into that window (default: the site's first
    /// standard window, e.g. 470 = 07:50 for US-101).
    pub window_start_minutes: Option<u32>,
    /// Model parameters (default: [`TrafficParams::for_congestion`] of `congestion`).
    pub params: Option<TrafficParams>,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            location: Location::Us101,
            congestion: Congestion::Medium,
            minutes: 15.0,
            seed: 1,
            window_start_minutes: None,
            params: None,
        }
    }
}

impl SynthConfig {
    /// The parameters in effect: `params`, or the congestion level's defaults.
    pub fn resolved_params(&self) -> TrafficParams {
        self.params.clone().unwrap_or_else(|| TrafficParams::for_congestion(self.congestion))
    }

    /// The window start in effect, minutes after local midnight.
    pub fn window_start(&self) -> u32 {
        self.window_start_minutes
            .or_else(|| self.location.windows().first().map(|w| w.0))
            .unwrap_or(0)
    }

    /// Checks the configuration; the error names the first invalid field.
    pub fn validate(&self) -> Result<()> {
        if !(self.minutes.is_finite() && self.minutes > 0.0) {
            return Err(invalid("minutes", format!("must be > 0, got {}", self.minutes)));
        }
        if self.minutes > MAX_MINUTES {
            return Err(invalid(
                "minutes",
                format!(
                    "must be at most {MAX_MINUTES} (rows are held in memory), got {}",
                    self.minutes
                ),
            ));
        }
        if let Some(m) = self.window_start_minutes
            && m >= 24 * 60
        {
            return Err(invalid(
                "window_start_minutes",
                format!("must be below 1440 (minutes after midnight), got {m}"),
            ));
        }
        self.resolved_params().validate()
    }

    /// Number of frames recorded (10 per second).
    pub fn frames(&self) -> u32 {
        (self.minutes * 60.0 * f64::from(FPS)).round().max(1.0) as u32
    }
}

/// One synthetic row, in NGSIM units (feet, ft/s, ft/s²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthRow {
    /// `Vehicle_ID`.
    pub vehicle: u32,
    /// `Frame_ID`, from 1.
    pub frame: u32,
    /// `Total_Frames`: rows of this vehicle.
    pub total_frames: u32,
    /// `Global_Time`, epoch milliseconds.
    pub global_time: i64,
    /// `Local_X`: lateral position of the front centre from the left road edge, feet.
    pub local_x: f64,
    /// `Local_Y`: longitudinal position of the front centre from the section start, feet.
    pub local_y: f64,
    /// `v_length`, feet.
    pub v_length: f32,
    /// `v_Width`, feet.
    pub v_width: f32,
    /// `v_Class`: 1 motorcycle, 2 car, 3 truck.
    pub v_class: u8,
    /// `v_Vel`, ft/s.
    pub v_vel: f32,
    /// `v_Acc`, ft/s².
    pub v_acc: f32,
    /// `Lane_ID`: `ceil(Local_X / 12 ft)`, clipped to the site's lanes (1 = leftmost).
    pub lane_id: u8,
    /// `Preceding`: the vehicle ahead with the same `Lane_ID`, 0 if none.
    pub preceding: u32,
    /// `Following`: the vehicle behind with the same `Lane_ID`, 0 if none.
    pub following: u32,
    /// `Space_Headway`: front-to-front distance to `preceding`, feet (0 if none).
    pub space_headway: f32,
    /// `Time_Headway`: `space_headway / v_Vel`, seconds (0 if none, 9999.99 when stopped).
    pub time_headway: f32,
}

/// Which NGSIM layout [`write`] produces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SynthFormat {
    /// data.transportation.gov export: header line and 25 comma-separated columns.
    Export,
    /// Research release: 18 space-separated columns, no header.
    Research,
}

/// What [`write_file`] produced.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SynthSummary {
    /// Rows written.
    pub rows: usize,
    /// Distinct vehicles.
    pub vehicles: usize,
    /// Frames spanned (the largest `Frame_ID`).
    pub frames: u32,
    /// Mean of `v_Vel` over all rows, m/s.
    pub mean_speed_mps: f64,
    /// Vehicles whose `Lane_ID` changes at least once.
    pub vehicles_changing_lanes: usize,
}

/// Summarizes simulated rows (sorted by vehicle, as [`simulate`] returns them).
pub fn summarize(rows: &[SynthRow]) -> SynthSummary {
    let mut vehicles = 0;
    let mut changers = 0;
    let mut changed = false;
    let mut speed_sum = 0.0;
    let mut frames = 0;
    for (k, r) in rows.iter().enumerate() {
        let prev = k.checked_sub(1).map(|p| &rows[p]).filter(|p| p.vehicle == r.vehicle);
        match prev {
            None => {
                vehicles += 1;
                changed = false;
            }
            Some(p) if p.lane_id != r.lane_id && !changed => {
                changed = true;
                changers += 1;
            }
            Some(_) => {}
        }
        speed_sum += f64::from(r.v_vel);
        frames = frames.max(r.frame);
    }
    SynthSummary {
        rows: rows.len(),
        vehicles,
        frames,
        mean_speed_mps: if rows.is_empty() {
            0.0
        } else {
            speed_sum / rows.len() as f64 * M_PER_FT
        },
        vehicles_changing_lanes: changers,
    }
}

/// One driver's IDM/MOBIL parameters (SI).
#[derive(Debug, Clone, Copy)]
struct Driver {
    /// Desired speed on the open road.
    v0: f64,
    /// Desired speed inside the bottleneck.
    v0_bottleneck: f64,
    t: f64,
    s0: f64,
    a: f64,
    b: f64,
    /// `2 √(a b)`, the denominator of IDM's dynamic term.
    two_sqrt_ab: f64,
}

/// A lane change in progress.
#[derive(Debug, Clone, Copy)]
struct LaneChange {
    to: usize,
    elapsed: f64,
    duration: f64,
}

#[derive(Debug)]
struct Vehicle {
    id: u32,
    class: u8,
    length_ft: f32,
    width_ft: f32,
    length: f64,
    drv: Driver,
    /// Front position, metres from the section start.
    y: f64,
    v: f64,
    /// Acceleration applied in the last step.
    acc: f64,
    /// Lateral position of the centre line, metres from the left edge.
    x: f64,
    /// Current lane (0-based); during a change, the lane being left.
    lane: usize,
    lc: Option<LaneChange>,
    cooldown: f64,
    /// Lane the driver must reach (an exit or a connecting road beyond the section).
    route: Option<usize>,
    /// Lateral wander: (amplitude m, angular frequency rad/s, phase) of two sinusoids.
    wander: [(f64, f64, f64); 2],
    wander_max: f64,
    noise: f64,
    rows: Vec<SynthRow>,
}

impl Vehicle {
    /// Lanes the vehicle occupies: its lane, and the target lane during a change.
    fn lanes(&self) -> (usize, Option<usize>) {
        (self.lane, self.lc.map(|c| c.to))
    }
}

/// Quintic smoothstep: zero lateral speed and acceleration at both ends of a lane change.
#[inline]
fn smooth(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}

#[inline]
fn lane_centre(lane: usize) -> f64 {
    (lane as f64 + 0.5) * LANE_WIDTH_M
}

struct Sim {
    p: TrafficParams,
    lanes: usize,
    section: f64,
    y_min: f64,
    y_max: f64,
    bottleneck_y: Option<f64>,
    /// Per lane, the factor on the bottleneck speed.
    lane_factor: Vec<f64>,
    vehs: Vec<Vehicle>,
    /// Per lane, vehicle indices ascending in `y`; a changing vehicle is in both its lanes.
    lists: Vec<Vec<usize>>,
    /// Per vehicle, its leader in its own lane and in its target lane.
    leaders: Vec<[Option<usize>; 2]>,
    pending: Vec<VecDeque<Vehicle>>,
    next_arrival: Vec<f64>,
    rng: StdRng,
    next_id: u32,
    time: f64,
    step: u64,
    finished: Vec<Vec<SynthRow>>,
    // Scratch buffers reused every step.
    acc: Vec<f64>,
    y_new: Vec<f64>,
    v_new: Vec<f64>,
    /// Per `Lane_ID`, the recorded vehicles: (index, y m, Local_X ft, Lane_ID).
    rec: Vec<Vec<(usize, f64, f64, u8)>>,
    built: Vec<(usize, SynthRow)>,
}

impl Sim {
    fn new(cfg: &SynthConfig, p: TrafficParams) -> Sim {
        let section = cfg.location.section_length_m();
        let lanes = cfg.location.road_lanes().max(1) as usize;
        let bottleneck_y = p.bottleneck_speed_mps.map(|_| p.bottleneck_start * section);
        // The merge that causes the bottleneck is on the right: right lanes discharge slower.
        let lane_factor = (0..lanes)
            .map(|l| {
                let pos = if lanes > 1 { l as f64 / (lanes - 1) as f64 } else { 0.5 };
                1.0 + p.bottleneck_lane_spread * (1.0 - 2.0 * pos)
            })
            .collect();
        Sim {
            p,
            lanes,
            section,
            y_min: -RUN_IN_M,
            y_max: section + RUN_OUT_M,
            bottleneck_y,
            lane_factor,
            vehs: Vec::new(),
            lists: vec![Vec::new(); lanes],
            leaders: Vec::new(),
            pending: (0..lanes).map(|_| VecDeque::new()).collect(),
            next_arrival: vec![0.0; lanes],
            rng: StdRng::seed_from_u64(cfg.seed),
            next_id: 1,
            time: 0.0,
            step: 0,
            finished: Vec::new(),
            acc: Vec::new(),
            y_new: Vec::new(),
            v_new: Vec::new(),
            rec: vec![Vec::new(); lanes],
            built: Vec::new(),
        }
    }

    fn normal(&mut self) -> f64 {
        self.rng.sample(StandardNormal)
    }

    /// A normal draw around `mean` with relative spread `rel`, kept within ±2.5 spreads.
    fn around(&mut self, mean: f64, rel: f64) -> f64 {
        mean * (1.0 + rel * self.normal().clamp(-2.5, 2.5))
    }

    /// Draws a new vehicle (class, size, driver) in `lane`, not yet placed.
    fn draw_vehicle(&mut self, lane: usize) -> Vehicle {
        let p = &self.p;
        let (moto, truck) = (p.motorcycle_share, p.truck_share);
        let (v0_mean, spread, t_mean, s0_mean, a_mean, b) = (
            p.desired_speed_mps,
            p.desired_speed_spread,
            p.time_headway_s,
            p.min_gap_m,
            p.max_accel_mps2,
            p.comfort_decel_mps2,
        );
        let v0_b_mean = p.bottleneck_speed_mps.unwrap_or(f64::INFINITY);
        let wander_ft = p.lateral_wander_ft;
        let route_share = p.route_share;
        let u: f64 = self.rng.random();
        let class = if u < moto {
            1
        } else if u < moto + truck {
            3
        } else {
            2
        };
        let (length_ft, width_ft) = match class {
            1 => (self.around(7.0, 0.07), self.around(2.8, 0.1)),
            3 => (self.rng.random_range(30.0..60.0), self.around(8.2, 0.02)),
            _ => (
                (15.8 + 1.1 * self.normal()).clamp(13.5, 19.0),
                (6.5 + 0.3 * self.normal()).clamp(5.6, 7.4),
            ),
        };
        let length_ft = (length_ft * 10.0).round() / 10.0;
        let width_ft = (width_ft * 10.0).round() / 10.0;
        // Trucks are slower, keep longer gaps and accelerate gently; motorcycles are brisk.
        let (v0_k, t_k, s0_k, a_k) = match class {
            1 => (1.05, 0.9, 0.8, 1.4),
            3 => (0.9, 1.2, 1.3, 0.6),
            _ => (1.0, 1.0, 1.0, 1.0),
        };
        let f = 1.0 + spread * self.normal().clamp(-2.5, 2.5);
        let v0 = v0_mean * f * v0_k;
        let v0_bottleneck = v0_b_mean * f;
        let t = self.around(t_mean, 0.12) * t_k;
        let s0 = self.around(s0_mean, 0.15) * s0_k;
        let a = self.around(a_mean, 0.1) * a_k;
        let drv = Driver { v0, v0_bottleneck, t, s0, a, b, two_sqrt_ab: 2.0 * (a * b).sqrt() };
        let length = length_ft * M_PER_FT;
        let width = width_ft * M_PER_FT;
        let wander_max = ((LANE_WIDTH_M - width) / 2.0 - WANDER_MARGIN_M).max(0.0);
        let route = if self.rng.random::<f64>() < route_share {
            Some(self.rng.random_range(0..self.lanes))
        } else {
            None
        };
        let mut wander = [(0.0, 0.0, 0.0); 2];
        for w in &mut wander {
            let amp = wander_ft * M_PER_FT * self.rng.random_range(0.3..1.0);
            let period: f64 = self.rng.random_range(8.0..30.0);
            let phase = self.rng.random_range(0.0..std::f64::consts::TAU);
            *w = (amp, std::f64::consts::TAU / period, phase);
        }
        Vehicle {
            id: 0,
            class,
            length_ft: length_ft as f32,
            width_ft: width_ft as f32,
            length,
            drv,
            y: 0.0,
            v: 0.0,
            acc: 0.0,
            x: lane_centre(lane),
            lane,
            lc: None,
            cooldown: 0.0,
            route,
            wander,
            wander_max,
            noise: 0.0,
            rows: Vec::new(),
        }
    }

    /// Desired speed of a driver at position `y` in `lane`.
    #[inline]
    fn desired(&self, d: &Driver, y: f64, lane: usize) -> f64 {
        match self.bottleneck_y {
            None => d.v0,
            Some(start) => {
                let vb = (d.v0_bottleneck * self.lane_factor[lane]).min(d.v0);
                if y >= start {
                    vb
                } else if y > start - BOTTLENECK_RAMP_M {
                    let w = (start - y) / BOTTLENECK_RAMP_M;
                    vb + (d.v0 - vb) * w
                } else {
                    d.v0
                }
            }
        }
    }

    /// Acceleration of vehicle `i` behind `leader` (or on a free road): IDM blended with
    /// the constant-acceleration heuristic (the "ACC model" of Kesting, Treiber & Helbing
    /// 2010). Plain IDM brakes hard whenever a gap becomes small, even when the leader that
    /// just cut in is not slower; human drivers (and the NGSIM data) accept such gaps and
    /// reopen them gently, which is what makes lane changes into dense queues possible.
    #[inline]
    fn idm(&self, i: usize, leader: Option<usize>) -> f64 {
        let me = &self.vehs[i];
        let d = &me.drv;
        let v0 = self.desired(d, me.y, me.lane);
        let v = me.v;
        let r = v / v0;
        let r2 = r * r;
        // Clipped so that entering the bottleneck means comfortable, not emergency, braking.
        let free = (d.a * (1.0 - r2 * r2)).max(-d.b);
        let Some(j) = leader else {
            return free;
        };
        let l = &self.vehs[j];
        let s = (l.y - l.length - me.y).max(0.1);
        let s_star = d.s0 + (v * d.t + v * (v - l.v) / d.two_sqrt_ab).max(0.0);
        let q = s_star / s;
        let a_idm = free - d.a * q * q;
        let c = self.p.coolness;
        if c <= 0.0 {
            return a_idm.max(-MAX_DECEL);
        }
        let a_l = l.acc.min(d.a);
        let denom = l.v * l.v - 2.0 * s * a_l;
        let a_cah = if l.v * (v - l.v) <= -2.0 * s * a_l && denom > 1e-9 {
            v * v * a_l / denom
        } else {
            let dv = (v - l.v).max(0.0);
            a_l - dv * dv / (2.0 * s)
        };
        let a = if a_idm >= a_cah {
            a_idm
        } else {
            (1.0 - c) * a_idm + c * (a_cah + d.b * ((a_idm - a_cah) / d.b).tanh())
        };
        a.max(-MAX_DECEL)
    }

    /// Rebuilds the per-lane order and every vehicle's leaders.
    fn build_lists(&mut self) {
        for l in &mut self.lists {
            l.clear();
        }
        for (i, v) in self.vehs.iter().enumerate() {
            let (a, b) = v.lanes();
            self.lists[a].push(i);
            if let Some(b) = b {
                self.lists[b].push(i);
            }
        }
        let vehs = &self.vehs;
        for l in &mut self.lists {
            // Ties broken by id so that the order, and hence the output, is deterministic.
            l.sort_unstable_by(|&a, &b| {
                vehs[a].y.total_cmp(&vehs[b].y).then(vehs[a].id.cmp(&vehs[b].id))
            });
        }
        self.leaders.clear();
        self.leaders.resize(self.vehs.len(), [None, None]);
        for (lane, l) in self.lists.iter().enumerate() {
            for (k, &i) in l.iter().enumerate() {
                let slot = usize::from(self.vehs[i].lane != lane);
                self.leaders[i][slot] = l.get(k + 1).copied();
            }
        }
    }

    fn accelerations(&mut self) {
        let rho = (-DT / NOISE_TAU_S).exp();
        let kick = self.p.accel_noise_mps2 * (1.0 - rho * rho).sqrt();
        self.acc.clear();
        for i in 0..self.vehs.len() {
            let [l0, l1] = self.leaders[i];
            let mut a = self.idm(i, l0);
            if self.vehs[i].lc.is_some() {
                a = a.min(self.idm(i, l1));
            }
            let z = self.normal();
            let v = &mut self.vehs[i];
            v.noise = v.noise * rho + kick * z;
            self.acc.push((a + v.noise).clamp(-MAX_DECEL, v.drv.a * 1.2));
        }
    }

    /// Where `i` would slot into `lane`: (leader, follower).
    fn neighbours_in(&self, lane: usize, i: usize) -> (Option<usize>, Option<usize>) {
        let list = &self.lists[lane];
        let me = &self.vehs[i];
        let k = list.partition_point(|&j| {
            let o = &self.vehs[j];
            (o.y, o.id) < (me.y, me.id)
        });
        let leader = list[k..].iter().copied().find(|&j| j != i);
        let follower = list[..k].last().copied();
        (leader, follower)
    }

    /// MOBIL: the lane `i` should move to, if any.
    fn mobil(&self, i: usize) -> Option<(usize, usize)> {
        let me = &self.vehs[i];
        let p = &self.p;
        let (leader, follower) = self.neighbours_in(me.lane, i);
        let a_me = self.idm(i, leader);
        // The old follower gains the gap the changer leaves.
        let old_follower_gain = match follower {
            Some(f) => self.idm(f, leader) - self.idm(f, Some(i)),
            None => 0.0,
        };
        let mut best: Option<(f64, usize, usize)> = None;
        let candidates = [me.lane.checked_sub(1), Some(me.lane + 1).filter(|&l| l < self.lanes)];
        // Drivers with a route change only towards it, and more eagerly near the end.
        let urgency = ((me.y - self.y_min) / (self.section - self.y_min)).clamp(0.2, 1.0);
        for target in candidates.into_iter().flatten() {
            let bias = match me.route {
                None => 0.0,
                Some(r) if r.abs_diff(target) < r.abs_diff(me.lane) => p.route_bias_mps2 * urgency,
                Some(_) => continue,
            };
            let (nl, nf) = self.neighbours_in(target, i);
            if let Some(l) = nl {
                let o = &self.vehs[l];
                if o.y - o.length - me.y < me.drv.s0 * 0.5 {
                    continue;
                }
            }
            if let Some(f) = nf {
                let o = &self.vehs[f];
                if me.y - me.length - o.y < o.drv.s0 * 0.5 {
                    continue;
                }
            }
            let a_new = self.idm(i, nl);
            if a_new < -p.safe_decel_mps2 {
                continue;
            }
            let new_follower_gain = match nf {
                Some(f) => {
                    let after = self.idm(f, Some(i));
                    if after < -p.safe_decel_mps2 {
                        continue;
                    }
                    after - self.idm(f, nl)
                }
                None => 0.0,
            };
            let incentive =
                a_new - a_me + p.politeness * (new_follower_gain + old_follower_gain) + bias;
            if incentive > p.lane_change_threshold_mps2
                && best.is_none_or(|(b, _, _)| incentive > b)
            {
                let k = self.lists[target].partition_point(|&j| {
                    let o = &self.vehs[j];
                    (o.y, o.id) < (me.y, me.id)
                });
                best = Some((incentive, target, k));
            }
        }
        best.map(|(_, target, k)| (target, k))
    }

    fn lane_changes(&mut self) {
        for i in 0..self.vehs.len() {
            let v = &self.vehs[i];
            if v.lc.is_some()
                || v.cooldown > 0.0
                || v.v < 1.0
                || !(self.y_min + 20.0..=self.section).contains(&v.y)
                || !(self.step + u64::from(v.id)).is_multiple_of(MOBIL_PERIOD)
            {
                continue;
            }
            if let Some((target, k)) = self.mobil(i) {
                let duration =
                    self.rng.random_range(self.p.lane_change_min_s..=self.p.lane_change_max_s);
                self.vehs[i].lc = Some(LaneChange { to: target, elapsed: 0.0, duration });
                // Later decisions in this step must see the new occupant of the target lane.
                self.lists[target].insert(k, i);
            }
        }
    }

    fn integrate(&mut self) {
        self.y_new.clear();
        self.v_new.clear();
        for (veh, &a) in self.vehs.iter().zip(&self.acc) {
            let (v, y) = (veh.v, veh.y);
            let v1 = v + a * DT;
            let (v1, dy) = if v1 >= 0.0 {
                (v1, v * DT + 0.5 * a * DT * DT)
            } else {
                // Stops within the step: travels only its stopping distance.
                (0.0, if a < 0.0 { -v * v / (2.0 * a) } else { 0.0 })
            };
            self.y_new.push(y + dy.max(0.0));
            self.v_new.push(v1);
        }
        // Last-resort guard against overlaps, front to back in every lane.
        for list in &self.lists {
            for k in (0..list.len().saturating_sub(1)).rev() {
                let (f, l) = (list[k], list[k + 1]);
                let limit = self.y_new[l] - self.vehs[l].length - MIN_SPACE_M;
                if self.y_new[f] > limit {
                    self.y_new[f] = limit.max(self.vehs[f].y);
                    self.v_new[f] = self.v_new[f].min(self.v_new[l]);
                }
            }
        }
        let t = self.time + DT;
        for (i, v) in self.vehs.iter_mut().enumerate() {
            v.acc = (self.v_new[i] - v.v) / DT;
            v.v = self.v_new[i];
            v.y = self.y_new[i];
            v.cooldown -= DT;
            let mut base = lane_centre(v.lane);
            if let Some(mut c) = v.lc {
                c.elapsed += DT;
                if c.elapsed >= c.duration {
                    v.lane = c.to;
                    v.lc = None;
                    v.cooldown = self.p.lane_change_cooldown_s;
                    base = lane_centre(v.lane);
                } else {
                    let from = lane_centre(v.lane);
                    base = from + (lane_centre(c.to) - from) * smooth(c.elapsed / c.duration);
                    v.lc = Some(c);
                }
            }
            let offset: f64 = v.wander.iter().map(|&(amp, w, ph)| amp * (w * t + ph).sin()).sum();
            v.x = base + offset.clamp(-v.wander_max, v.wander_max);
        }
        self.time = t;
    }

    /// Poisson arrivals, and insertion at the entry where the gap is safe.
    fn inflow(&mut self) {
        let rate = self.p.inflow_veh_per_h_per_lane / 3600.0;
        for lane in 0..self.lanes {
            if rate > 0.0 {
                while self.next_arrival[lane] <= self.time {
                    let gap =
                        Exp::new(rate).map(|e| e.sample(&mut self.rng)).unwrap_or(f64::INFINITY);
                    self.next_arrival[lane] += gap;
                    if self.pending[lane].len() < PENDING_CAP {
                        let v = self.draw_vehicle(lane);
                        self.pending[lane].push_back(v);
                    }
                }
            }
            let Some(cand) = self.pending[lane].front() else { continue };
            let leader = self.lists[lane].first().copied();
            let y = self.y_min;
            let v0 = self.desired(&cand.drv, y, lane);
            let speed = match leader {
                Some(j) => {
                    let l = &self.vehs[j];
                    let gap = l.y - l.length - y;
                    let v = l.v.min(v0);
                    if gap < cand.drv.s0 + v * cand.drv.t {
                        continue;
                    }
                    v
                }
                None => v0,
            };
            if let Some(mut v) = self.pending[lane].pop_front() {
                v.y = y;
                v.v = speed;
                v.id = self.next_id;
                self.next_id += 1;
                let i = self.vehs.len();
                self.vehs.push(v);
                self.lists[lane].insert(0, i);
            }
        }
    }

    /// Fills the road with traffic near the level's steady state, so that a short warm-up
    /// suffices.
    fn prefill(&mut self) {
        let p = &self.p;
        let rate = p.inflow_veh_per_h_per_lane / 3600.0;
        let vb = p.bottleneck_speed_mps.unwrap_or(p.desired_speed_mps).min(p.desired_speed_mps);
        // A demand above the bottleneck's (rough) capacity means a queue back to the entry:
        // start with one everywhere. Otherwise start near the speeds drivers want, at the
        // spacing the demand implies.
        let queue_speed = 0.8 * vb;
        // 5 m: a typical vehicle length.
        let capacity = queue_speed / (p.min_gap_m + queue_speed * p.time_headway_s + 5.0);
        let saturated = p.bottleneck_speed_mps.is_some() && rate > capacity;
        // Only its desired speeds matter here.
        let mean = Driver {
            v0: p.desired_speed_mps,
            v0_bottleneck: vb,
            t: p.time_headway_s,
            s0: p.min_gap_m,
            a: p.max_accel_mps2,
            b: p.comfort_decel_mps2,
            two_sqrt_ab: 1.0,
        };
        let mut placed: Vec<Vehicle> = Vec::new();
        for lane in 0..self.lanes {
            let mut y = self.y_max - 1.0;
            while y >= self.y_min {
                let mut v = self.draw_vehicle(lane);
                let speed =
                    if saturated { queue_speed } else { 0.9 * self.desired(&mean, y, lane) };
                let spacing_eq = v.drv.s0 + speed * v.drv.t + v.length;
                let spacing = if saturated || rate <= 0.0 {
                    spacing_eq * self.rng.random_range(1.0..1.3)
                } else {
                    spacing_eq.max(speed / rate * self.rng.random_range(0.6..1.4))
                };
                v.y = y;
                v.v = speed.min(v.drv.v0);
                placed.push(v);
                y -= spacing;
            }
        }
        // Ids grow with entry time, as in NGSIM: the farthest downstream entered first.
        placed.sort_by(|a, b| b.y.total_cmp(&a.y).then(a.lane.cmp(&b.lane)));
        for mut v in placed {
            v.id = self.next_id;
            self.next_id += 1;
            self.vehs.push(v);
        }
        self.next_arrival.fill(self.time);
    }

    fn record(&mut self, frame: u32, global_time: i64) {
        for l in &mut self.rec {
            l.clear();
        }
        let lanes = self.lanes;
        for (i, v) in self.vehs.iter().enumerate() {
            if !(0.0..=self.section).contains(&v.y) {
                continue;
            }
            let x_ft = v.x / M_PER_FT;
            let lane = ((x_ft / 12.0).ceil() as i64).clamp(1, lanes as i64) as u8;
            self.rec[usize::from(lane) - 1].push((i, v.y, x_ft, lane));
        }
        for l in &mut self.rec {
            l.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        }
        // Rows are built from shared borrows first, then pushed to their vehicles.
        let mut built = std::mem::take(&mut self.built);
        built.clear();
        for (lane, l) in self.rec.iter().enumerate() {
            for (k, e) in l.iter().enumerate() {
                built.push((e.0, self.row_at(lane, k, frame, global_time)));
            }
        }
        for &(i, row) in &built {
            self.vehs[i].rows.push(row);
        }
        self.built = built;
    }

    fn row_at(&self, lane: usize, k: usize, frame: u32, global_time: i64) -> SynthRow {
        let l = &self.rec[lane];
        let (i, y, x_ft, lane_id) = l[k];
        let v = &self.vehs[i];
        let vel = v.v / M_PER_FT;
        let (preceding, space, time) = match l.get(k + 1) {
            Some(&(j, yj, _, _)) => {
                let s = (yj - y) / M_PER_FT;
                (self.vehs[j].id, s, if vel > 0.01 { (s / vel).min(9999.99) } else { 9999.99 })
            }
            None => (0, 0.0, 0.0),
        };
        SynthRow {
            vehicle: v.id,
            frame,
            total_frames: 0,
            global_time,
            local_x: x_ft,
            local_y: y / M_PER_FT,
            v_length: v.length_ft,
            v_width: v.width_ft,
            v_class: v.class,
            v_vel: vel as f32,
            v_acc: (v.acc / M_PER_FT) as f32,
            lane_id,
            preceding,
            following: k.checked_sub(1).map_or(0, |b| self.vehs[l[b].0].id),
            space_headway: space as f32,
            time_headway: time as f32,
        }
    }

    fn finish_track(finished: &mut Vec<Vec<SynthRow>>, mut rows: Vec<SynthRow>) {
        if rows.is_empty() {
            return;
        }
        let total = rows.len() as u32;
        for r in &mut rows {
            r.total_frames = total;
        }
        finished.push(rows);
    }

    fn remove_exited(&mut self) {
        let mut i = 0;
        while i < self.vehs.len() {
            if self.vehs[i].y > self.y_max {
                let v = self.vehs.swap_remove(i);
                Self::finish_track(&mut self.finished, v.rows);
            } else {
                i += 1;
            }
        }
    }

    fn step(&mut self, record: Option<(u32, i64)>) {
        self.build_lists();
        self.accelerations();
        self.lane_changes();
        self.integrate();
        self.inflow();
        if let Some((frame, time)) = record {
            self.record(frame, time);
        }
        self.remove_exited();
        self.step += 1;
    }
}

/// Runs the simulation and returns its rows, sorted by vehicle then frame.
pub fn simulate(cfg: &SynthConfig) -> Result<Vec<SynthRow>> {
    cfg.validate()?;
    let p = cfg.resolved_params();
    let warmup = (p.warmup_s * f64::from(FPS)).round() as u64;
    let frames = cfg.frames();
    let origin = nominal_start_ms(cfg.location, cfg.window_start());
    let mut sim = Sim::new(cfg, p);
    sim.prefill();
    for _ in 0..warmup {
        sim.step(None);
    }
    for frame in 1..=frames {
        sim.step(Some((frame, origin + 100 * i64::from(frame))));
    }
    let mut tracks = std::mem::take(&mut sim.finished);
    for v in sim.vehs.drain(..) {
        Sim::finish_track(&mut tracks, v.rows);
    }
    // `finish_track` keeps only non-empty tracks.
    tracks.sort_unstable_by_key(|t| t[0].vehicle);
    let total = tracks.iter().map(Vec::len).sum();
    let mut rows = Vec::with_capacity(total);
    for t in tracks {
        rows.extend_from_slice(&t);
    }
    Ok(rows)
}

/// Appends an unsigned integer in decimal.
#[inline]
fn push_u64(buf: &mut Vec<u8>, mut v: u64) {
    let mut tmp = [0u8; 20];
    let mut i = tmp.len();
    loop {
        i -= 1;
        tmp[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    buf.extend_from_slice(&tmp[i..]);
}

#[inline]
fn push_i64(buf: &mut Vec<u8>, v: i64) {
    if v < 0 {
        buf.push(b'-');
    }
    push_u64(buf, v.unsigned_abs());
}

/// Appends `v` with exactly three decimals (NGSIM's style), without a `-0.000`.
#[inline]
fn push_fixed3(buf: &mut Vec<u8>, v: f64) {
    let scaled = if v.is_finite() { (v * 1000.0).round() } else { 0.0 };
    let m = scaled as i64;
    if m < 0 {
        buf.push(b'-');
    }
    let m = m.unsigned_abs();
    push_u64(buf, m / 1000);
    let frac = m % 1000;
    buf.extend_from_slice(&[
        b'.',
        b'0' + (frac / 100) as u8,
        b'0' + (frac / 10 % 10) as u8,
        b'0' + (frac % 10) as u8,
    ]);
}

/// Writes `rows` in one of the NGSIM layouts. Rows are formatted into a reused buffer and
/// handed to `out` in large blocks, so `out` need not be buffered.
pub fn write(
    rows: &[SynthRow],
    location: Location,
    format: SynthFormat,
    out: &mut impl Write,
) -> std::io::Result<()> {
    const BLOCK: usize = 1 << 16;
    let mut buf: Vec<u8> = Vec::with_capacity(BLOCK + 512);
    let (sep, tail): (&[u8], &[u8]) = match format {
        SynthFormat::Export => {
            buf.extend_from_slice(EXPORT_COLUMNS.join(",").as_bytes());
            buf.push(b'\n');
            (b",", location.name().as_bytes())
        }
        SynthFormat::Research => (b"  ", b""),
    };
    for r in rows {
        push_u64(&mut buf, u64::from(r.vehicle));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.frame));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.total_frames));
        buf.extend_from_slice(sep);
        push_i64(&mut buf, r.global_time);
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, r.local_x);
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, r.local_y);
        buf.extend_from_slice(sep);
        match format {
            // No state-plane geometry: empty, as in the shipped excerpt.
            SynthFormat::Export => buf.extend_from_slice(b",,"),
            // Runs of spaces cannot carry an empty field.
            SynthFormat::Research => buf.extend_from_slice(b"0.000  0.000  "),
        }
        push_fixed3(&mut buf, f64::from(r.v_length));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.v_width));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.v_class));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.v_vel));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.v_acc));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.lane_id));
        buf.extend_from_slice(sep);
        if format == SynthFormat::Export {
            // O_Zone, D_Zone, Int_ID, Section_ID, Direction, Movement: empty.
            buf.extend_from_slice(b",,,,,,");
        }
        push_u64(&mut buf, u64::from(r.preceding));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.following));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.space_headway));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.time_headway));
        if format == SynthFormat::Export {
            buf.extend_from_slice(sep);
            buf.extend_from_slice(tail);
        }
        buf.push(b'\n');
        if buf.len() >= BLOCK {
            out.write_all(&buf)?;
            buf.clear();
        }
    }
    out.write_all(&buf)?;
    out.flush()
}

/// Simulates `cfg` and writes the rows to `path` in `format`, gzip-compressed when the name
/// ends in `.gz`.
pub fn write_file(cfg: &SynthConfig, format: SynthFormat, path: &Path) -> Result<SynthSummary> {
    let rows = simulate(cfg)?;
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let file = std::io::BufWriter::with_capacity(1 << 20, file);
    let gz = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("gz"));
    let io = |e| Error::io(path, e);
    if gz {
        // Fast compression: the files are regenerated at will, so speed beats size.
        let mut enc = flate2::write::GzEncoder::new(file, flate2::Compression::fast());
        write(&rows, cfg.location, format, &mut enc).map_err(io)?;
        enc.finish().map_err(io)?.flush().map_err(io)?;
    } else {
        let mut file = file;
        write(&rows, cfg.location, format, &mut file).map_err(io)?;
        file.flush().map_err(io)?;
    }
    Ok(summarize(&rows))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ngsim::{ParseOptions, load, window_name};

    fn cfg(congestion: Congestion, minutes: f64, seed: u64) -> SynthConfig {
        SynthConfig { congestion, minutes, seed, ..SynthConfig::default() }
    }

    fn parse_opts() -> ParseOptions {
        ParseOptions { window: None, location: Some(Location::Us101), lenient: false }
    }

    #[test]
    fn both_layouts_parse_back_into_the_named_window() {
        let c = cfg(Congestion::Medium, 2.0, 11);
        let rows = simulate(&c).unwrap();
        assert!(!rows.is_empty());
        assert!(
            rows.windows(2).all(|w| (w[0].vehicle, w[0].frame) < (w[1].vehicle, w[1].frame)),
            "rows must be sorted by vehicle then frame, without duplicates"
        );
        let start = Location::Us101.windows()[0].0;
        let origin = nominal_start_ms(Location::Us101, start);
        assert!(rows.iter().all(|r| r.global_time == origin + 100 * i64::from(r.frame)));
        assert_eq!(window_name(Location::Us101, origin), "us-101:0750-0805");
        let dir = tempfile::tempdir().unwrap();
        for (format, name) in [
            (SynthFormat::Export, "synth-us101.csv"),
            (SynthFormat::Research, "trajectories-synth.txt.gz"),
        ] {
            let path = dir.path().join(name);
            let summary = write_file(&c, format, &path).unwrap();
            assert_eq!(summary.rows, rows.len(), "{name}");
            // Strict mode: a duplicate frame or a gap in any track would be an error here.
            let (sets, report) = load(std::slice::from_ref(&path), &parse_opts()).unwrap();
            assert_eq!(sets.len(), 1, "{name}");
            let ds = &sets[0];
            assert_eq!(ds.name, "us-101:0750-0805");
            assert_eq!(ds.origin_ms, origin);
            assert_eq!(ds.rows(), rows.len());
            assert_eq!(report.rows_read as usize, rows.len());
            assert_eq!(ds.tracks.len(), summary.vehicles);
            for r in [&rows[0], &rows[rows.len() / 2], &rows[rows.len() - 1]] {
                let t = &ds.tracks[ds.track_index(r.vehicle).unwrap()];
                assert_eq!(t.len, r.total_frames);
                let k = t.row(r.frame).unwrap();
                assert!((f64::from(ds.y[k]) - r.local_y * M_PER_FT).abs() < 1e-3);
                assert!((f64::from(ds.x[k]) - r.local_x * M_PER_FT).abs() < 1e-3);
                assert!((f64::from(ds.speed[k]) - f64::from(r.v_vel) * M_PER_FT).abs() < 1e-3);
                assert_eq!(ds.lane[k], r.lane_id);
            }
        }
    }

    #[test]
    fn mean_speed_and_density_follow_the_congestion_level() {
        let mut results = Vec::new();
        for (c, lo, hi) in [
            (Congestion::Low, 10.0, 14.0),
            (Congestion::Medium, 7.0, 10.0),
            (Congestion::High, 3.0, 7.0),
        ] {
            let s = summarize(&simulate(&cfg(c, 3.0, 3)).unwrap());
            assert!(
                (lo..=hi).contains(&s.mean_speed_mps),
                "{c}: mean speed {:.2} m/s outside {lo}..{hi}",
                s.mean_speed_mps
            );
            assert!(
                s.vehicles_changing_lanes as f64 >= 0.02 * s.vehicles as f64,
                "{c}: only {} of {} vehicles change lanes",
                s.vehicles_changing_lanes,
                s.vehicles
            );
            results.push((s.mean_speed_mps, s.rows as f64 / f64::from(s.frames)));
        }
        let (low, medium, high) = (results[0], results[1], results[2]);
        assert!(low.0 > medium.0 && medium.0 > high.0, "{results:?}");
        // 1.2–1.8 M rows per 15 minutes on US-101 (9,000 frames), like a full NGSIM window.
        assert!((133.0..=200.0).contains(&high.1), "high: {:.0} vehicles per frame", high.1);
        assert!(low.1 < medium.1 && medium.1 < high.1, "{results:?}");
    }

    #[test]
    fn same_seed_same_rows_other_seed_other_rows() {
        let a = simulate(&cfg(Congestion::Low, 1.0, 9)).unwrap();
        let b = simulate(&cfg(Congestion::Low, 1.0, 9)).unwrap();
        assert_eq!(a, b);
        let c = simulate(&cfg(Congestion::Low, 1.0, 10)).unwrap();
        assert_ne!(a, c);
    }

    #[test]
    fn lane_changes_are_smooth_and_lane_id_follows_local_x() {
        let rows = simulate(&cfg(Congestion::High, 2.0, 5)).unwrap();
        let s = summarize(&rows);
        assert!(s.vehicles_changing_lanes > 0);
        let lanes = Location::Us101.road_lanes() as f64;
        let mut switches = 0;
        for (k, r) in rows.iter().enumerate() {
            assert_eq!(f64::from(r.lane_id), (r.local_x / 12.0).ceil().clamp(1.0, lanes));
            let Some(p) = k.checked_sub(1).map(|p| &rows[p]).filter(|p| p.vehicle == r.vehicle)
            else {
                continue;
            };
            assert_eq!(p.frame + 1, r.frame);
            assert!((r.local_x - p.local_x).abs() < 1.0, "lateral jump at {r:?}");
            // Around the switch of Lane_ID the vehicle is mid-manoeuvre: it has moved, but
            // far less than a lane, within a second either side.
            if p.lane_id != r.lane_id && k >= 6 && k + 5 < rows.len() {
                let (a, b) = (&rows[k - 6], &rows[k + 5]);
                if a.vehicle == r.vehicle && b.vehicle == r.vehicle {
                    let dx = (b.local_x - a.local_x).abs();
                    assert!((2.0..10.0).contains(&dx), "lane change over {dx:.2} ft in 1 s");
                    switches += 1;
                }
            }
        }
        assert!(switches > 0);
    }

    #[test]
    fn invalid_configs_are_rejected_naming_the_field() {
        let with = |f: fn(&mut TrafficParams)| {
            let mut p = TrafficParams::for_congestion(Congestion::Medium);
            f(&mut p);
            SynthConfig { params: Some(p), ..SynthConfig::default() }
        };
        let cases = [
            (SynthConfig { minutes: 0.0, ..SynthConfig::default() }, "synth.minutes"),
            (SynthConfig { minutes: -3.0, ..SynthConfig::default() }, "synth.minutes"),
            (SynthConfig { minutes: f64::NAN, ..SynthConfig::default() }, "synth.minutes"),
            (SynthConfig { minutes: 1e9, ..SynthConfig::default() }, "synth.minutes"),
            (
                SynthConfig { window_start_minutes: Some(1440), ..SynthConfig::default() },
                "synth.window_start_minutes",
            ),
            (with(|p| p.time_headway_s = -1.0), "synth.time_headway_s"),
            (with(|p| p.lane_change_max_s = 1.0), "synth.lane_change_max_s"),
            (with(|p| p.bottleneck_speed_mps = Some(0.0)), "synth.bottleneck_speed_mps"),
            (with(|p| p.truck_share = 1.5), "synth.truck_share"),
        ];
        for (c, field) in cases {
            let e = simulate(&c).unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
    }

    #[test]
    fn rows_are_written_in_both_layouts_with_ngsim_number_style() {
        let mut b = Vec::new();
        for v in [35.27, -0.0001, -1.5, 2099.9996, 0.0] {
            push_fixed3(&mut b, v);
            b.push(b' ');
        }
        push_i64(&mut b, 1_118_846_985_200);
        assert_eq!(
            String::from_utf8(b).unwrap(),
            "35.270 0.000 -1.500 2100.000 0.000 1118846985200"
        );

        let row = SynthRow {
            vehicle: 31,
            frame: 63,
            total_frames: 465,
            global_time: 1_118_846_985_200,
            local_x: 52.884,
            local_y: 38.174,
            v_length: 15.5,
            v_width: 6.9,
            v_class: 2,
            v_vel: 35.27,
            v_acc: 0.0,
            lane_id: 5,
            preceding: 0,
            following: 12,
            space_headway: 59.32,
            time_headway: 1.68,
        };
        let mut out = Vec::new();
        write(&[row], Location::Us101, SynthFormat::Export, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], EXPORT_COLUMNS.join(","));
        assert_eq!(
            lines[1],
            "31,63,465,1118846985200,52.884,38.174,,,15.500,6.900,2,35.270,0.000,5,,,,,,,0,12,\
             59.320,1.680,us-101"
        );
        let mut out = Vec::new();
        write(&[row], Location::Us101, SynthFormat::Research, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let fields: Vec<&str> = text.split_whitespace().collect();
        assert_eq!(fields.len(), crate::ngsim::RESEARCH_COLUMNS.len());
        assert_eq!(fields[13..].join(" "), "5 0 12 59.320 1.680");
    }

    #[test]
    fn config_names_and_defaults() {
        assert_eq!(Congestion::parse(" HIGH "), Some(Congestion::High));
        assert_eq!(Congestion::parse("jam"), None);
        for c in Congestion::ALL {
            assert_eq!(Congestion::parse(c.name()), Some(c));
            assert_eq!(serde_json::to_string(&c).unwrap(), format!("\"{c}\""));
        }
        let c: SynthConfig =
            serde_json::from_str(r#"{"congestion": "low", "minutes": 2}"#).unwrap();
        assert_eq!(
            (c.location, c.congestion, c.minutes, c.seed),
            (Location::Us101, Congestion::Low, 2.0, 1)
        );
        assert_eq!(c.window_start(), 470);
        assert_eq!(c.resolved_params(), TrafficParams::for_congestion(Congestion::Low));
        assert_eq!(c.frames(), 1200);
        assert!(serde_json::from_str::<SynthConfig>(r#"{"minute": 2}"#).is_err());
        let i80 = SynthConfig { location: Location::I80, ..SynthConfig::default() };
        assert_eq!(i80.window_start(), 960);
    }

    #[test]
    #[ignore = "prints the calibration and timings of every level; run with --release"]
    fn print_levels() {
        let dir = tempfile::tempdir().unwrap();
        for c in Congestion::ALL {
            let t = std::time::Instant::now();
            let rows = simulate(&cfg(c, 15.0, 7)).unwrap();
            let sim_time = t.elapsed();
            let s = summarize(&rows);
            println!("{c}: {s:?}, simulated in {sim_time:.2?}");
            let mut per = vec![(0.0, 0usize); 15];
            for r in &rows {
                let m = ((r.frame - 1) / 600) as usize;
                per[m].0 += f64::from(r.v_vel) * M_PER_FT;
                per[m].1 += 1;
            }
            let line: Vec<String> =
                per.iter().map(|(s, n)| format!("{:.1}/{}", s / *n as f64, n / 600)).collect();
            println!("  per minute (m/s / vehicles on the section): {}", line.join(" "));
            let n = rows.len() as f64;
            let hard = rows.iter().filter(|r| f64::from(r.v_acc).abs() * M_PER_FT > 3.0).count();
            let acc_sd =
                (rows.iter().map(|r| (f64::from(r.v_acc) * M_PER_FT).powi(2)).sum::<f64>() / n)
                    .sqrt();
            let max_acc = rows.iter().map(|r| r.v_acc).fold(f32::NEG_INFINITY, f32::max);
            let min_acc = rows.iter().map(|r| r.v_acc).fold(f32::INFINITY, f32::min);
            let mut max_dx: f64 = 0.0;
            let mut max_dy_err: f64 = 0.0;
            for w in rows.windows(2) {
                if w[0].vehicle == w[1].vehicle {
                    max_dx = max_dx.max((w[1].local_x - w[0].local_x).abs());
                    let pred = w[0].local_y + f64::from(w[0].v_vel) * 0.1;
                    max_dy_err = max_dy_err.max((w[1].local_y - pred).abs());
                }
            }
            let len: std::collections::HashMap<u32, f32> =
                rows.iter().map(|r| (r.vehicle, r.v_length)).collect();
            let min_gap = rows
                .iter()
                .filter(|r| r.preceding != 0)
                .map(|r| r.space_headway - len[&r.preceding])
                .fold(f32::INFINITY, f32::min);
            let stopped = rows.iter().filter(|r| r.v_vel < 1.0).count() as f64 / n;
            println!(
                "  acc sd {acc_sd:.2} m/s2, |a|>3: {:.3}%, range {min_acc:.1}..{max_acc:.1} ft/s2, max |dx|/frame {max_dx:.3} ft, max y err {max_dy_err:.3} ft, min bumper gap {min_gap:.1} ft, stopped {:.1}%",
                100.0 * hard as f64 / n,
                100.0 * stopped
            );
            // Timing only the benchmark-sized window keeps the scratch disk use small.
            let names: &[&str] =
                if c == Congestion::High { &["w.csv", "w.txt", "w.csv.gz"] } else { &[] };
            for &name in names {
                let path = dir.path().join(name);
                let format =
                    if name.contains("txt") { SynthFormat::Research } else { SynthFormat::Export };
                let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
                let t = std::time::Instant::now();
                if name.ends_with(".gz") {
                    let mut enc = flate2::write::GzEncoder::new(file, flate2::Compression::fast());
                    write(&rows, Location::Us101, format, &mut enc).unwrap();
                    enc.finish().unwrap();
                } else {
                    let mut file = file;
                    write(&rows, Location::Us101, format, &mut file).unwrap();
                }
                let size = std::fs::metadata(&path).unwrap().len();
                println!("  wrote {name}: {:.0} MB in {:.2?}", size as f64 / 1e6, t.elapsed());
            }
        }
    }
}
