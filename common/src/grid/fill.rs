//! Building a grid: the past and present [`occupancy_mask`]s, the [`road_edge_mask`], the ego's
//! [`ego_projection`], and [`build`] with the future channels.

use super::geometry::{Lookup, ROW_BIAS, SPLAT, ext_index_scaled};
use super::{
    ALPHABET, CELL_BITS, CELLS, COLS, ContextGrid, FUTURE, FUTURE_REACH_M, GridGeometry, GridMode,
    LEN, PAST, ROWS,
};
use crate::ngsim::Dataset;
use crate::predict::PredictionCache;
use crate::units::DT;

/// Small margin added to the longitudinal reach of candidate queries, metres, against the
/// `f32` rounding of positions.
pub(super) const REACH_SLACK_M: f64 = 0.5;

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
///
/// [`pom`]: super::pom
/// [`pom_neighbour`]: super::pom_neighbour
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
