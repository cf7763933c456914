//! The 60×13×3 context-aware occupancy grid (the paper's Algorithm "Context-aware grids
//! generation") and its compact lossless encoding.
//!
//! Layout `[channel][row][col]`, channel-major, so [`ContextGrid::values`] is directly a
//! `(60, 13, 3)` tensor:
//!
//! - rows: 13 rows of 15 ft centred on the ego (row 6 covers `dy ∈ [−7.5 ft, +7.5 ft)`), row 0
//!   the furthest **ahead** (`dy ≈ +90 ft`), row 12 the furthest behind;
//! - cols: 0 the left lane, 1 the ego's lane, 2 the right lane (`col = 1 + round(dx / 12 ft)`);
//! - channels 0..=29: the past and present, frames `t − 29 ..= t`: 1.0 where a vehicle was,
//!   relative to the ego at that same frame ([`occupancy_mask`]);
//! - channels 30..=59: the predicted future, frames `t + 1 ..= t + 30`: for every vehicle within
//!   [`FUTURE_REACH_M`] (longitudinally) of the ego at `t`, [`pom`]`(τ)` in the cell of its
//!   predicted position (a [`PredictionCache`] offset) relative to the ego's constant-velocity
//!   projection, and [`pom_neighbour`]`(τ) = (1 − P(τ)) / 8` in each of its 8 neighbours;
//!   overlapping values combine by maximum.
//!
//! A vehicle whose predicted cell lies just outside the grid (one row beyond row 0 or row 12,
//! or one lane beyond the left or right lane) still spreads its neighbour value into the grid
//! cells adjacent to it: the paper's uncertainty model says the vehicle may be in any of the 8
//! cells around the predicted one. Vehicles are never drawn at the ego itself unless they are
//! there: the ego's own recorded vehicle is excluded by track index.
//!
//! [`GridMode`] selects the paper's ablations: present only (P), past + present (PP), or past
//! + predicted future (PMP, the default).
//!
//! Because the values come from a tiny alphabet per channel, [`CompactGrid`] stores a grid
//! losslessly in [`COMPACT_LEN`] (441) bytes instead of 9360.
//!
//! Cost: the environment keeps the 30 past masks in a ring (one [`occupancy_mask`] per step)
//! and calls [`build`] once per step; neither allocates, and both visit only the candidates
//! that [`Dataset::near`] returns. The future channels first reject, from the 12-byte chord of
//! each candidate's prediction, the vehicles that never come near the grid, then compute the
//! 30 cells of the others in one branch-free (vectorised) pass and combine them as bit masks,
//! one `u64` per channel. About 0.6 µs per step (mask + PMP build) on the US-101 excerpt and
//! 4–5 µs in a synthetic jam denser than any NGSIM window (80 candidates), on one core;
//! `benches/grid.rs` measures it.
//!
//! Rooms of this module (the constants, [`GridMode`], [`pom`] and [`ContextGrid`] are here):
//!
//! - `geometry`: [`GridGeometry`], the branch-free cell lookup and the extended-grid tables;
//! - `ego`: the ego state beside the grid, [`EgoPose`] and [`ego_state`];
//! - `fill`: building a grid: the masks, [`ego_projection`], [`build`] and its future channels;
//! - `compact`: the lossless [`CompactGrid`] encoding;
//! - `tests`: the unit tests.
//!
//! [`PredictionCache`]: crate::predict::PredictionCache
//! [`Dataset::near`]: crate::ngsim::Dataset::near

mod compact;
mod ego;
mod fill;
mod geometry;

pub use compact::{COMPACT_LEN, CompactGrid};
pub use ego::{
    EGO_FEATURES, EGO_HEADING_UNIT, EgoPose, EgoReading, LEAD_RANGE_M, ROUTE_HORIZON_S, ego_state,
    read_ego_state,
};
pub use fill::{FutureInput, build, ego_projection, occupancy_mask, road_edge_mask};
pub use geometry::GridGeometry;

use std::fmt;
use std::str::FromStr;
use std::sync::LazyLock;

use serde::{Deserialize, Serialize};

