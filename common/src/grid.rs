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

use std::fmt;
use std::str::FromStr;
use std::sync::LazyLock;

use serde::{Deserialize, Serialize};

use crate::ngsim::Dataset;
use crate::predict::{HORIZON, PredictionCache};
use crate::units::{DT, LANE_WIDTH_M, M_PER_FT};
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

/// The size of the grid's cells. The defaults are the paper's (15 ft rows, 12 ft lanes).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GridGeometry {
    /// Length of one row, metres (default 15 ft = 4.572 m, one car length).
    pub row_length_m: f64,
    /// Width of one column (a lane), metres (default 12 ft = 3.6576 m).
    pub lane_width_m: f64,
    /// Mark the road's edges: in the past and present channels, a column whose centre lies
    /// off the road reads as occupied in every row ([`road_edge_mask`]), so a network sees
    /// that there is no lane to change into. The paper's grids hold vehicles only; without
    /// the edges nothing in the observation tells the leftmost lane from a middle one.
    /// Default true.
    pub road_edges: bool,
}

impl Default for GridGeometry {
    fn default() -> Self {
        GridGeometry { row_length_m: 15.0 * M_PER_FT, lane_width_m: LANE_WIDTH_M, road_edges: true }
    }
}

impl GridGeometry {
    /// Checks that both sizes are finite and positive.
    pub fn validate(&self) -> Result<()> {
        for (what, v) in [("row_length_m", self.row_length_m), ("lane_width_m", self.lane_width_m)]
        {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::invalid(
                    format!("grid geometry {what}"),
                    format!("{v} is not a positive length in metres"),
                ));
            }
        }
        Ok(())
    }

    /// Longitudinal half length of the grid, metres (6.5 rows: 97.5 ft by default).
    pub fn reach_m(&self) -> f64 {
        (ROWS as f64 / 2.0) * self.row_length_m
    }

    /// The cell `(row, col)` of a vehicle at offset `(dx, dy)` from the ego, metres (`dx`
    /// lateral, positive to the right; `dy` longitudinal, positive ahead), or `None` outside
    /// the grid. Rows: `row = 6 − floor(dy / row_length + 1/2)`, so row 6 covers
    /// `[−row_length/2, +row_length/2)` and row 0 is the furthest ahead. Columns: `col = 1 +
    /// round(dx / lane_width)`, halves rounded away from zero (col 0 the left lane). A position
    /// within 10⁻⁹ of a cell below a cell boundary counts as on the boundary, so boundaries
    /// written in feet (`7.5 ft`, `−52.5 ft`) land in the same cell however they are computed.
    #[inline]
    pub fn cell(&self, dx: f64, dy: f64) -> Option<(usize, usize)> {
        let (r, c) = self.locate(dx, dy)?;
        ((0..ROWS as i32).contains(&r) && (0..COLS as i32).contains(&c))
            .then_some((r as usize, c as usize))
    }

    /// Like [`GridGeometry::cell`] on the grid extended by one ring of cells: rows `−1..=13`,
    /// cols `−1..=3`.
    fn locate(&self, dx: f64, dy: f64) -> Option<(i32, i32)> {
        let e = Lookup::new(self).ext_index(dx, dy);
        (e < EXT_CELLS).then_some(((e / EXT_COLS) as i32 - 1, (e % EXT_COLS) as i32 - 1))
    }
}

/// Positions within this fraction of a cell below a cell boundary count as on it.
const SNAP: f64 = 1e-9;

/// A [`GridGeometry`] prepared for the hot loops: reciprocals instead of divisions.
#[derive(Clone, Copy)]
struct Lookup {
    inv_row: f64,
    inv_lane: f64,
}

impl Lookup {
    #[inline]
    fn new(geo: &GridGeometry) -> Lookup {
        Lookup { inv_row: 1.0 / geo.row_length_m, inv_lane: 1.0 / geo.lane_width_m }
    }

    /// Index `(row + 1) * EXT_COLS + (col + 1)` of the extended-grid cell of offset
    /// `(dx, dy)`, or `EXT_CELLS` outside the extended grid (and for NaN).
    #[inline(always)]
    fn ext_index(self, dx: f64, dy: f64) -> usize {
        ext_index_scaled(dx * self.inv_lane, dy * self.inv_row + ROW_BIAS) as usize
    }
}

/// `1.5 · 2⁵²`: adding it to an `f64` of magnitude below 2⁵¹ rounds it to an integer held in
/// the low bits of the sum's mantissa.
const ROUND: f64 = 6_755_399_441_055_744.0;
/// Added to the rows ahead of the ego so that rounding gives the extended row counted from
/// the back: `t + 1/2 ∈ [k, k + 1)` is extended row `13 − k`, and the snap moves positions just
/// below a boundary onto it.
const ROW_BIAS: f64 = ROWS as f64 / 2.0 + 0.5 + SNAP;

/// The extended-grid cell index of a position `l` lanes right of the ego and `t − ROW_BIAS`
/// rows ahead of it, or `EXT_CELLS` outside (and for NaN). Branch-free and free of
/// float-to-integer casts, so the compiler vectorises loops over it.
#[inline(always)]
fn ext_index_scaled(l: f64, t: f64) -> u32 {
    // k = round(t) (halves to even; with the snap no boundary is a half).
    let k = (t + ROUND).to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    // Lanes away from the ego's, rounded half away from zero: m = floor(|l| + 1/2).
    let v = l.abs() + (0.5 + SNAP);
    let m = i32::from(v >= 1.0) + i32::from(v >= 2.0);
    let inside = (t >= -0.5) & (t < ROWS as f64 + 1.5) & (v < (COLS / 2 + 2) as f64);
    let row1 = ROWS as i32 + 1 - k; // extended row + 1, in 0..=14
    let col1 = (COLS / 2 + 1) as i32 + if l < 0.0 { -m } else { m }; // extended col + 1
    let e = row1 * EXT_COLS as i32 + col1;
    if inside { e as u32 } else { EXT_CELLS as u32 }
}

/// Ego-state features an observation carries beside its grid (see [`ContextGrid::ego`]).
pub const EGO_FEATURES: usize = 7;

/// Heading of one unit in the ego state's heading feature, radians (20°).
pub const EGO_HEADING_UNIT: f64 = 0.35;

/// Seconds ahead of the route command ([`EgoPose::route_lanes`]): the lane a navigation
/// system would ask for, read from where the recorded vehicle is this long after the present.
pub const ROUTE_HORIZON_S: f64 = 3.0;

/// Range of the lead-vehicle sensor ([`EgoPose::lead`]), m (the grid's reach ahead, 97.5 ft).
pub const LEAD_RANGE_M: f64 = 29.72;

/// What a vehicle observes of itself and its lane, for [`ego_state`]: nothing here comes from
/// the recorded driver's position or speed, which an AV at test time does not have.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoPose {
    /// Lateral position, m from the left road edge (what lane-marking and road-edge detection
    /// gives).
    pub x: f64,
    /// Heading, rad (0 along the road, positive to the right).
    pub yaw: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// The route command: lanes to the right (negative: left) that the route asks for in
    /// [`ROUTE_HORIZON_S`], as a navigation system gives (coarse, whole lanes, never a
    /// position; documented in docs/design.md, "What the policy sees").
    pub route_lanes: i32,
    /// The nearest vehicle ahead in the ego's lane within [`LEAD_RANGE_M`], as a forward
    /// radar sees it: gap (m, centre to centre) and closing speed (m/s, positive when
    /// approaching). `None` when the lane ahead is free.
    pub lead: Option<(f64, f64)>,
}

