//! Cell sizes ([`GridGeometry`]), the branch-free cell lookup of the hot loops and the tables
//! of the grid extended by one ring of cells.

use serde::{Deserialize, Serialize};

use super::{COLS, ROWS};
use crate::units::{LANE_WIDTH_M, M_PER_FT};
use crate::{Error, Result};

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
    ///
    /// [`road_edge_mask`]: super::road_edge_mask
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
    pub(super) fn locate(&self, dx: f64, dy: f64) -> Option<(i32, i32)> {
        let e = Lookup::new(self).ext_index(dx, dy);
        (e < EXT_CELLS).then_some(((e / EXT_COLS) as i32 - 1, (e % EXT_COLS) as i32 - 1))
    }
}

/// Positions within this fraction of a cell below a cell boundary count as on it.
const SNAP: f64 = 1e-9;

/// A [`GridGeometry`] prepared for the hot loops: reciprocals instead of divisions.
#[derive(Clone, Copy)]
pub(super) struct Lookup {
    pub(super) inv_row: f64,
    pub(super) inv_lane: f64,
}

impl Lookup {
    #[inline]
    pub(super) fn new(geo: &GridGeometry) -> Lookup {
        Lookup { inv_row: 1.0 / geo.row_length_m, inv_lane: 1.0 / geo.lane_width_m }
    }

    /// Index `(row + 1) * EXT_COLS + (col + 1)` of the extended-grid cell of offset
    /// `(dx, dy)`, or `EXT_CELLS` outside the extended grid (and for NaN).
    #[inline(always)]
    pub(super) fn ext_index(self, dx: f64, dy: f64) -> usize {
        ext_index_scaled(dx * self.inv_lane, dy * self.inv_row + ROW_BIAS) as usize
    }
}

/// `1.5 · 2⁵²`: adding it to an `f64` of magnitude below 2⁵¹ rounds it to an integer held in
/// the low bits of the sum's mantissa.
const ROUND: f64 = 6_755_399_441_055_744.0;
/// Added to the rows ahead of the ego so that rounding gives the extended row counted from
/// the back: `t + 1/2 ∈ [k, k + 1)` is extended row `13 − k`, and the snap moves positions just
/// below a boundary onto it.
pub(super) const ROW_BIAS: f64 = ROWS as f64 / 2.0 + 0.5 + SNAP;

/// The extended-grid cell index of a position `l` lanes right of the ego and `t − ROW_BIAS`
/// rows ahead of it, or `EXT_CELLS` outside (and for NaN). Branch-free and free of
/// float-to-integer casts, so the compiler vectorises loops over it.
#[inline(always)]
pub(super) fn ext_index_scaled(l: f64, t: f64) -> u32 {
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

/// Columns of the grid extended by one ring of cells (rows likewise have `ROWS + 2`).
const EXT_COLS: usize = COLS + 2;
/// Cells of the extended grid, index `(row + 1) * EXT_COLS + (col + 1)`.
const EXT_CELLS: usize = (ROWS + 2) * EXT_COLS;

/// For each cell of the extended grid: the mask bit of the cell itself (0 outside the grid)
/// and the mask bits of its 8 neighbours that are inside the grid; entry `EXT_CELLS` (beyond
/// the extended grid) is empty.
pub(super) static SPLAT: [(u64, u64); EXT_CELLS + 1] = splat_table();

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
