//! What to simulate: the traffic level ([`Congestion`]), the model parameters
//! ([`TrafficParams`]) and the window ([`SynthConfig`]), with their checks.

use serde::{Deserialize, Serialize};

use super::MAX_MINUTES;
use crate::ngsim::Location;
use crate::units::FPS;
use crate::{Error, Result};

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
    /// Relative spread (standard deviation / mean) of the drivers' time gaps (default 0.12).
    pub time_headway_spread: f64,
    /// Mean IDM minimum gap `s0` at standstill, metres (default 2.0 / 2.5 / 4.0).
    pub min_gap_m: f64,
    /// Relative spread of the drivers' minimum gaps (default 0.15).
    pub min_gap_spread: f64,
    /// Mean IDM maximum acceleration `a`, m/s² (default 1.2 / 1.0 / 1.0).
    pub max_accel_mps2: f64,
    /// Relative spread of the drivers' maximum accelerations (default 0.1).
    pub max_accel_spread: f64,
    /// Mean reaction time, seconds: a driver applies the acceleration it chose this long
    /// ago (drawn per driver uniformly in 0.5–1.5 × the mean), which, as in the Human Driver
    /// Model (Treiber, Kesting & Helbing 2006), makes dense traffic string-unstable: small
    /// disturbances grow into stop-and-go waves. A driver who would have to brake harder
    /// than `safe_decel_mps2` reacts at once. 0 disables it (default 0).
    pub reaction_time_s: f64,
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
    /// Where the bottleneck starts, as a fraction of the section length, negative for a
    /// start upstream of the section (default 0.4 / 0.4 / 0.5, unused without a bottleneck).
    pub bottleneck_start: f64,
    /// Where the bottleneck ends, as a fraction of the section length; beyond it drivers
    /// return to their open-road speed, so the section shows traffic discharging from a
    /// merge, as US-101 does downstream of its Ventura Boulevard on-ramp: speeds rise along
    /// the real 07:50 excerpt from 9.3 m/s in its first 60 m to 15.5 m/s in its last. At or
    /// beyond `1 + RUN_OUT_M / section`, the bottleneck lasts to the end of the simulated
    /// road (default 2.0 for every level).
    pub bottleneck_end: f64,
    /// Mean desired speed inside the bottleneck, m/s; `None`: no bottleneck (default none /
    /// 9.0 / 10.0). In high congestion the queue upstream, not this speed, sets the pace.
    pub bottleneck_speed_mps: Option<f64>,
    /// Relative difference of the bottleneck speed between the leftmost lane (`1 + spread`)
    /// and the rightmost (`1 − spread`), linear in between: the merge that causes the
    /// bottleneck slows the right lanes most, and the resulting speed differences add
    /// discretionary lane changes (default 0.15 for every level).
    pub bottleneck_lane_spread: f64,
    /// Relative amplitude of a slow oscillation of the bottleneck's speed over time (default 0:
    /// constant). Every driver's bottleneck speed is multiplied by
    /// `1 + amp · (sin(2πt/P + φ₁) + sin(2πt/(gP) + φ₂)) / 2`, with `P` the
    /// [`bottleneck_wave_period_s`](Self::bottleneck_wave_period_s), `g` the golden ratio (so
    /// that the pattern does not repeat) and the phases drawn from the seed. A merge's
    /// discharge rate comes and goes with the gaps that on-ramp vehicles find, and the queue
    /// answers with the stop-and-go waves that travel upstream through NGSIM's sections
    /// (Treiber & Kesting 2013, "Traffic Flow Dynamics", ch. 18: oscillating congested traffic
    /// behind a bottleneck, periods of a few minutes). It widens the speed distribution towards
    /// NGSIM's quartiles and adds the accelerating and braking phases of the waves.
    pub bottleneck_wave_amp: f64,
    /// Period `P` of the first sinusoid of the bottleneck's oscillation, seconds (default 240).
    pub bottleneck_wave_period_s: f64,
    /// Standard deviation of the Ornstein–Uhlenbeck acceleration noise, m/s² (default 0.15 /
    /// 0.12 / 0.12).
    pub accel_noise_mps2: f64,
    /// Correlation time of the acceleration noise, seconds (default 1.0).
    pub accel_noise_tau_s: f64,
    /// Amplitude of the slow lateral wander within the lane, feet (default 0.8 for every
    /// level).
    pub lateral_wander_ft: f64,
    /// Recording error of the longitudinal position, metres: each vehicle's recorded
    /// `Local_Y` is off by two slow sinusoids (periods 10–40 s) of up to this amplitude each,
    /// while the simulation itself stays exact. NGSIM's video-extracted positions carry such
    /// errors, large enough that recorded neighbours overlap (Punzo, Borzacchiello & Ciuffo
    /// 2011, "On the assessment of vehicle trajectory data accuracy and application to the
    /// Next Generation SIMulation (NGSIM) program data"; Coifman & Li 2017, "A critical
    /// evaluation of the Next Generation Simulation (NGSIM) vehicle trajectory dataset"),
    /// which is where much of the logged drivers' near collisions come from (default 0).
    pub position_error_m: f64,
    /// Recording error of the speed (`v_Vel`), m/s: the standard deviation of an AR(1) error
    /// per vehicle with correlation time [`speed_error_tau_s`](Self::speed_error_tau_s),
    /// added to the recorded speed only (the simulation stays exact; a recorded speed is never
    /// below zero). NGSIM's speeds come from differencing the video-extracted positions and
    /// carry their frame-to-frame noise (Montanino & Punzo 2015, "Trajectory data
    /// reconstruction and simulation-based validation against macroscopic traffic patterns";
    /// Coifman & Li 2017): in the shipped real US-101 excerpt `v_Vel` departs from its own
    /// 1 s mean by 0.27 m/s (standard deviation), against 0.03 m/s for exact speeds. It
    /// widens the recorded acceleration distribution towards NGSIM's (default 0).
    pub speed_error_mps: f64,
    /// Correlation time of the speed recording error, seconds (default 0.5).
    pub speed_error_tau_s: f64,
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
            time_headway_spread: 0.12,
            min_gap_m: 2.5,
            min_gap_spread: 0.15,
            max_accel_mps2: 1.0,
            max_accel_spread: 0.1,
            reaction_time_s: 0.0,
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
            bottleneck_end: 2.0,
            bottleneck_speed_mps: Some(9.0),
            bottleneck_lane_spread: 0.15,
            bottleneck_wave_amp: 0.0,
            bottleneck_wave_period_s: 240.0,
            accel_noise_mps2: 0.12,
            accel_noise_tau_s: 1.0,
            lateral_wander_ft: 0.8,
            position_error_m: 0.0,
            speed_error_mps: 0.0,
            speed_error_tau_s: 0.5,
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

    /// The parameters calibrated for one of the paper's six windows (site and start, minutes
    /// after local midnight) against the paper's speed, decision and near-collision tables:
    /// `calibrated.json` beside this file, written by `pmp data calibrate --fit`
    /// (docs/design.md, "Synthetic traffic"); `None` for any other window.
    pub fn for_window(location: Location, start_minutes: u32) -> Option<TrafficParams> {
        let name = crate::ngsim::window_name(
            location,
            crate::ngsim::nominal_start_ms(location, start_minutes),
        );
        calibrated().iter().find(|(w, _)| *w == name).map(|(_, p)| p.clone())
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
            ("accel_noise_tau_s", self.accel_noise_tau_s),
            ("bottleneck_wave_period_s", self.bottleneck_wave_period_s),
            ("speed_error_tau_s", self.speed_error_tau_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(name, format!("must be a positive number, got {v}")));
            }
        }
        let non_negative = [
            ("desired_speed_spread", self.desired_speed_spread),
            ("time_headway_spread", self.time_headway_spread),
            ("min_gap_spread", self.min_gap_spread),
            ("max_accel_spread", self.max_accel_spread),
            ("reaction_time_s", self.reaction_time_s),
            ("coolness", self.coolness),
            ("politeness", self.politeness),
            ("route_bias_mps2", self.route_bias_mps2),
            ("lane_change_threshold_mps2", self.lane_change_threshold_mps2),
            ("lane_change_cooldown_s", self.lane_change_cooldown_s),
            ("inflow_veh_per_h_per_lane", self.inflow_veh_per_h_per_lane),
            ("accel_noise_mps2", self.accel_noise_mps2),
            ("lateral_wander_ft", self.lateral_wander_ft),
            ("position_error_m", self.position_error_m),
            ("speed_error_mps", self.speed_error_mps),
            ("warmup_s", self.warmup_s),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(name, format!("must be a number ≥ 0, got {v}")));
            }
        }
        for (name, v) in [
            ("desired_speed_spread", self.desired_speed_spread),
            ("time_headway_spread", self.time_headway_spread),
            ("min_gap_spread", self.min_gap_spread),
            ("max_accel_spread", self.max_accel_spread),
        ] {
            // Draws are clipped at ±2.5 spreads; beyond 0.35 a driver could get a
            // parameter near or below zero.
            if v > 0.35 {
                return Err(invalid(name, format!("must be at most 0.35, got {v}")));
            }
        }
        if self.reaction_time_s > 2.0 {
            return Err(invalid(
                "reaction_time_s",
                format!("must be at most 2 s, got {}", self.reaction_time_s),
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
        if !(0.0..0.9).contains(&self.bottleneck_wave_amp) {
            return Err(invalid(
                "bottleneck_wave_amp",
                format!("must be in 0..0.9, got {}", self.bottleneck_wave_amp),
            ));
        }
        if !(-0.5..=1.0).contains(&self.bottleneck_start) {
            return Err(invalid(
                "bottleneck_start",
                format!("must be a fraction in -0.5..=1, got {}", self.bottleneck_start),
            ));
        }
        if !(self.bottleneck_end.is_finite()
            && self.bottleneck_end > self.bottleneck_start
            && self.bottleneck_end <= 10.0)
        {
            return Err(invalid(
                "bottleneck_end",
                format!(
                    "must be above bottleneck_start ({}) and at most 10, got {}",
                    self.bottleneck_start, self.bottleneck_end
                ),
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

/// The calibrated windows of `calibrated.json`, parsed once. The file is part of the source
/// and its parse is pinned by a test, so a failure here is a build defect.
fn calibrated() -> &'static [(String, TrafficParams)] {
    static CALIBRATED: std::sync::OnceLock<Vec<(String, TrafficParams)>> =
        std::sync::OnceLock::new();
    CALIBRATED.get_or_init(|| {
        let map: std::collections::BTreeMap<String, TrafficParams> =
            serde_json::from_str(include_str!("calibrated.json")).unwrap_or_default();
        map.into_iter().collect()
    })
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
    /// Traffic level; none (the default): the window's calibrated traffic
    /// ([`TrafficParams::for_window`]) for the paper's six windows, `medium` elsewhere.
    pub congestion: Option<Congestion>,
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
            congestion: None,
            minutes: 15.0,
            seed: 1,
            window_start_minutes: None,
            params: None,
        }
    }
}

impl SynthConfig {
    /// The parameters in effect: `params`, else the congestion level's defaults, else the
    /// window's calibrated parameters, else the medium level's.
    pub fn resolved_params(&self) -> TrafficParams {
        if let Some(p) = &self.params {
            return p.clone();
        }
        match self.congestion {
            Some(c) => TrafficParams::for_congestion(c),
            None => TrafficParams::for_window(self.location, self.window_start())
                .unwrap_or_else(|| TrafficParams::for_congestion(Congestion::Medium)),
        }
    }

    /// What traffic the configuration simulates, for logs and reports: `params`,
    /// `calibrated`, or the congestion level's name.
    pub fn traffic(&self) -> &'static str {
        match (&self.params, self.congestion) {
            (Some(_), _) => "params",
            (None, Some(c)) => c.name(),
            (None, None)
                if TrafficParams::for_window(self.location, self.window_start()).is_some() =>
            {
                "calibrated"
            }
            (None, None) => Congestion::Medium.name(),
        }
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