/// The ego state ([`ContextGrid::ego`]) of `pose` on a road `road_width_m` wide with lanes
/// `lane_width_m` wide.
pub fn ego_state(pose: &EgoPose, lane_width_m: f64, road_width_m: f64) -> [f32; EGO_FEATURES] {
    let lanes = pose.x / lane_width_m;
    let in_lane = lanes - lanes.floor() - 0.5;
    let on_road = (pose.x / road_width_m - 0.5).clamp(-1.0, 1.0);
    let heading = (pose.yaw / EGO_HEADING_UNIT).clamp(-2.0, 2.0);
    let speed = (pose.speed / 20.0 - 1.0).clamp(-1.0, 1.0);
    let route = f64::from(pose.route_lanes.clamp(-2, 2)) / 2.0;
    let (gap, closing) = match pose.lead {
        Some((gap, closing)) => ((gap / LEAD_RANGE_M).clamp(0.0, 1.0), (closing / 5.0).tanh()),
        None => (1.0, 0.0),
    };
    [
        in_lane as f32,
        on_road as f32,
        heading as f32,
        speed as f32,
        route as f32,
        gap as f32,
        closing as f32,
    ]
}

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
    /// when free); as [`ego_state`] computes them ([`EgoPose`]). Zero where unset. A Q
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

/// Small margin added to the longitudinal reach of candidate queries, metres, against the
/// `f32` rounding of positions.
const REACH_SLACK_M: f64 = 0.5;

/// Occupancy of one frame relative to the ego: bit `row * 3 + col` is set where some vehicle
/// other than `exclude_track` (an index into [`Dataset::tracks`]: the ego's own recorded
/// vehicle) is at `frame`, relative to the ego position `ego = (x, y)` at that same frame. A
/// vehicle occupies the cell of its recorded position (NGSIM: the front centre).
pub fn occupancy_mask(
    ds: &Dataset,
    frame: u32,
    ego: (f64, f64),
    exclude_track: Option<u32>,
    geo: &GridGeometry,
) -> u64 {
    let reach = geo.reach_m() + REACH_SLACK_M;
    let lookup = Lookup::new(geo);
    let mut mask = 0u64;
    for o in ds.near(frame, ego.1 as f32, reach as f32) {
        let e = lookup.ext_index(f64::from(o.x) - ego.0, f64::from(o.y) - ego.1);
        if Some(o.track) != exclude_track {
            mask |= SPLAT[e].0;
        }
    }
    mask
}

/// The cells (bits as in [`occupancy_mask`]) of every column whose centre, for an ego at
/// lateral position `ego_x`, lies off a road `road_width_m` wide (`x ≤ 0` or `x ≥` the
/// width); 0 when `geo.road_edges` is off. Past and present masks are OR-ed with it.
pub fn road_edge_mask(ego_x: f64, road_width_m: f64, geo: &GridGeometry) -> u64 {
    if !geo.road_edges {
        return 0;
    }
    let mut mask = 0u64;
    for col in 0..COLS {
        let xc = ego_x + (col as f64 - 1.0) * geo.lane_width_m;
        if xc <= 0.0 || xc >= road_width_m {
            for row in 0..ROWS {
                mask |= 1u64 << (row * COLS + col);
            }
        }
    }
    mask
}

/// The ego's constant-velocity projection for the future channels: `pos + vel · τ · Δt` for
/// `τ = 1..=30`, with `pos = (x, y)` in metres and `vel = (vx, vy)` in m/s.
pub fn ego_projection(pos: (f64, f64), vel: (f64, f64)) -> [(f64, f64); FUTURE] {
    std::array::from_fn(|k| {
        let t = (k + 1) as f64 * DT;
        (pos.0 + vel.0 * t, pos.1 + vel.1 * t)
    })
}

/// What the future channels are built from.
#[derive(Debug, Clone, Copy)]
pub struct FutureInput<'a> {
    /// The replayed traffic.
    pub ds: &'a Dataset,
    /// Predictions of every row of `ds` ([`PredictionCache::len`] must equal `ds.rows()`).
    pub preds: &'a PredictionCache,
    /// The present frame `t`.
    pub frame: u32,
    /// The ego's constant-velocity projection at `t + 1 ..= t + 30` ([`ego_projection`]). The
    /// ego's position at `t` is taken as one step back from it, `2 · [0] − [1]`.
    pub ego_future: &'a [(f64, f64); FUTURE],
    /// Track index ([`Dataset::tracks`]) of the ego's own recorded vehicle, left out.
    pub exclude_track: Option<u32>,
}

/// Fills `out` with the context-aware grid of one step.
///
/// `past_masks` are the [`occupancy_mask`]s of frames `t − 29 ..= t`, oldest first. Past
/// channel `k` gets 1.0 at the set bits of `past_masks[k]` (mode P: only channel 29). In mode
/// PMP the future channels `30 + τ − 1` get, for each vehicle present at `t` within
/// [`FUTURE_REACH_M`] of the ego, [`pom`]`(τ)` at the cell of its predicted position at `t + τ`
/// (position at `t` plus the cached offset) relative to `ego_future[τ − 1]`, and
/// [`pom_neighbour`]`(τ)` at each of that cell's 8 neighbours inside the grid, combined by
/// maximum. The future channels stay zero when `future` is `None` or the mode is not PMP.
///
/// # Panics
/// If `future.preds` does not have one entry per row of `future.ds`.
pub fn build(
    past_masks: &[u64; PAST],
    future: Option<&FutureInput<'_>>,
    mode: GridMode,
    geo: &GridGeometry,
    out: &mut ContextGrid,
) {
    out.clear();
    let v = &mut *out.values;
    let past = mode.past_channels();
    let channels = v[past.start * CELLS..past.end * CELLS].chunks_exact_mut(CELLS);
    for (ch, &mask) in channels.zip(&past_masks[past]) {
        set_bits(ch, mask & CELL_BITS, 1.0);
    }
    if let (true, Some(f)) = (mode.uses_future(), future) {
        fill_future(f, geo, v);
    }
}