use crate::predict::HORIZON;
use crate::{Error, Result};

/// Rows of the grid (longitudinal, 15 ft each).
pub const ROWS: usize = 13;
/// Columns of the grid (left lane, ego lane, right lane).
pub const COLS: usize = 3;
/// Past channels, the present included (frames `t − 29 ..= t`).
pub const PAST: usize = 30;
/// Future channels (frames `t + 1 ..= t + 30`).
pub const FUTURE: usize = 30;
/// Channels in all.
pub const CHANNELS: usize = PAST + FUTURE;
/// Cells of one channel.
pub const CELLS: usize = ROWS * COLS;
/// Values of one grid.
pub const LEN: usize = CHANNELS * CELLS;
/// The ego's row.
pub const EGO_ROW: usize = ROWS / 2;
/// The ego's column.
pub const EGO_COL: usize = COLS / 2;
/// Longitudinal reach around the ego's position at `t` within which vehicles are considered
/// for the future channels, metres: the grid's half length (29.7 m) plus 30 m for 3 s of
/// relative motion (a relative speed up to 10 m/s).
pub const FUTURE_REACH_M: f64 = 60.0;

const _: () = assert!(FUTURE == HORIZON, "future channels must match the predictor horizon");
const _: () = assert!(CELLS <= 64, "a channel's occupancy must fit a u64 mask");

/// Bits of a mask that are cells.
const CELL_BITS: u64 = (1u64 << CELLS) - 1;

/// Which channels a grid fills (the paper's ablations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GridMode {
    /// Present only: channel 29 (frame `t`).
    P,
    /// Past and present: channels 0..=29.
    PP,
    /// Past, present and predicted future: all 60 channels (the paper's PMP-DRL).
    #[default]
    PMP,
}

impl GridMode {
    /// Every mode, in the order of the paper's ablation table.
    pub const ALL: [GridMode; 3] = [GridMode::P, GridMode::PP, GridMode::PMP];

    /// The name used in configuration and on the command line: `p`, `pp` or `pmp`.
    pub fn name(self) -> &'static str {
        match self {
            GridMode::P => "p",
            GridMode::PP => "pp",
            GridMode::PMP => "pmp",
        }
    }

    /// The past channels this mode fills.
    pub fn past_channels(self) -> std::ops::Range<usize> {
        match self {
            GridMode::P => PAST - 1..PAST,
            GridMode::PP | GridMode::PMP => 0..PAST,
        }
    }

    /// Whether this mode fills the future channels (and so needs predictions).
    pub fn uses_future(self) -> bool {
        self == GridMode::PMP
    }
}

impl fmt::Display for GridMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for GridMode {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        GridMode::ALL.into_iter().find(|m| m.name().eq_ignore_ascii_case(s.trim())).ok_or_else(
            || {
                Error::invalid(
                    "grid mode",
                    format!(
                        "`{s}` is not a grid mode; expected `p` (present only), `pp` (past + \
                         present) or `pmp` (past + predicted future)"
                    ),
                )
            },
        )
    }
}

/// The occupancy probability of a vehicle's predicted cell `τ` frames ahead, the paper's
/// equation "decay": `P(τ) = 0.47 + sqrt(0.236 − 0.004 τ)` (0.9517 at τ = 1, 0.8106 at τ = 30).
/// Evaluated in `f64` and rounded to `f32`; `τ` beyond 30 is taken as 30.
#[inline]
pub fn pom(tau: usize) -> f32 {
    let t = tau.min(FUTURE) as f64;
    (0.47 + (0.236 - 0.004 * t).sqrt()) as f32
}

/// The value of each of the 8 neighbours of a predicted cell: `(1 − P(τ)) / 8`, in `f32`.
#[inline]
pub fn pom_neighbour(tau: usize) -> f32 {
    (1.0 - pom(tau)) / 8.0
}

/// `P(τ)` and `(1 − P(τ)) / 8` of each future channel, bit for bit what [`pom`] and
/// [`pom_neighbour`] give.
struct Alphabet {
    centre: [f32; FUTURE],
    neighbour: [f32; FUTURE],
}

