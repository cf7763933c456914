//! Unit tests: charts and renders are written as valid files of the expected size, are not
//! blank, and put things where they belong; bad input is an error, not a panic.

use std::collections::HashSet;
use std::path::Path;
use std::sync::Arc;

use pmp_common::action::{Action, ActionConfig, Lateral, Longitudinal};
use pmp_common::env::{Env, EnvConfig, Scenario};
use pmp_common::grid::GridMode;
use pmp_common::labels::LabelConfig;
use pmp_common::ngsim::{Dataset, Location, ParseReport, RawRow};
use pmp_common::predict::{ConstantVelocity, PredictionCache};

use crate::render::{self, FrameView, RenderOptions};
use crate::{
    Error, RecordOptions, Series, bar_chart, line_chart, png_and_svg, read_gif_frames, read_png,
    record_episode, render_gif, render_png,
};

fn distinct_colours(rgb: &[u8]) -> usize {
    rgb.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect::<HashSet<_>>().len()
}

/// Three vehicles at 10 m/s for 20 s on US-101 (6 lanes): vehicle 1 in lane 3 (the ego's
/// episode), vehicle 2 20 m ahead in lane 4, vehicle 3 10 m behind in lane 2.
fn scenario() -> Arc<Scenario> {
    let lane = |l: f32| (l - 0.5) * 3.6576;
    let mut rows = Vec::new();
    for (vehicle, x, y0) in [(1u32, lane(3.0), 0.0f32), (2, lane(4.0), 20.0), (3, lane(2.0), -10.0)]
    {
        let id = (x / 3.6576).ceil() as u8;
        rows.extend(
            RawRow::track(vehicle, 1, 200, 10.0, |i| (x, y0 + i as f32))
                .into_iter()
                .map(|r| RawRow { lane: id, ..r }),
        );
    }
    let ds = Dataset::from_rows(Location::Us101, 0, rows, &mut ParseReport::default(), false)
        .expect("dataset");
    let preds = PredictionCache::build(&ds, &ConstantVelocity::default()).expect("predictions");
    Arc::new(
        Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())
            .expect("scenario"),
    )
}

fn record(every: usize, max: Option<usize>, only: Option<usize>) -> crate::Recording {
    let sc = scenario();
    let mut env = Env::new(sc, EnvConfig::default());
    let opts = RecordOptions {
        every,
        max_frames: max,
        only_step: only,
        title: "vehicle 1 · test · us-101".into(),
    };
    record_episode(&mut env, 0, &opts, |_, _| Action::CRUISE).expect("episode")
}

#[test]
fn a_line_chart_is_a_png_and_an_svg_of_900_by_500() {
    let dir = tempfile::tempdir().unwrap();
    let series = vec![
        Series::new("sine", (0..50).map(|i| (i as f64 * 0.1, (i as f64 * 0.1).sin())).collect()),
        Series::new("line", vec![(0.0, -1.0), (5.0, 1.0)]),
        Series::new("one point", vec![(2.5, 0.0)]),
    ];
    let [png, svg] = png_and_svg(&dir.path().join("sub/chart"), |p| {
        line_chart(&series, "A title", "x (s)", "y (m)", p)
    })
    .unwrap();
    assert_eq!(png.file_name().unwrap(), "chart.png");
    let (w, h, rgb) = read_png(&png).unwrap();
    assert_eq!((w, h), (900, 500));
    assert!(distinct_colours(&rgb) > 20, "{} colours", distinct_colours(&rgb));
    // The series' colours are there.
    let has = |c: [u8; 3]| rgb.chunks_exact(3).any(|p| p == c);
    assert!(has([0x4e, 0x79, 0xa7]) && has([0xf2, 0x8e, 0x2b]));
    let s = std::fs::read_to_string(&svg).unwrap();
    assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"), "{}", &s[..80]);
    assert!(s.contains("width=\"900\"") && s.contains("height=\"500\""));
    for text in ["A title", "x (s)", "y (m)", "sine", "one point"] {
        assert!(s.contains(text), "the SVG lacks `{text}`");
    }
}