fn fill_future(f: &FutureInput<'_>, geo: &GridGeometry, v: &mut [f32; LEN]) {
    assert!(
        f.preds.len() == f.ds.rows(),
        "prediction cache of {} rows used with dataset `{}` of {} rows",
        f.preds.len(),
        f.ds.name,
        f.ds.rows()
    );
    let lookup = Lookup::new(geo);
    let ego = f.ego_future;
    // Per future channel, the cells holding a predicted position and the cells next to one.
    // P(τ) > (1 − P(τ))/8 for every τ, so the maximum of the overlapping values is P(τ) where
    // any vehicle is predicted, else (1 − P(τ))/8 where any is adjacent, else 0.
    let mut centre = [0u64; FUTURE];
    let mut beside = [0u64; FUTURE];
    // Quick rejection of vehicles that never come near the grid. A relative trajectory is its
    // chord from τ = 1 to τ = 30 plus at most the vehicle's deviation from its own chord (kept
    // by the cache) plus the ego's from its chord, so it stays within the chord's bounding box
    // widened by both deviations. Bounds of the extended grid, with a margin for rounding:
    let y_lim = (ROWS as f64 / 2.0 + 1.0) * geo.row_length_m * (1.0 + 1e-6);
    let x_lim = (COLS as f64 / 2.0 + 1.0) * geo.lane_width_m * (1.0 + 1e-6);
    let ego_dev = chord_deviation(ego);
    // The ego at t, one constant-velocity step back from t + 1, and its projection relative
    // to that in lanes and rows.
    let ego_t = (2.0 * ego[0].0 - ego[1].0, 2.0 * ego[0].1 - ego[1].1);
    let ego_l: [f64; FUTURE] = std::array::from_fn(|k| (ego[k].0 - ego_t.0) * lookup.inv_lane);
    let ego_r: [f64; FUTURE] = std::array::from_fn(|k| (ego[k].1 - ego_t.1) * lookup.inv_row);
    let cm_lanes = 0.01 * lookup.inv_lane;
    let cm_rows = 0.01 * lookup.inv_row;
    // Candidates go in batches: first the cheap rejection over the whole batch (a short loop,
    // so the memory loads of many vehicles' predictions are in flight together), then the 30
    // cells of each vehicle kept.
    const BATCH: usize = 64;
    let mut kept = [(0u32, 0.0f64, 0.0f64); BATCH];
    let reach = (FUTURE_REACH_M + REACH_SLACK_M) as f32;
    for batch in f.ds.near(f.frame, ego_t.1 as f32, reach).chunks(BATCH) {
        let mut n = 0;
        for o in batch {
            let (x0, y0) = (f64::from(o.x), f64::from(o.y));
            let chord = f.preds.chord(o.row as usize);
            let rel = |off: [i16; 2], e: (f64, f64)| {
                (x0 + f64::from(off[0]) * 0.01 - e.0, y0 + f64::from(off[1]) * 0.01 - e.1)
            };
            let (x1, y1) = rel(chord.first, ego[0]);
            let (xn, yn) = rel(chord.last, ego[FUTURE - 1]);
            let wx = f64::from(chord.deviation[0]) * 0.01 + ego_dev.0 + 1e-6;
            let wy = f64::from(chord.deviation[1]) * 0.01 + ego_dev.1 + 1e-6;
            let near_grid = (x1.min(xn) - wx <= x_lim)
                & (x1.max(xn) + wx >= -x_lim)
                & (y1.min(yn) - wy <= y_lim)
                & (y1.max(yn) + wy >= -y_lim)
                & ((y0 - ego_t.1).abs() <= FUTURE_REACH_M)
                & (Some(o.track) != f.exclude_track);
            kept[n] = (o.row, x0, y0);
            n += usize::from(near_grid);
        }
        for &(row, x0, y0) in &kept[..n] {
            let offsets = f.preds.offsets_cm(row as usize);
            // In lane and row units relative to the ego at t.
            let bx = (x0 - ego_t.0) * lookup.inv_lane;
            let by = (y0 - ego_t.1) * lookup.inv_row + ROW_BIAS;
            // Cell indices first (straight-line arithmetic the compiler vectorises), then the
            // table look-ups.
            let mut cells = [0u32; FUTURE];
            for (k, e) in cells.iter_mut().enumerate() {
                let l = bx + f64::from(offsets[k][0]) * cm_lanes - ego_l[k];
                let t = by + f64::from(offsets[k][1]) * cm_rows - ego_r[k];
                *e = ext_index_scaled(l, t);
            }
            for ((c, b), &e) in centre.iter_mut().zip(beside.iter_mut()).zip(&cells) {
                let (own, around) = SPLAT[e as usize];
                *c |= own;
                *b |= around;
            }
        }
    }
    let a = &*ALPHABET;
    let channels = v[PAST * CELLS..].chunks_exact_mut(CELLS);
    for (k, (ch, (&c, &b))) in channels.zip(centre.iter().zip(&beside)).enumerate() {
        set_bits(ch, c, a.centre[k]);
        set_bits(ch, b & !c, a.neighbour[k]);
    }
}

/// Sets `ch[i] = value` for every set bit `i` of `mask`.
#[inline]
fn set_bits(ch: &mut [f32], mut mask: u64, value: f32) {
    while mask != 0 {
        ch[mask.trailing_zeros() as usize] = value;
        mask &= mask - 1;
    }
}

/// The largest distance, per axis, of a trajectory from its chord (the straight line from its
/// first to its last point, by index).
fn chord_deviation(p: &[(f64, f64); FUTURE]) -> (f64, f64) {
    let (a, b) = (p[0], p[FUTURE - 1]);
    let mut dev = (0.0f64, 0.0f64);
    for (k, q) in p.iter().enumerate() {
        let s = k as f64 / (FUTURE - 1) as f64;
        dev.0 = dev.0.max((q.0 - (a.0 + (b.0 - a.0) * s)).abs());
        dev.1 = dev.1.max((q.1 - (a.1 + (b.1 - a.1) * s)).abs());
    }
    dev
}

/// Columns of the grid extended by one ring of cells (rows likewise have `ROWS + 2`).
const EXT_COLS: usize = COLS + 2;
/// Cells of the extended grid, index `(row + 1) * EXT_COLS + (col + 1)`.
const EXT_CELLS: usize = (ROWS + 2) * EXT_COLS;

/// For each cell of the extended grid: the mask bit of the cell itself (0 outside the grid)
/// and the mask bits of its 8 neighbours that are inside the grid; entry `EXT_CELLS` (beyond
/// the extended grid) is empty.
static SPLAT: [(u64, u64); EXT_CELLS + 1] = splat_table();

const fn splat_table() -> [(u64, u64); EXT_CELLS + 1] {
    let mut t = [(0u64, 0u64); EXT_CELLS + 1];
    let mut e = 0;
    while e < EXT_CELLS {
        let (r, c) = ((e / EXT_COLS) as i32 - 1, (e % EXT_COLS) as i32 - 1);
        let mut dr = -1;
        while dr <= 1 {
            let mut dc = -1;
            while dc <= 1 {
                let (rr, cc) = (r + dr, c + dc);
                if rr >= 0 && rr < ROWS as i32 && cc >= 0 && cc < COLS as i32 {
                    let b = 1u64 << (rr as usize * COLS + cc as usize);
                    if dr == 0 && dc == 0 {
                        t[e].0 |= b;
                    } else {
                        t[e].1 |= b;
                    }
                }
                dc += 1;
            }
            dr += 1;
        }
        e += 1;
    }
    t
}

/// Format version of [`CompactGrid`] (its first byte).
const COMPACT_VERSION: u8 = 1;
/// Values of the past channels.
const PAST_VALUES: usize = PAST * CELLS;
/// Values of the future channels.
const FUTURE_VALUES: usize = FUTURE * CELLS;
/// Bytes of the past bit plane (1 bit per value).
const PAST_BYTES: usize = PAST_VALUES.div_ceil(8);
/// Bytes of the future codes (2 bits per value).
const FUTURE_BYTES: usize = (2 * FUTURE_VALUES).div_ceil(8);
/// Offset of the future codes.
const FUTURE_AT: usize = 1 + PAST_BYTES;
/// Bytes of a [`CompactGrid`]: a version byte, 1 bit per past value, 2 bits per future value.
pub const COMPACT_LEN: usize = 1 + PAST_BYTES + FUTURE_BYTES;

/// A [`ContextGrid`] in [`COMPACT_LEN`] (441) bytes, losslessly.
///
/// Byte 0 is the format version (1). Then the past values, value `i` (`[channel][row][col]`
/// order) at bit `i % 8` of byte `1 + i / 8`: 0 for 0.0, 1 for 1.0. Then the future values,
/// value `j` of the future channels as a 2-bit code at bits `2 (j % 4)` of byte
/// `148 + j / 4`: 0 for 0.0, 1 for [`pom_neighbour`]`(τ)`, 2 for [`pom`]`(τ)` (3 is
/// invalid). Unused bits are zero.
#[derive(Clone, PartialEq, Eq, Hash)]
pub struct CompactGrid {
    bytes: [u8; COMPACT_LEN],
}

impl fmt::Debug for CompactGrid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CompactGrid").field("bytes", &COMPACT_LEN).finish_non_exhaustive()
    }
}

/// Where value `i` of a grid is, for messages.
fn describe(i: usize) -> String {
    let (ch, cell) = (i / CELLS, i % CELLS);
    format!("channel {ch}, row {}, col {}", cell / COLS, cell % COLS)
}