static ALPHABET: LazyLock<Alphabet> = LazyLock::new(|| Alphabet {
    centre: std::array::from_fn(|k| pom(k + 1)),
    neighbour: std::array::from_fn(|k| pom_neighbour(k + 1)),
});

/// One context-aware grid: [`LEN`] values, layout `[channel][row][col]`, and the ego's own
/// state beside it.
#[derive(Clone, PartialEq)]
pub struct ContextGrid {
    values: Box<[f32; LEN]>,
    ego: [f32; EGO_FEATURES],
}

impl Default for ContextGrid {
    fn default() -> Self {
        Self::new()
    }
}

impl fmt::Debug for ContextGrid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut occupied = [0usize; CHANNELS];
        for (ch, n) in occupied.iter_mut().enumerate() {
            *n = self.values[ch * CELLS..(ch + 1) * CELLS].iter().filter(|v| **v != 0.0).count();
        }
        f.debug_struct("ContextGrid").field("nonzero_cells_per_channel", &occupied).finish()
    }
}

impl ContextGrid {
    /// An all-zero grid (the one allocation; reuse it with [`ContextGrid::clear`]).
    pub fn new() -> Self {
        ContextGrid { values: Box::new([0.0; LEN]), ego: [0.0; EGO_FEATURES] }
    }

    /// Sets every value (and the ego state) to zero.
    #[inline]
    pub fn clear(&mut self) {
        self.values.fill(0.0);
        self.ego = [0.0; EGO_FEATURES];
    }

    /// The ego's own state at the grid's time, which the grid (lanes as columns, vehicles
    /// as cells) does not show: its lateral offset from the centre of its lane (in lane widths,
    /// −0.5 .. 0.5), its lateral position on the road (0 at the centre, ±0.5 at the edges,
    /// beyond off the road, clamped to ±1), its heading (in [`EGO_HEADING_UNIT`]s, 0 along
    /// the road, clamped to ±2), its speed (v / 20 m/s − 1, clamped to ±1), the route command
    /// (lanes to change in [`ROUTE_HORIZON_S`], ±2 lanes as ±1), and the lead vehicle in its
    /// lane (gap over [`LEAD_RANGE_M`], 1 when free; closing speed as tanh of 5 m/s units, 0
    /// when free), and the traffic's speed against the ego's (mean speed of the vehicles in
    /// the sensor box minus the ego's, as tanh of 5 m/s units, 0 when none); as [`ego_state`] computes them ([`EgoPose`]). Zero where unset. A Q
    /// network with `ego_state` takes them beside the grid's embedding; the imitation network
    /// and the compact encoding ignore them.
    #[inline]
    pub fn ego(&self) -> [f32; EGO_FEATURES] {
        self.ego
    }

    /// Sets the ego state (see [`ContextGrid::ego`]).
    #[inline]
    pub fn set_ego(&mut self, ego: [f32; EGO_FEATURES]) {
        self.ego = ego;
    }

    /// Index of `(ch, row, col)` in [`ContextGrid::values`].
    #[inline]
    pub const fn index(ch: usize, row: usize, col: usize) -> usize {
        ch * CELLS + row * COLS + col
    }

    /// The value at channel `ch`, row `row`, column `col`.
    ///
    /// # Panics
    /// If an index is out of range.
    #[inline]
    pub fn get(&self, ch: usize, row: usize, col: usize) -> f32 {
        assert!(ch < CHANNELS && row < ROWS && col < COLS, "cell ({ch}, {row}, {col}) outside");
        self.values[Self::index(ch, row, col)]
    }

    /// The values of channel `ch` (`CELLS` values, row-major).
    pub fn channel(&self, ch: usize) -> &[f32] {
        &self.values[ch * CELLS..(ch + 1) * CELLS]
    }

    /// All values, `[channel][row][col]`: a `(60, 13, 3)` tensor.
    #[inline]
    pub fn values(&self) -> &[f32] {
        &self.values[..]
    }

    /// All values, mutable.
    #[inline]
    pub fn values_mut(&mut self) -> &mut [f32] {
        &mut self.values[..]
    }
}

#[cfg(test)]
mod tests;