#[test]
fn a_bar_chart_has_bars_whiskers_and_labels() {
    let dir = tempfile::tempdir().unwrap();
    let groups = vec![
        (
            "near collision %".to_string(),
            vec![("rule".to_string(), 3.0, Some((2.5, 3.6))), ("ddqn".to_string(), 1.2, None)],
        ),
        ("uncomfortable %".to_string(), vec![("rule".to_string(), 0.5, Some((0.2, 0.9)))]),
    ];
    let svg = dir.path().join("bars.svg");
    bar_chart(&groups, "Metrics", "% of steps", &svg).unwrap();
    let s = std::fs::read_to_string(&svg).unwrap();
    for text in ["Metrics", "% of steps", "near collision %", "uncomfortable %", "rule", "ddqn"] {
        assert!(s.contains(text), "the SVG lacks `{text}`");
    }
    let png = dir.path().join("bars.PNG");
    bar_chart(&groups, "Metrics", "% of steps", &png).unwrap();
    let (w, h, rgb) = read_png(&png).unwrap();
    assert_eq!((w, h), (900, 500));
    let count = |c: [u8; 3]| rgb.chunks_exact(3).filter(|p| *p == c).count();
    // Two bars of the first series, one of the second, each thousands of pixels.
    assert!(count([0x4e, 0x79, 0xa7]) > 3000, "{}", count([0x4e, 0x79, 0xa7]));
    assert!(count([0xf2, 0x8e, 0x2b]) > 1000);
    assert!(distinct_colours(&rgb) > 20);
}

#[test]
fn bad_chart_input_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.png");
    let err = line_chart(&[], "t", "x", "y", &p).unwrap_err();
    assert!(matches!(err, Error::Invalid { .. }), "{err}");
    let nan = [Series::new("bad", vec![(0.0, f64::NAN)])];
    assert!(line_chart(&nan, "t", "x", "y", &p).unwrap_err().to_string().contains("not finite"));
    let ok = [Series::new("ok", vec![(0.0, 1.0), (1.0, 2.0)])];
    let err = line_chart(&ok, "t", "x", "y", &dir.path().join("c.jpg")).unwrap_err();
    assert!(matches!(err, Error::Format { .. }), "{err}");
    assert!(bar_chart(&[], "t", "y", &p).is_err());
    let inf = vec![("g".to_string(), vec![("a".to_string(), 1.0, Some((0.0, f64::INFINITY)))])];
    assert!(bar_chart(&inf, "t", "y", &p).is_err());
    // A flat series still plots (its range is widened).
    line_chart(&[Series::new("flat", vec![(1.0, 5.0), (2.0, 5.0)])], "t", "x", "y", &p).unwrap();
    assert!(!dir.path().join("c.jpg").exists());
}

#[test]
fn a_frame_captures_the_scene_and_the_grid() {
    let rec = record(1, None, Some(10));
    assert_eq!(rec.frames.len(), 1);
    assert_eq!(rec.steps, 11);
    assert_eq!(rec.episode_steps, 170);
    let f = &rec.frames[0];
    assert_eq!(f.ego.id, 1);
    assert!((f.time_s - 1.0).abs() < 1e-9, "{}", f.time_s);
    assert!((f.speed - 10.0).abs() < 0.01, "{}", f.speed);
    assert_eq!(f.road.lanes, 6);
    assert_eq!(f.action, Some(Action::CRUISE));
    let ids: Vec<u32> = f.neighbours.iter().map(|v| v.id).collect();
    assert_eq!(ids.len(), 2, "{ids:?}");
    assert!(ids.contains(&2) && ids.contains(&3));
    // Vehicle 2 is 20 m ahead, one lane right: row 6 − round(20 / 4.572) = 2, col 2;
    // vehicle 3 10 m behind, one lane left: row 6 + 2 = 8, col 0.
    let g = f.grid.as_ref().unwrap();
    assert_eq!(g.mode, GridMode::PMP);
    assert_eq!(g.present[2][2], 1.0);
    assert_eq!(g.present[8][0], 1.0);
    assert_eq!(g.present.iter().flatten().filter(|&&v| v > 0.0).count(), 2);
    assert!(g.future_max[2][2] > 0.9, "{}", g.future_max[2][2]);
    // Predictions: 30 poses each, opacity P(τ) falling with τ.
    let v2 = f.neighbours.iter().find(|v| v.id == 2).unwrap();
    assert_eq!(v2.future.len(), 30);
    assert!(v2.future[0].p > v2.future[29].p);
    // 1 m per step for 30 steps.
    assert!((v2.future[29].y - (v2.y + 30.0)).abs() < 0.05, "{:?}", v2.future[29]);
    assert_eq!(f.ego.future.len(), 30);
}