impl CompactGrid {
    /// Encodes `grid`. Fails ([`Error::Invalid`]) on a value outside its channel's alphabet
    /// (past: 0.0 or 1.0; future channel of `τ`: 0.0, [`pom_neighbour`]`(τ)` or [`pom`]`(τ)`,
    /// compared bit for bit; `−0.0` and NaN are outside), never rounding.
    pub fn encode(grid: &ContextGrid) -> Result<CompactGrid> {
        let v = grid.values();
        let mut bytes = [0u8; COMPACT_LEN];
        bytes[0] = COMPACT_VERSION;
        let one = 1.0f32.to_bits();
        for (i, x) in v[..PAST_VALUES].iter().enumerate() {
            match x.to_bits() {
                0 => {}
                b if b == one => bytes[1 + i / 8] |= 1 << (i % 8),
                _ => {
                    return Err(Error::invalid(
                        "context grid",
                        format!("{}: value {x:?} is neither 0 nor 1 (a past channel)", describe(i)),
                    ));
                }
            }
        }
        let a = &*ALPHABET;
        for (j, x) in v[PAST_VALUES..].iter().enumerate() {
            let k = j / CELLS;
            let code = match x.to_bits() {
                0 => 0u8,
                b if b == a.neighbour[k].to_bits() => 1,
                b if b == a.centre[k].to_bits() => 2,
                _ => {
                    return Err(Error::invalid(
                        "context grid",
                        format!(
                            "{}: value {x:?} is not 0, (1 − P(τ))/8 = {:?} or P(τ) = {:?} \
                             (future channel, τ = {})",
                            describe(PAST_VALUES + j),
                            a.neighbour[k],
                            a.centre[k],
                            k + 1
                        ),
                    ));
                }
            };
            bytes[FUTURE_AT + j / 4] |= code << (2 * (j % 4));
        }
        Ok(CompactGrid { bytes })
    }

    /// Decodes into `out`, bit-exact (the values are rebuilt with [`pom`] and
    /// [`pom_neighbour`]). On an error `out` is partly written.
    pub fn decode(&self, out: &mut ContextGrid) -> Result<()> {
        let v = out.values_mut();
        let b = &self.bytes;
        for (i, x) in v[..PAST_VALUES].iter_mut().enumerate() {
            *x = if (b[1 + i / 8] >> (i % 8)) & 1 == 1 { 1.0 } else { 0.0 };
        }
        let a = &*ALPHABET;
        for (j, x) in v[PAST_VALUES..].iter_mut().enumerate() {
            let k = j / CELLS;
            *x = match (b[FUTURE_AT + j / 4] >> (2 * (j % 4))) & 3 {
                0 => 0.0,
                1 => a.neighbour[k],
                2 => a.centre[k],
                _ => {
                    return Err(Error::invalid(
                        "compact grid",
                        format!("{}: invalid code 3", describe(PAST_VALUES + j)),
                    ));
                }
            };
        }
        Ok(())
    }

    /// The encoded bytes ([`COMPACT_LEN`] of them).
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// Reads bytes written by [`CompactGrid::as_bytes`], checking the length, the version, the
    /// codes and that unused bits are zero.
    pub fn from_bytes(bytes: &[u8]) -> Result<CompactGrid> {
        let bad = |m: String| Error::invalid("compact grid", m);
        let bytes: [u8; COMPACT_LEN] = bytes
            .try_into()
            .map_err(|_| bad(format!("{} bytes, expected {COMPACT_LEN}", bytes.len())))?;
        if bytes[0] != COMPACT_VERSION {
            return Err(bad(format!("format version {}, expected {COMPACT_VERSION}", bytes[0])));
        }
        let past_pad = bytes[FUTURE_AT - 1] >> (PAST_VALUES % 8);
        let future_pad = bytes[COMPACT_LEN - 1] >> (2 * (FUTURE_VALUES % 4));
        if (!PAST_VALUES.is_multiple_of(8) && past_pad != 0)
            || (!FUTURE_VALUES.is_multiple_of(4) && future_pad != 0)
        {
            return Err(bad("unused padding bits are not zero".into()));
        }
        for (n, &byte) in bytes[FUTURE_AT..].iter().enumerate() {
            // A code of 3 has both bits set: (byte & (byte >> 1)) has a bit at an even place.
            let both = byte & (byte >> 1) & 0b0101_0101;
            if both != 0 {
                let j = n * 4 + both.trailing_zeros() as usize / 2;
                return Err(bad(format!("{}: invalid code 3", describe(PAST_VALUES + j))));
            }
        }
        Ok(CompactGrid { bytes })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn road_edges_fill_the_columns_beyond_the_road() {
        let geo = GridGeometry::default();
        let w = geo.lane_width_m;
        let road = 5.0 * w;
        let col = |c: usize| (0..ROWS).fold(0u64, |m, r| m | 1u64 << (r * COLS + c));
        // Middle of the leftmost lane: the left column's centre is off the road.
        assert_eq!(road_edge_mask(0.5 * w, road, &geo), col(0));
        // Middle lane: nothing.
        assert_eq!(road_edge_mask(2.5 * w, road, &geo), 0);
        // Rightmost lane: the right column.
        assert_eq!(road_edge_mask(4.5 * w, road, &geo), col(2));
        // Off the road to the left: the ego's column and the left one.
        assert_eq!(road_edge_mask(-0.2, road, &geo), col(0) | col(1));
        // Turned off: nothing, anywhere.
        let off = GridGeometry { road_edges: false, ..geo };
        assert_eq!(road_edge_mask(-0.2, road, &off), 0);
        // The built grid carries them in the past channels only, at 1.0.
        let mut masks = [0u64; PAST];
        masks.fill(road_edge_mask(0.5 * w, road, &geo));
        let mut g = ContextGrid::new();
        build(&masks, None, GridMode::PMP, &geo, &mut g);
        assert_eq!(g.values[29 * CELLS], 1.0);
        assert_eq!(g.values[29 * CELLS + 1], 0.0);
        assert!(g.values[30 * CELLS..].iter().all(|&v| v == 0.0));
    }
    use crate::ngsim::{Location, ParseOptions, ParseReport, RawRow};
    use crate::predict::{ConstantVelocity, PredictionCache};
    use rand::{Rng, SeedableRng};
    use std::path::PathBuf;

    const FT: f64 = M_PER_FT;
    const W: f64 = LANE_WIDTH_M;

    fn track(vehicle: u32, first: u32, pos: impl Fn(u32) -> (f32, f32), n: u32) -> Vec<RawRow> {
        RawRow::track(vehicle, first, n, 12.0, pos)
    }

    fn dataset(rows: Vec<RawRow>) -> Dataset {
        Dataset::from_rows(Location::Us101, 0, rows, &mut ParseReport::default(), false).unwrap()
    }

    fn real() -> &'static Dataset {
        static REAL: LazyLock<Dataset> = LazyLock::new(|| {
            let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
            let (mut sets, _) = crate::ngsim::load(&[path], &ParseOptions::default()).unwrap();
            sets.remove(0)
        });
        &REAL
    }

    /// The ego's position at `frame` in the tiny scene: centre of lane 2, 1.2 m per frame.
    fn ego_at(frame: u32) -> (f32, f32) {
        (1.5 * W as f32, 100.0 + 1.2 * (frame - 1) as f32)
    }

    /// Ego (vehicle 1, track 0) and neighbours, frames 1..=80.
    fn scene() -> Dataset {
        let mut rows = track(1, 1, |k| ego_at(k + 1), 80);
        // Ahead-left, 0.1 m per frame faster: 10 m ahead at frame 1.
        rows.extend(track(2, 1, |k| (0.5 * W as f32, 110.0 + 1.3 * k as f32), 80));
        // Behind-right, same speed, appears at frame 20.
        rows.extend(track(3, 20, |k| (2.5 * W as f32, ego_at(20 + k).1 - 20.0), 61));
        // Far ahead, and three lanes right: never in the grid, nor next to it.
        rows.extend(track(4, 1, |k| (1.5 * W as f32, ego_at(k + 1).1 + 50.0), 80));
        rows.extend(track(5, 1, |k| (4.5 * W as f32, ego_at(k + 1).1), 80));
        dataset(rows)
    }

    fn masks_at(ds: &Dataset, t: u32, exclude: Option<u32>) -> [u64; PAST] {
        let geo = GridGeometry::default();
        std::array::from_fn(|k| {
            let f = t - 29 + k as u32;
            let (x, y) = ego_at(f);
            occupancy_mask(ds, f, (f64::from(x), f64::from(y)), exclude, &geo)
        })
    }

