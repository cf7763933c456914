//! Criterion benchmark of the context-aware grid: `occupancy_mask` and `build` for ego
//! positions sampled from the real US-101 excerpt, and from a congested synthetic scene
//! denser than any NGSIM window (the worst case of the environment's per-step cost).
//!
//! `cargo bench -p pmp-common --bench grid` (registered with `harness = false`).

use std::hint::black_box;
use std::path::PathBuf;

use criterion::{Criterion, criterion_group, criterion_main};
use pmp_common::grid::{
    self, CompactGrid, ContextGrid, FutureInput, GridGeometry, GridMode, PAST, ego_projection,
};
use pmp_common::ngsim::{self, Dataset, Location, ParseOptions, ParseReport, RawRow};
use pmp_common::predict::{ConstantVelocity, PredictionCache};
use pmp_common::units::{DT, LANE_WIDTH_M};

/// One ego sample: track index, frame, position, past masks and future projection.
struct Sample {
    track: u32,
    frame: u32,
    pos: (f64, f64),
    masks: [u64; PAST],
    ego_future: [(f64, f64); grid::FUTURE],
}

fn real_excerpt() -> Dataset {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
    let (mut sets, _) =
        ngsim::load(&[path], &ParseOptions::default()).expect("the real NGSIM excerpt loads");
    sets.remove(0)
}

/// 6 lanes, a vehicle every 9 m in every lane, lane speeds 6..11 m/s, every fifth vehicle
/// drifting sideways: about 40 candidates per query.
fn dense_scene() -> Dataset {
    let w = LANE_WIDTH_M as f32;
    let mut rows = Vec::new();
    let mut id = 1u32;
    for lane in 0..6u32 {
        for n in 0..80u32 {
            let drift = if n % 5 == 0 { 0.03 } else { 0.0 };
            let speed = 0.1 * (6.0 + lane as f32);
            let (x0, y0) = ((lane as f32 + 0.5) * w, 9.0 * n as f32 + lane as f32);
            for k in 0..320u32 {
                rows.push(RawRow {
                    vehicle: id,
                    frame: 1 + k,
                    time_ms: 100 * i64::from(1 + k),
                    x: x0 + drift * k as f32,
                    y: y0 + speed * k as f32,
                    length: 4.5,
                    width: 2.0,
                    speed: speed * 10.0,
                    accel: 0.0,
                    class: 2,
                    lane: 1 + lane as u8,
                    file: 0,
                    line: 1 + k,
                });
            }
            id += 1;
        }
    }
    Dataset::from_rows(Location::Us101, 0, rows, &mut ParseReport::default(), false)
        .expect("the synthetic scene is valid")
}

/// Every `every`-th row with 29 frames of history, as an ego.
fn samples(ds: &Dataset, every: usize, geo: &GridGeometry) -> Vec<Sample> {
    let cv = ConstantVelocity::default();
    let mut out = Vec::new();
    for (ti, t) in ds.tracks.iter().enumerate() {
        for row in t.rows().skip(PAST - 1).step_by(every) {
            let frame = t.first_frame + (row - t.offset as usize) as u32;
            let masks = std::array::from_fn(|k| {
                let r = row + k + 1 - PAST;
                let f = frame + k as u32 + 1 - PAST as u32;
                let ego = (f64::from(ds.x[r]), f64::from(ds.y[r]));
                grid::occupancy_mask(ds, f, ego, Some(ti as u32), geo)
            });
            let (vx, vy) = cv.velocity(ds, row);
            let pos = (f64::from(ds.x[row]), f64::from(ds.y[row]));
            let ego_future = ego_projection(pos, (vx / DT, vy / DT));
            out.push(Sample { track: ti as u32, frame, pos, masks, ego_future });
        }
    }
    out
}

fn bench_scene(c: &mut Criterion, name: &str, ds: &Dataset, every: usize) {
    let geo = GridGeometry::default();
    let preds = PredictionCache::build(ds, &ConstantVelocity::default())
        .expect("constant-velocity predictions fit the cache");
    let samples = samples(ds, every, &geo);
    let mut group = c.benchmark_group(name);

    let mut i = 0;
    group.bench_function("occupancy_mask", |b| {
        b.iter(|| {
            i = (i + 1) % samples.len();
            let s = &samples[i];
            black_box(grid::occupancy_mask(ds, s.frame, s.pos, Some(s.track), &geo))
        })
    });

    for mode in GridMode::ALL {
        let mut out = ContextGrid::new();
        let mut i = 0;
        group.bench_function(format!("build_{mode}"), |b| {
            b.iter(|| {
                i = (i + 1) % samples.len();
                let s = &samples[i];
                let input = FutureInput {
                    ds,
                    preds: &preds,
                    frame: s.frame,
                    ego_future: &s.ego_future,
                    exclude_track: Some(s.track),
                };
                grid::build(&s.masks, Some(&input), mode, &geo, &mut out);
                black_box(out.values()[0])
            })
        });
    }

    // What the environment does per step: one new mask (the other 29 from its ring) and
    // one PMP build.
    let mut out = ContextGrid::new();
    let mut i = 0;
    group.bench_function("step_mask_and_build_pmp", |b| {
        b.iter(|| {
            i = (i + 1) % samples.len();
            let s = &samples[i];
            let mut masks = s.masks;
            masks[PAST - 1] = grid::occupancy_mask(ds, s.frame, s.pos, Some(s.track), &geo);
            let input = FutureInput {
                ds,
                preds: &preds,
                frame: s.frame,
                ego_future: &s.ego_future,
                exclude_track: Some(s.track),
            };
            grid::build(&masks, Some(&input), GridMode::PMP, &geo, &mut out);
            black_box(out.values()[0])
        })
    });

    let grids: Vec<CompactGrid> = samples
        .iter()
        .take(512)
        .map(|s| {
            let input = FutureInput {
                ds,
                preds: &preds,
                frame: s.frame,
                ego_future: &s.ego_future,
                exclude_track: Some(s.track),
            };
            grid::build(&s.masks, Some(&input), GridMode::PMP, &geo, &mut out);
            CompactGrid::encode(&out).expect("a built grid encodes")
        })
        .collect();
    let mut full = Vec::with_capacity(grids.len());
    for g in &grids {
        let mut d = ContextGrid::new();
        g.decode(&mut d).expect("an encoded grid decodes");
        full.push(d);
    }
    let mut i = 0;
    group.bench_function("compact_encode", |b| {
        b.iter(|| {
            i = (i + 1) % full.len();
            black_box(CompactGrid::encode(&full[i]).expect("valid grid"))
        })
    });
    let mut i = 0;
    group.bench_function("compact_decode", |b| {
        b.iter(|| {
            i = (i + 1) % grids.len();
            grids[i].decode(&mut out).expect("valid compact grid");
            black_box(out.values()[0])
        })
    });
    group.finish();
}

fn grid_benches(c: &mut Criterion) {
    bench_scene(c, "grid/us101-excerpt", &real_excerpt(), 13);
    bench_scene(c, "grid/dense-synthetic", &dense_scene(), 7);
}

criterion_group!(benches, grid_benches);
criterion_main!(benches);