#[test]
fn a_render_puts_the_ego_and_the_neighbours_in_their_places() {
    let rec = record(1, None, Some(20));
    let f = &rec.frames[0];
    let opts = RenderOptions::default();
    let (w, h, rgb) = render::render_rgb(f, &opts).unwrap();
    assert_eq!(w, 1000);
    assert!((380..=600).contains(&h), "{h}");
    assert!(distinct_colours(&rgb) > 30);
    let at = |p: (f64, f64)| {
        let (x, y) = (p.0.round() as usize, p.1.round() as usize);
        let o = (y * w as usize + x) * 3;
        [rgb[o], rgb[o + 1], rgb[o + 2]]
    };
    let l = render::test_layout(f, &opts);
    // Just behind the ego's front centre: the ego's colour.
    let ego = l.to_px(f.ego.y, f.ego.x, f.ego.y - 1.0);
    assert_eq!(at(ego), [238, 108, 32], "ego pixel at {ego:?}");
    // Near the rear of vehicle 2 (the centre holds its id): a vehicle's colour.
    let v2 = f.neighbours.iter().find(|v| v.id == 2).unwrap();
    let p = l.to_px(f.ego.y, v2.x + 0.5, v2.y - v2.length + 0.6);
    assert_eq!(at(p), [58, 120, 216], "vehicle 2 pixel at {p:?}");
    // Between the vehicles on the road, far from everything: the road's grey.
    let road = l.to_px(f.ego.y, 5.5 * 3.6576, f.ego.y - 40.0);
    assert_eq!(at(road), [112, 112, 112]);
}

#[test]
fn a_png_frame_and_a_gif_episode_are_written() {
    let dir = tempfile::tempdir().unwrap();
    let rec = record(5, Some(12), None);
    assert_eq!(rec.frames.len(), 12);
    assert_eq!(rec.steps, 56, "recording stops after the last frame wanted");
    let png = dir.path().join("frame.png");
    render_png(&rec.frames[3], &png).unwrap();
    let (w, h, rgb) = read_png(&png).unwrap();
    assert_eq!(w, 1000);
    assert!(distinct_colours(&rgb) > 30);

    let gif = dir.path().join("episode.gif");
    render_gif(&rec.frames, &gif, 10.0).unwrap();
    let (gw, gh, frames) = read_gif_frames(&gif).unwrap();
    assert_eq!((gw, gh), (w, h));
    assert_eq!(frames.len(), 12);
    for f in &frames {
        assert!(distinct_colours(f) > 20);
    }
    // The composed frames differ (the scene moves) and the 4th looks like the PNG of it.
    assert_ne!(frames[0], frames[11]);
    let close = frames[3]
        .chunks_exact(3)
        .zip(rgb.chunks_exact(3))
        .filter(|(a, b)| a.iter().zip(b.iter()).all(|(x, y)| x.abs_diff(*y) <= 24))
        .count();
    let n = (w * h) as usize;
    assert!(close * 100 >= n * 97, "only {close} of {n} pixels match the PNG");
    let bytes = std::fs::read(&gif).unwrap();
    assert_eq!(&bytes[..6], b"GIF89a");
}