    fn bit(row: usize, col: usize) -> u64 {
        1 << (row * COLS + col)
    }

    /// Expected future channel: max over predicted centres (extended coordinates).
    fn expected_channel(tau: usize, centres: &[(i32, i32)]) -> [f32; CELLS] {
        let mut out = [0.0f32; CELLS];
        for r in 0..ROWS as i32 {
            for c in 0..COLS as i32 {
                let mut v = 0.0f32;
                for &(pr, pc) in centres {
                    let d = (r - pr).abs().max((c - pc).abs());
                    let x = match d {
                        0 => pom(tau),
                        1 => pom_neighbour(tau),
                        _ => 0.0,
                    };
                    v = v.max(x);
                }
                out[r as usize * COLS + c as usize] = v;
            }
        }
        out
    }

    #[test]
    fn grid_cell_mapping() {
        let g = GridGeometry::default();
        assert_eq!(g.cell(0.0, 0.0), Some((6, 1)));
        // Rows: 15 ft each, row 0 ahead.
        assert_eq!(g.cell(0.0, 90.0 * FT), Some((0, 1)));
        assert_eq!(g.cell(0.0, 97.4 * FT), Some((0, 1)));
        assert_eq!(g.cell(0.0, 97.5 * FT), None);
        assert_eq!(g.cell(0.0, -90.0 * FT), Some((12, 1)));
        assert_eq!(g.cell(0.0, -97.5 * FT), Some((12, 1)));
        assert_eq!(g.cell(0.0, -97.6 * FT), None);
        assert_eq!(g.cell(0.0, 7.5 * FT), Some((5, 1)));
        assert_eq!(g.cell(0.0, 7.49 * FT), Some((6, 1)));
        assert_eq!(g.cell(0.0, -7.5 * FT), Some((6, 1)));
        assert_eq!(g.cell(0.0, -7.51 * FT), Some((7, 1)));
        assert_eq!(g.cell(0.0, 30.0 * FT), Some((4, 1)));
        // Columns: left lane 0, right lane 2, halves away from zero.
        assert_eq!(g.cell(-W, 0.0), Some((6, 0)));
        assert_eq!(g.cell(W, 0.0), Some((6, 2)));
        assert_eq!(g.cell(0.49 * W, 0.0), Some((6, 1)));
        assert_eq!(g.cell(0.5 * W, 0.0), Some((6, 2)));
        assert_eq!(g.cell(-0.49 * W, 0.0), Some((6, 1)));
        assert_eq!(g.cell(-0.5 * W, 0.0), Some((6, 0)));
        assert_eq!(g.cell(1.49 * W, 0.0), Some((6, 2)));
        assert_eq!(g.cell(1.5 * W, 0.0), None);
        assert_eq!(g.cell(-1.49 * W, 0.0), Some((6, 0)));
        assert_eq!(g.cell(-1.5 * W, 0.0), None);
        // Ahead-left corner, behind-right corner, outside both ways, NaN.
        assert_eq!(g.cell(-W, 88.0 * FT), Some((0, 0)));
        assert_eq!(g.cell(W, -88.0 * FT), Some((12, 2)));
        assert_eq!(g.cell(3.0 * W, 200.0 * FT), None);
        assert_eq!(g.cell(f64::NAN, 0.0), None);
        assert_eq!(g.cell(0.0, f64::INFINITY), None);
        // The extended ring.
        assert_eq!(g.locate(0.0, 100.0 * FT), Some((-1, 1)));
        assert_eq!(g.locate(2.0 * W, -100.0 * FT), Some((13, 3)));
        assert_eq!(g.locate(-2.0 * W, 0.0), Some((6, -1)));
        assert_eq!(g.locate(0.0, 113.0 * FT), None);
        assert_eq!(g.cell(0.0, -52.5 * FT), Some((9, 1)));
        assert_eq!(g.cell(0.0, -67.5 * FT), Some((10, 1)));
        assert_eq!(g.cell(2.5 * W, 0.0), None);
        assert_eq!(g.locate(2.5 * W, 0.0), None);
        assert_eq!(g.locate(-1.5 * W, 0.0), Some((6, -1)));
        assert_eq!(g.locate(2.6 * W, 0.0), None);
        // Other geometries.
        let g2 = GridGeometry { row_length_m: 5.0, lane_width_m: 3.5, road_edges: true };
        assert_eq!(g2.cell(-3.5, 31.0), Some((0, 0)));
        assert_eq!(g2.cell(0.0, 32.5), None);
        assert!(g2.validate().is_ok());
        let err = GridGeometry { row_length_m: 0.0, lane_width_m: 3.5, road_edges: true }
            .validate()
            .unwrap_err();
        assert!(err.to_string().contains("row_length_m"), "{err}");
        assert!((g.reach_m() - 97.5 * FT).abs() < 1e-12);
        let json: GridGeometry = serde_json::from_str(r#"{"lane_width_m": 3.5}"#).unwrap();
        assert_eq!(json.row_length_m, 15.0 * FT);
        assert!(serde_json::from_str::<GridGeometry>(r#"{"lanes": 3}"#).is_err());
    }

    #[test]
    fn grid_pom_values() {
        assert!((pom(1) - (0.47 + 0.232f64.sqrt()) as f32).abs() < 1e-7);
        assert!((pom(1) - 0.951_664).abs() < 1e-6, "{}", pom(1));
        assert!((pom(30) - 0.810_588).abs() < 1e-6, "{}", pom(30));
        assert!((pom_neighbour(30) - (1.0 - 0.810_588) / 8.0).abs() < 1e-6);
        for t in 1..FUTURE {
            assert!(pom(t) > pom(t + 1));
        }
        // The future channels rely on this to combine overlaps by maximum.
        for t in 1..=FUTURE {
            assert!(pom(t) > pom_neighbour(t) && pom_neighbour(t) > 0.0);
        }
        assert_eq!(pom(31), pom(30));
    }

    #[test]
    fn grid_mode_names() {
        for m in GridMode::ALL {
            assert_eq!(m.to_string().parse::<GridMode>().unwrap(), m);
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{m}\""));
            assert_eq!(serde_json::from_str::<GridMode>(&json).unwrap(), m);
        }
        assert_eq!("PMP".parse::<GridMode>().unwrap(), GridMode::PMP);
        assert_eq!(GridMode::default(), GridMode::PMP);
        let err = "ppp".parse::<GridMode>().unwrap_err().to_string();
        assert!(err.contains("`ppp`") && err.contains("pmp"), "{err}");
    }

    #[test]
    fn grid_past_channels_of_a_tiny_scene() {
        let ds = scene();
        let masks = masks_at(&ds, 30, Some(0));
        // Vehicle 2 is 10 + 0.1 k m ahead, left lane: row 4 while dy < 2.5 rows (11.43 m),
        // i.e. frames 1..=15 (channels 0..=14), then row 3. Vehicle 3 appears at frame 20,
        // 20 m behind in the right lane: row 10, col 2 (channels 19..=29).
        for (k, &m) in masks.iter().enumerate() {
            let mut expected = if k <= 14 { bit(4, 0) } else { bit(3, 0) };
            if k >= 19 {
                expected |= bit(10, 2);
            }
            assert_eq!(m, expected, "channel {k}: {m:#b}");
        }
        // Without the exclusion, the ego's own vehicle is in its cell.
        let all = masks_at(&ds, 30, None);
        assert!(all.iter().zip(&masks).all(|(a, m)| *a == m | bit(EGO_ROW, EGO_COL)));

        let mut grid = ContextGrid::new();
        let geo = GridGeometry::default();
        build(&masks, None, GridMode::PP, &geo, &mut grid);
        for ch in 0..CHANNELS {
            for r in 0..ROWS {
                for c in 0..COLS {
                    let set = masks.get(ch).is_some_and(|m| m & bit(r, c) != 0);
                    assert_eq!(grid.get(ch, r, c), if set { 1.0 } else { 0.0 }, "{ch} {r} {c}");
                }
            }
        }
        assert_eq!(grid.get(0, 4, 0), 1.0);
        assert_eq!(grid.get(14, 4, 0), 1.0);
        assert_eq!(grid.get(15, 3, 0), 1.0);
        assert_eq!(grid.get(19, 10, 2), 1.0);
        assert_eq!(grid.get(18, 10, 2), 0.0);
        assert_eq!(grid.values().iter().filter(|v| **v != 0.0).count(), 30 + 11);
    }

    #[test]
    fn grid_future_channels_of_a_tiny_scene() {
        let ds = scene();
        let preds = PredictionCache::build(&ds, &ConstantVelocity::default()).unwrap();
        let masks = masks_at(&ds, 30, Some(0));
        let (ex, ey) = ego_at(30);
        let ego_future = ego_projection((f64::from(ex), f64::from(ey)), (0.0, 12.0));
        let input = FutureInput {
            ds: &ds,
            preds: &preds,
            frame: 30,
            ego_future: &ego_future,
            exclude_track: Some(0),
        };
        let geo = GridGeometry::default();
        let mut grid = ContextGrid::new();
        build(&masks, Some(&input), GridMode::PMP, &geo, &mut grid);
        // Vehicle 2: 12.9 m ahead at t, +0.1 m per frame: 13.0 .. 15.9 m, row 3, col 0.
        // Vehicle 3: 20 m behind, same speed: row 10, col 2.
        for tau in 1..=FUTURE {
            let want = expected_channel(tau, &[(3, 0), (10, 2)]);
            assert_eq!(grid.channel(PAST + tau - 1), &want[..], "τ = {tau}");
        }
        assert_eq!(grid.get(30, 3, 0), pom(1));
        assert_eq!(grid.get(59, 2, 1), pom_neighbour(30));
        // Past channels as in mode PP.
        let mut pp = ContextGrid::new();
        build(&masks, Some(&input), GridMode::PP, &geo, &mut pp);
        assert_eq!(&grid.values()[..PAST * CELLS], &pp.values()[..PAST * CELLS]);
        assert!(pp.values()[PAST * CELLS..].iter().all(|v| *v == 0.0));
        // Mode P: only channel 29.
        let mut p = ContextGrid::new();
        build(&masks, Some(&input), GridMode::P, &geo, &mut p);
        for ch in 0..CHANNELS {
            let nonzero = p.channel(ch).iter().any(|v| *v != 0.0);
            assert_eq!(nonzero, ch == PAST - 1, "channel {ch}");
        }
        assert_eq!(p.channel(PAST - 1), grid.channel(PAST - 1));
        // PMP without predictions leaves the future zero; build clears what was there.
        build(&masks, None, GridMode::PMP, &geo, &mut grid);
        assert_eq!(grid, pp);
        // Not excluding the ego's vehicle draws it at the ego's cell in every future channel.
        let input = FutureInput { exclude_track: None, ..input };
        build(&masks, Some(&input), GridMode::PMP, &geo, &mut grid);
        assert_eq!(grid.get(45, EGO_ROW, EGO_COL), pom(16));
    }

    #[test]
    fn grid_future_overlaps_take_the_maximum() {
        let ego = |k: u32| (1.5 * W as f32, 100.0 + 1.2 * k as f32);
        let mut rows = track(1, 1, ego, 40);
        // Two vehicles in the ego lane, rows 1 and 2 (adjacent, so each one's centre is the
        // other's neighbour); one in the left lane at row 3 (its halo overlaps both).
        for (v, rows_ahead, lane) in [(2u32, 5.0f64, 0.0f64), (3, 4.0, 0.0), (4, 3.0, -1.0)] {
            rows.extend(track(
                v,
                1,
                move |k| (ego(k).0 + (lane * W) as f32, ego(k).1 + (rows_ahead * 15.0 * FT) as f32),
                40,
            ));
        }
        // One just beyond the front edge (row −1), ego lane: only its halo is in the grid.
        rows.extend(track(5, 1, |k| (ego(k).0, ego(k).1 + (7.0 * 15.0 * FT) as f32), 40));
        let ds = dataset(rows);
        let preds = PredictionCache::build(&ds, &ConstantVelocity::default()).unwrap();
        let (ex, ey) = ego(29);
        let ego_future = ego_projection((f64::from(ex), f64::from(ey)), (0.0, 12.0));
        let input = FutureInput {
            ds: &ds,
            preds: &preds,
            frame: 30,
            ego_future: &ego_future,
            exclude_track: Some(0),
        };
        let mut grid = ContextGrid::new();
        build(&[0; PAST], Some(&input), GridMode::PMP, &GridGeometry::default(), &mut grid);
        for tau in 1..=FUTURE {
            let want = expected_channel(tau, &[(1, 1), (2, 1), (3, 0), (-1, 1)]);
            let got = grid.channel(PAST + tau - 1);
            assert_eq!(got, &want[..], "τ = {tau}");
            // Maximum, not sum: nothing above P, no doubled neighbour value.
            assert!(got.iter().all(|v| *v == 0.0 || *v == pom(tau) || *v == pom_neighbour(tau)));
        }
        assert_eq!(grid.get(30, 1, 1), pom(1));
        assert_eq!(grid.get(30, 2, 1), pom(1));
        assert_eq!(grid.get(30, 0, 0), pom_neighbour(1));
        assert_eq!(grid.get(30, 2, 0), pom_neighbour(1));
        // The past channels are empty (all masks zero).
        assert!(grid.values()[..PAST * CELLS].iter().all(|v| *v == 0.0));
    }

    /// Ego samples from the real excerpt: (track index, row) with 29 frames of history.
    fn real_samples(ds: &Dataset, every: usize) -> Vec<(u32, usize)> {
        let mut out = Vec::new();
        for (ti, t) in ds.tracks.iter().enumerate() {
            for r in t.rows().skip(PAST - 1).step_by(every) {
                out.push((ti as u32, r));
            }
        }
        out
    }

    fn real_grid(
        ds: &Dataset,
        preds: &PredictionCache,
        (ti, row): (u32, usize),
        grid: &mut ContextGrid,
    ) {
        let t = &ds.tracks[ti as usize];
        let frame = t.first_frame + (row - t.offset as usize) as u32;
        let geo = GridGeometry::default();
        let masks: [u64; PAST] = std::array::from_fn(|k| {
            let r = row + k + 1 - PAST;
            let f = frame + k as u32 + 1 - PAST as u32;
            occupancy_mask(ds, f, (f64::from(ds.x[r]), f64::from(ds.y[r])), Some(ti), &geo)
        });
        let (vx, vy) = ConstantVelocity::default().velocity(ds, row);
        let pos = (f64::from(ds.x[row]), f64::from(ds.y[row]));
        let ego_future = ego_projection(pos, (vx / DT, vy / DT));
        let input =
            FutureInput { ds, preds, frame, ego_future: &ego_future, exclude_track: Some(ti) };
        build(&masks, Some(&input), GridMode::PMP, &geo, grid);
    }

    #[test]
    fn grid_occupancy_mask_matches_brute_force_on_real_data() {
        let ds = real();
        let geo = GridGeometry::default();
        let mut occupied = 0;
        for (ti, row) in real_samples(ds, 97) {
            let t = &ds.tracks[ti as usize];
            let frame = t.first_frame + (row - t.offset as usize) as u32;
            let ego = (f64::from(ds.x[row]), f64::from(ds.y[row]));
            let mut want = 0u64;
            for o in ds.occupants(frame) {
                if o.track == ti {
                    continue;
                }
                if let Some((r, c)) = geo.cell(f64::from(o.x) - ego.0, f64::from(o.y) - ego.1) {
                    want |= bit(r, c);
                }
            }
            assert_eq!(occupancy_mask(ds, frame, ego, Some(ti), &geo), want);
            occupied += want.count_ones();
        }
        assert!(occupied > 100, "the excerpt should have neighbours: {occupied}");
    }

    #[test]
    fn grid_compact_round_trip_on_real_grids() {
        let ds = real();
        let preds = PredictionCache::build(ds, &ConstantVelocity::default()).unwrap();
        let (mut grid, mut back) = (ContextGrid::new(), ContextGrid::new());
        let (mut past, mut centres, mut halos) = (0, 0, 0);
        for s in real_samples(ds, 211) {
            real_grid(ds, &preds, s, &mut grid);
            let c = CompactGrid::encode(&grid).unwrap();
            assert_eq!(c.as_bytes().len(), COMPACT_LEN);
            let c = CompactGrid::from_bytes(c.as_bytes()).unwrap();
            back.values_mut().fill(f32::NAN);
            c.decode(&mut back).unwrap();
            let bits = |g: &ContextGrid| g.values().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&grid), bits(&back));
            past += grid.values()[..PAST * CELLS].iter().filter(|v| **v == 1.0).count();
            for tau in 1..=FUTURE {
                let ch = grid.channel(PAST + tau - 1);
                centres += ch.iter().filter(|v| **v == pom(tau)).count();
                halos += ch.iter().filter(|v| **v == pom_neighbour(tau)).count();
            }
        }
        assert!(past > 100 && centres > 100 && halos > 100, "{past} {centres} {halos}");
    }

    #[test]
    fn ego_state_features_by_hand() {
        let lane = LANE_WIDTH_M;
        let road = 5.0 * lane;
        // Centre of lane 2 (of 5), on the road's centre line, straight, at 20 m/s, no lane
        // change asked for, a free lane ahead.
        let free = EgoPose { x: 2.5 * lane, yaw: 0.0, speed: 20.0, route_lanes: 0, lead: None };
        let e = ego_state(&free, lane, road);
        for (got, want) in e.iter().zip([0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]) {
            assert!((got - want).abs() < 1e-6, "{e:?}");
        }
        // A quarter lane right of lane 0's centre, heading 0.35 rad right, 30 m/s, asked for
        // one lane to the right, a leader 14.86 m ahead approached at 5 m/s.
        let pose = EgoPose {
            x: 0.75 * lane,
            yaw: 0.35,
            speed: 30.0,
            route_lanes: 1,
            lead: Some((LEAD_RANGE_M / 2.0, 5.0)),
        };
        let e = ego_state(&pose, lane, road);
        let want = [0.25, 0.75 / 5.0 - 0.5, 1.0, 0.5, 0.5, 0.5, 1f64.tanh()];
        for (got, want) in e.iter().zip(want) {
            assert!((f64::from(*got) - want).abs() < 1e-6, "{e:?} vs {want:?}");
        }
        // Off the road to the left, clamped; the route asks for five lanes left.
        let off = EgoPose {
            x: -30.0,
            yaw: -2.0,
            speed: 80.0,
            route_lanes: -5,
            lead: Some((-3.0, -40.0)),
        };
        let e = ego_state(&off, lane, road);
        assert_eq!((e[1], e[2], e[3], e[4], e[5]), (-1.0, -2.0, 1.0, -1.0, 0.0));
        assert!(e[6] < -0.99, "{e:?}");
        // Clearing a grid clears its ego state.
        let mut g = ContextGrid::new();
        g.set_ego(e);
        g.clear();
        assert_eq!(g.ego(), [0.0; EGO_FEATURES]);
    }

    #[test]
    fn grid_compact_round_trip_on_random_grids() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let (mut grid, mut back) = (ContextGrid::new(), ContextGrid::new());
        for _ in 0..200 {
            let density = rng.random_range(0.0..1.0);
            for (i, v) in grid.values_mut().iter_mut().enumerate() {
                let hit = rng.random_bool(density);
                *v = if i < PAST * CELLS {
                    if hit { 1.0 } else { 0.0 }
                } else {
                    let tau = (i - PAST * CELLS) / CELLS + 1;
                    match (hit, rng.random_bool(0.5)) {
                        (false, _) => 0.0,
                        (true, true) => pom(tau),
                        (true, false) => pom_neighbour(tau),
                    }
                };
            }
            let c = CompactGrid::encode(&grid).unwrap();
            let c2 = CompactGrid::from_bytes(c.as_bytes()).unwrap();
            assert_eq!(c, c2);
            c2.decode(&mut back).unwrap();
            assert!(
                grid.values().iter().zip(back.values()).all(|(a, b)| a.to_bits() == b.to_bits())
            );
        }
    }

    #[test]
    fn grid_compact_rejects_invalid_values_and_bytes() {
        let mut grid = ContextGrid::new();
        grid.values_mut()[ContextGrid::index(3, 4, 2)] = 0.5;
        let err = CompactGrid::encode(&grid).unwrap_err().to_string();
        assert!(err.contains("channel 3, row 4, col 2") && err.contains("0.5"), "{err}");
        for bad in [0.3f32, -0.0, f32::NAN, 1.0, pom(2), pom_neighbour(1) + 1e-7] {
            let mut grid = ContextGrid::new();
            grid.values_mut()[ContextGrid::index(PAST, 0, 0)] = bad;
            let err = CompactGrid::encode(&grid).unwrap_err().to_string();
            assert!(err.contains("channel 30, row 0, col 0") && err.contains("τ = 1"), "{err}");
        }
        let mut grid = ContextGrid::new();
        grid.values_mut()[ContextGrid::index(0, 0, 0)] = -0.0;
        assert!(CompactGrid::encode(&grid).is_err());

        let ok = CompactGrid::encode(&ContextGrid::new()).unwrap();
        let err = CompactGrid::from_bytes(&ok.as_bytes()[1..]).unwrap_err().to_string();
        assert!(err.contains("440 bytes, expected 441"), "{err}");
        let mut b = ok.as_bytes().to_vec();
        b[0] = 2;
        assert!(CompactGrid::from_bytes(&b).unwrap_err().to_string().contains("version 2"));
        let mut b = ok.as_bytes().to_vec();
        b[FUTURE_AT + 1] = 0b0011_0000; // value 6 of channel 30: code 3
        let err = CompactGrid::from_bytes(&b).unwrap_err().to_string();
        assert!(err.contains("channel 30, row 2, col 0") && err.contains("code 3"), "{err}");
        let mut b = ok.as_bytes().to_vec();
        b[COMPACT_LEN - 1] = 0b1000_0000;
        assert!(CompactGrid::from_bytes(&b).unwrap_err().to_string().contains("padding"));
        let mut b = ok.as_bytes().to_vec();
        b[FUTURE_AT - 1] = 0b1000_0000;
        assert!(CompactGrid::from_bytes(&b).unwrap_err().to_string().contains("padding"));
        assert_eq!(COMPACT_LEN, 441);
    }

    /// The future channels the naive way: every vehicle at `frame` within [`FUTURE_REACH_M`]
    /// of the ego, every τ, the `f64` cell of [`GridGeometry::cell`] (extended by one ring),
    /// its 3 × 3 block written by maximum.
    fn reference_future(f: &FutureInput<'_>, geo: &GridGeometry) -> Vec<f32> {
        let mut v = vec![0.0f32; FUTURE * CELLS];
        let ego_y = 2.0 * f.ego_future[0].1 - f.ego_future[1].1;
        for o in f.ds.occupants(f.frame) {
            if Some(o.track) == f.exclude_track || (f64::from(o.y) - ego_y).abs() > FUTURE_REACH_M {
                continue;
            }
            for tau in 1..=FUTURE {
                let (ox, oy) = f.preds.offset(o.row as usize, tau);
                let dx = f64::from(o.x) + f64::from(ox) - f.ego_future[tau - 1].0;
                let dy = f64::from(o.y) + f64::from(oy) - f.ego_future[tau - 1].1;
                let Some((r, c)) = geo.locate(dx, dy) else { continue };
                for rr in r - 1..=r + 1 {
                    for cc in c - 1..=c + 1 {
                        if (0..ROWS as i32).contains(&rr) && (0..COLS as i32).contains(&cc) {
                            let val =
                                if (rr, cc) == (r, c) { pom(tau) } else { pom_neighbour(tau) };
                            let i = (tau - 1) * CELLS + rr as usize * COLS + cc as usize;
                            v[i] = v[i].max(val);
                        }
                    }
                }
            }
        }
        v
    }

    fn check_against_reference(ds: &Dataset, every: usize) -> usize {
        let preds = PredictionCache::build(ds, &ConstantVelocity::default()).unwrap();
        let geo = GridGeometry::default();
        let mut grid = ContextGrid::new();
        let mut nonzero = 0;
        for (ti, row) in real_samples(ds, every) {
            let t = &ds.tracks[ti as usize];
            let frame = t.first_frame + (row - t.offset as usize) as u32;
            let (vx, vy) = ConstantVelocity::default().velocity(ds, row);
            let pos = (f64::from(ds.x[row]), f64::from(ds.y[row]));
            let ego_future = ego_projection(pos, (vx / DT, vy / DT));
            let input = FutureInput {
                ds,
                preds: &preds,
                frame,
                ego_future: &ego_future,
                exclude_track: Some(ti),
            };
            build(&[0; PAST], Some(&input), GridMode::PMP, &geo, &mut grid);
            let want = reference_future(&input, &geo);
            let got = &grid.values()[PAST * CELLS..];
            if got != &want[..] {
                let i = got.iter().zip(&want).position(|(a, b)| a != b).unwrap();
                panic!(
                    "vehicle {} frame {frame}: {} is {} but should be {}",
                    t.vehicle,
                    describe(PAST * CELLS + i),
                    got[i],
                    want[i]
                );
            }
            nonzero += want.iter().filter(|v| **v != 0.0).count();
        }
        nonzero
    }

    #[test]
    fn grid_future_matches_a_naive_reference() {
        assert!(check_against_reference(real(), 37) > 10_000);
        assert!(check_against_reference(&dense_scene(), 211) > 10_000);
    }

    /// Congested synthetic traffic, denser than any NGSIM window: 6 lanes, a vehicle every
    /// 9 m in every lane, lane speeds 6..11 m/s, every fifth vehicle drifting sideways.
    fn dense_scene() -> Dataset {
        let mut rows = Vec::new();
        let mut id = 1;
        for lane in 0..6u32 {
            for n in 0..80u32 {
                let drift = if n % 5 == 0 { 0.03 } else { 0.0 };
                let speed = 0.1 * (6.0 + lane as f32);
                let (x0, y0) = ((lane as f32 + 0.5) * W as f32, 9.0 * n as f32 + lane as f32);
                rows.extend(track(
                    id,
                    1,
                    move |k| (x0 + drift * k as f32, y0 + speed * k as f32),
                    320,
                ));
                id += 1;
            }
        }
        dataset(rows)
    }

    fn time_steps(name: &str, ds: &Dataset, every: usize) {
        time_steps_n(name, ds, every, usize::MAX)
    }

    fn time_steps_n(name: &str, ds: &Dataset, every: usize, limit: usize) {
        use std::time::Instant;
        let preds = PredictionCache::build(ds, &ConstantVelocity::default()).unwrap();
        let geo = GridGeometry::default();
        let mut grid = ContextGrid::new();
        let prepared: Vec<_> = real_samples(ds, every)
            .into_iter()
            .skip(1000)
            .take(limit)
            .map(|(ti, row)| {
                let t = &ds.tracks[ti as usize];
                let frame = t.first_frame + (row - t.offset as usize) as u32;
                let masks: [u64; PAST] = std::array::from_fn(|k| {
                    let r = row + k + 1 - PAST;
                    let f = frame + k as u32 + 1 - PAST as u32;
                    occupancy_mask(ds, f, (f64::from(ds.x[r]), f64::from(ds.y[r])), Some(ti), &geo)
                });
                let (vx, vy) = ConstantVelocity::default().velocity(ds, row);
                let pos = (f64::from(ds.x[row]), f64::from(ds.y[row]));
                (ti, frame, pos, masks, ego_projection(pos, (vx / DT, vy / DT)))
            })
            .collect();
        let reps = (50_000 / prepared.len()).max(1);
        let n = (reps * prepared.len()) as f64;
        let mut acc = 0u64;
        // Best of 3 runs of each: the machine is shared.
        let best = |run: &mut dyn FnMut()| {
            (0..3)
                .map(|_| {
                    let started = Instant::now();
                    run();
                    started.elapsed().as_secs_f64() / n * 1e9
                })
                .fold(f64::INFINITY, f64::min)
        };
        let step = best(&mut || {
            for _ in 0..reps {
                for (ti, frame, pos, masks, ego_future) in &prepared {
                    acc = acc.wrapping_add(occupancy_mask(ds, *frame, *pos, Some(*ti), &geo));
                    let input = FutureInput {
                        ds,
                        preds: &preds,
                        frame: *frame,
                        ego_future,
                        exclude_track: Some(*ti),
                    };
                    build(masks, Some(&input), GridMode::PMP, &geo, &mut grid);
                    acc = acc.wrapping_add(u64::from(grid.values()[1000].to_bits()));
                }
            }
        });
        let mask = best(&mut || {
            for _ in 0..reps {
                for (ti, frame, pos, _, _) in &prepared {
                    acc = acc.wrapping_add(occupancy_mask(ds, *frame, *pos, Some(*ti), &geo));
                }
            }
        });
        let pp = best(&mut || {
            for _ in 0..reps {
                for (_, _, _, masks, _) in &prepared {
                    build(masks, None, GridMode::PP, &geo, &mut grid);
                    acc = acc.wrapping_add(u64::from(grid.values()[1000].to_bits()));
                }
            }
        });
        let (mut past, mut future, mut cells) = (0usize, 0usize, 0usize);
        for (ti, frame, pos, masks, ego_future) in &prepared {
            past += ds.near(*frame, pos.1 as f32, (geo.reach_m() + REACH_SLACK_M) as f32).len();
            future += ds.near(*frame, pos.1 as f32, FUTURE_REACH_M as f32).len();
            let input = FutureInput {
                ds,
                preds: &preds,
                frame: *frame,
                ego_future,
                exclude_track: Some(*ti),
            };
            build(masks, Some(&input), GridMode::PMP, &geo, &mut grid);
            cells += grid.values().iter().filter(|v| **v != 0.0).count();
        }
        let m = prepared.len() as f64;
        eprintln!(
            "{name}: mask + PMP build {step:.0} ns/step; mask {mask:.0} ns; PP build {pp:.0} ns; \
             candidates past {:.1}, future {:.1}; nonzero cells {:.0} ({} samples, {acc:x})",
            past as f64 / m,
            future as f64 / m,
            cells as f64 / m,
            prepared.len()
        );
    }

    /// Release-mode timing of one step's grid work (one mask and one build):
    /// `cargo test -p pmp-common --release --lib grid_timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing; run in release mode"]
    fn grid_timing_release() {
        // Every row in order (what an episode does: frame after frame), then a sparse sample
        // (cold caches: each step far from the previous one).
        if std::env::var_os("GRID_TIMING_DENSE_ONLY").is_none() {
            time_steps("real excerpt, episode order", real(), 1);
        }
        time_steps("real excerpt, stride 13", real(), 13);
        let dense = dense_scene();
        time_steps("dense synthetic, episode order", &dense, 1);
        time_steps("dense synthetic, stride 7", &dense, 7);
        time_steps_n("dense synthetic, 200 steps (hot caches)", &dense, 1, 200);
    }
}
