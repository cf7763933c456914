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
//!   forms that reaches back to the entry, as in the morning NGSIM windows. The bottleneck's
//!   speed may oscillate slowly over time ([`TrafficParams::bottleneck_wave_amp`]), as a
//!   merge's discharge does: the queue then forms the stop-and-go waves of the real windows.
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
//!
//! # Rooms
//!
//! - `config`: what to simulate: [`Congestion`], [`TrafficParams`] and [`SynthConfig`];
//! - `sim`: the simulation itself (drivers, IDM, MOBIL, demand, recording) and [`simulate`];
//! - `output`: the NGSIM number style, [`write()`] and [`write_file`];
//! - [`calibrate`]: the paper's per-window statistics measured on a window and checked
//!   against the paper's tables, and distances to a real window;
//! - `tests`: the unit tests.
//!
//! The output rows ([`SynthRow`]), [`SynthFormat`], [`SynthSummary`] and [`summarize`] are
//! here.
//!
//! [`Location::section_length_m`]: crate::ngsim::Location::section_length_m
//! [`Location::road_lanes`]: crate::ngsim::Location::road_lanes

pub mod calibrate;
mod config;
mod output;
mod sim;

pub use config::{Congestion, SynthConfig, TrafficParams};
pub use output::{write, write_file};
pub use sim::simulate;

use serde::{Deserialize, Serialize};

use crate::units::M_PER_FT;

/// Road simulated upstream of the recorded section, metres: vehicles are inserted here, so
/// that they reach `Local_Y = 0` already adapted to the traffic ahead.
pub const RUN_IN_M: f64 = 80.0;
/// Road simulated beyond the recorded section, metres: the last recorded vehicles still have
/// leaders, as in the real freeway.
pub const RUN_OUT_M: f64 = 80.0;
/// Longest simulation accepted, minutes (rows are held in memory, ~72 bytes each, about
/// 110 MB per high-congestion US-101 window).
pub const MAX_MINUTES: f64 = 120.0;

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

#[cfg(test)]
mod tests;