#[test]
fn bad_render_input_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let rec = record(1, None, Some(0));
    let f = rec.frames[0].clone();
    assert!(matches!(render_png(&f, &dir.path().join("a.gif")), Err(Error::Format { .. })));
    assert!(matches!(render_gif(&[], &dir.path().join("a.gif"), 10.0), Err(Error::Invalid { .. })));
    assert!(render_gif(std::slice::from_ref(&f), &dir.path().join("a.gif"), 0.0).is_err());
    assert!(render_gif(std::slice::from_ref(&f), &dir.path().join("a.gif"), f64::NAN).is_err());
    let mut bad = f.clone();
    bad.ego.x = f64::NAN;
    assert!(render_png(&bad, &dir.path().join("a.png")).is_err());
    let mut bad = f.clone();
    bad.road.lanes = 0;
    assert!(render_png(&bad, &dir.path().join("a.png")).is_err());
    let opts = RenderOptions { half_window_m: 0.0, ..RenderOptions::default() };
    assert!(crate::render_png_with(&f, &opts, &dir.path().join("a.png")).is_err());
    assert!(!Path::new(&dir.path().join("a.png")).exists());

    let sc = scenario();
    let mut env = Env::new(sc, EnvConfig::default());
    let opts = RecordOptions::default();
    let cruise = |_: &Env, _: &pmp_common::grid::ContextGrid| Action::CRUISE;
    assert!(record_episode(&mut env, 7, &opts, cruise).is_err(), "no track 7");
    let zero = RecordOptions { every: 0, ..RecordOptions::default() };
    assert!(record_episode(&mut env, 0, &zero, cruise).is_err());
    let past = RecordOptions { only_step: Some(170), ..RecordOptions::default() };
    assert!(record_episode(&mut env, 0, &past, cruise).unwrap_err().to_string().contains("170"));
}

#[test]
fn events_are_captioned_and_views_without_a_grid_render() {
    let sc = scenario();
    let mut env = Env::new(sc, EnvConfig::default());
    let opts = RecordOptions { every: 1, ..RecordOptions::default() };
    let left = Action::new(Lateral::HardLeft, Longitudinal::Cruise);
    let rec = record_episode(&mut env, 0, &opts, |_, _| left).unwrap();
    assert!(rec.off_road > 0, "hard left for 17 s leaves the road");
    let f: &FrameView =
        rec.frames.iter().find(|f| f.events.iter().any(|e| e == "off road")).unwrap();
    let mut f = f.clone();
    f.grid = None;
    f.logged = None;
    let dir = tempfile::tempdir().unwrap();
    render_png(&f, &dir.path().join("f.png")).unwrap();
    let (_, _, rgb) = read_png(&dir.path().join("f.png")).unwrap();
    // The red event text is drawn.
    assert!(rgb.chunks_exact(3).any(|p| p == [200, 30, 30]));
}

#[test]
fn absurd_coordinates_are_skipped_not_drawn() {
    let rec = record(1, None, Some(5));
    let mut f = rec.frames[0].clone();
    let mut far = f.neighbours[0].clone();
    far.x = 1e12;
    far.length = 1e9;
    f.neighbours.push(far);
    let mut nan = f.neighbours[0].clone();
    nan.y = f64::NAN;
    nan.future[3].x = f64::INFINITY;
    f.neighbours.push(nan);
    f.neighbours[0].future[9].yaw = f64::NAN;
    f.ego.future[4].y = 1e15;
    f.ego.x = 1e9; // far off the road: marked at the edge, not drawn
    let t = std::time::Instant::now();
    let (_, h, rgb) = render::render_rgb(&f, &RenderOptions::default()).unwrap();
    assert!(t.elapsed().as_secs_f64() < 5.0);
    assert!(h < 700, "the view is widened by at most a few lanes: {h}");
    assert!(rgb.chunks_exact(3).any(|p| p == [200, 30, 30]), "the off-view marker is drawn");
}
