use super::compact::{FUTURE_AT, describe};
use super::fill::REACH_SLACK_M;
use super::*;
use crate::ngsim::Dataset;
use crate::units::{DT, LANE_WIDTH_M, M_PER_FT};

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
    let input = FutureInput { ds, preds, frame, ego_future: &ego_future, exclude_track: Some(ti) };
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
    let free = EgoPose {
        x: 2.5 * lane,
        yaw: 0.0,
        speed: 20.0,
        route_lanes: 0,
        lead: None,
        traffic_speed: None,
    };
    let e = ego_state(&free, lane, road);
    for (got, want) in e.iter().zip([0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]) {
        assert!((got - want).abs() < 1e-6, "{e:?}");
    }
    // A quarter lane right of lane 0's centre, heading 0.35 rad right, 30 m/s, asked for
    // one lane to the right, a leader 14.86 m ahead approached at 5 m/s, traffic around at
    // 25 m/s.
    let pose = EgoPose {
        x: 0.75 * lane,
        yaw: 0.35,
        speed: 30.0,
        route_lanes: 1,
        lead: Some((LEAD_RANGE_M / 2.0, 5.0)),
        traffic_speed: Some(25.0),
    };
    let e = ego_state(&pose, lane, road);
    let want = [0.25, 0.75 / 5.0 - 0.5, 1.0, 0.5, 0.5, 0.5, 1f64.tanh(), (-1f64).tanh()];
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
        traffic_speed: Some(0.0),
    };
    let e = ego_state(&off, lane, road);
    assert_eq!((e[1], e[2], e[3], e[4], e[5]), (-1.0, -2.0, 1.0, -1.0, 0.0));
    assert!(e[6] < -0.99 && e[7] < -0.99, "{e:?}");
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
        assert!(grid.values().iter().zip(back.values()).all(|(a, b)| a.to_bits() == b.to_bits()));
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
                        let val = if (rr, cc) == (r, c) { pom(tau) } else { pom_neighbour(tau) };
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
            rows.extend(track(id, 1, move |k| (x0 + drift * k as f32, y0 + speed * k as f32), 320));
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
        let input =
            FutureInput { ds, preds: &preds, frame: *frame, ego_future, exclude_track: Some(*ti) };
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

/// Fuzz harness of the compact grid decoder (crate::fuzz): mutated encodings of real grids are
/// refused with an error or decode to valid grids (past values 0 or 1, future values in
/// [0, 1]), never a panic; an accepted input re-encodes to the same bytes.
#[test]
fn fuzz_the_compact_grid_decoder() {
    let ds = real();
    let preds = PredictionCache::build(ds, &ConstantVelocity::default()).unwrap();
    let mut grid = ContextGrid::new();
    let corpus: Vec<Vec<u8>> = real_samples(ds, 97)
        .into_iter()
        .take(40)
        .map(|s| {
            real_grid(ds, &preds, s, &mut grid);
            CompactGrid::encode(&grid).unwrap().as_bytes().to_vec()
        })
        .collect();
    let mut out = ContextGrid::new();
    let stats =
        crate::fuzz::run("compact-grid", &corpus, crate::fuzz::iterations(20_000), 17, |b| {
            let c = CompactGrid::from_bytes(b).map_err(|e| e.to_string())?;
            c.decode(&mut out).map_err(|e| e.to_string())?;
            let (past, future) = out.values().split_at(PAST * CELLS);
            assert!(past.iter().all(|&v| v == 0.0 || v == 1.0), "past values must be 0 or 1");
            assert!(future.iter().all(|v| (0.0..=1.0).contains(v)), "future values in [0, 1]");
            let again = CompactGrid::encode(&out).map_err(|e| e.to_string())?;
            assert_eq!(again.as_bytes(), b, "an accepted encoding must round-trip");
            Ok(())
        });
    assert!(stats.refused > 0 && stats.accepted > 0, "{stats}");
}
