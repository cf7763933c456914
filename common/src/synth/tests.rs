use super::output::{push_fixed3, push_i64};
use super::*;
use crate::ngsim::{EXPORT_COLUMNS, Location, nominal_start_ms};
use crate::ngsim::{ParseOptions, load, window_name};

fn cfg(congestion: Congestion, minutes: f64, seed: u64) -> SynthConfig {
    SynthConfig { congestion: Some(congestion), minutes, seed, ..SynthConfig::default() }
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
        let Some(p) = k.checked_sub(1).map(|p| &rows[p]).filter(|p| p.vehicle == r.vehicle) else {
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
        (with(|p| p.bottleneck_wave_amp = 0.95), "synth.bottleneck_wave_amp"),
        (with(|p| p.bottleneck_wave_period_s = 0.0), "synth.bottleneck_wave_period_s"),
        (with(|p| p.speed_error_mps = -0.1), "synth.speed_error_mps"),
        (with(|p| p.speed_error_tau_s = 0.0), "synth.speed_error_tau_s"),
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
    assert_eq!(String::from_utf8(b).unwrap(), "35.270 0.000 -1.500 2100.000 0.000 1118846985200");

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
    let c: SynthConfig = serde_json::from_str(r#"{"congestion": "low", "minutes": 2}"#).unwrap();
    assert_eq!(
        (c.location, c.congestion, c.minutes, c.seed),
        (Location::Us101, Some(Congestion::Low), 2.0, 1)
    );
    assert_eq!(c.traffic(), "low");
    assert_eq!(c.window_start(), 470);
    assert_eq!(c.resolved_params(), TrafficParams::for_congestion(Congestion::Low));
    assert_eq!(c.frames(), 1200);
    assert!(serde_json::from_str::<SynthConfig>(r#"{"minute": 2}"#).is_err());
    let i80 = SynthConfig { location: Location::I80, ..SynthConfig::default() };
    assert_eq!(i80.window_start(), 960);
    // Without a level, the paper's windows get their calibrated traffic, others medium.
    assert_eq!(i80.traffic(), "calibrated");
    assert_eq!(Some(i80.resolved_params()), TrafficParams::for_window(Location::I80, 960));
    let other = SynthConfig { window_start_minutes: Some(600), ..SynthConfig::default() };
    assert_eq!(other.traffic(), "medium");
    assert_eq!(other.resolved_params(), TrafficParams::for_congestion(Congestion::Medium));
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
            (rows.iter().map(|r| (f64::from(r.v_acc) * M_PER_FT).powi(2)).sum::<f64>() / n).sqrt();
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

#[test]
fn the_fit_moves_a_wrong_start_towards_the_papers_window() {
    use super::calibrate::fit;
    // Free flow at 25 m/s, against the paper's 8.9 m/s US-101 08:05 window.
    let wrong = TrafficParams {
        desired_speed_mps: 25.0,
        bottleneck_speed_mps: None,
        inflow_veh_per_h_per_lane: 500.0,
        ..TrafficParams::for_congestion(Congestion::Low)
    };
    let cfg = SynthConfig {
        window_start_minutes: Some(485),
        minutes: 1.0,
        seed: 3,
        params: Some(wrong),
        ..SynthConfig::default()
    };
    let mut first = None;
    let (p, l) = fit(&cfg, 16, 1, |_, l| {
        first.get_or_insert(l);
    })
    .unwrap();
    let first = first.unwrap();
    assert!(l < 0.5 * first, "loss {first:.1} → {l:.1}");
    assert!(p.desired_speed_mps < 25.0 || p.bottleneck_speed_mps.is_some_and(|v| v < 20.0));
    p.validate().unwrap();
}

#[test]
fn refining_moves_a_wrong_start_towards_the_papers_window() {
    use super::calibrate::refine;
    // The paper's US-101 08:05 window (8.9 m/s) from free flow at 16 m/s.
    let wrong = TrafficParams {
        desired_speed_mps: 16.0,
        bottleneck_speed_mps: None,
        ..TrafficParams::for_congestion(Congestion::Low)
    };
    let cfg = SynthConfig {
        window_start_minutes: Some(485),
        minutes: 1.0,
        seed: 3,
        params: Some(wrong.clone()),
        ..SynthConfig::default()
    };
    let mut moves = Vec::new();
    let (p, l) = refine(&cfg, 1, |knob, v, l| moves.push((knob.to_string(), v, l))).unwrap();
    assert!(!moves.is_empty(), "no move lowered the loss");
    // Each move lowers the loss, and the last is the result.
    assert!(moves.windows(2).all(|w| w[1].2 < w[0].2), "{moves:?}");
    assert_eq!(moves.last().unwrap().2, l);
    assert_ne!(p, wrong);
    p.validate().unwrap();
}

/// The paper's six windows: (site, start in minutes after local midnight).
const PAPER_WINDOWS: [(Location, u32); 6] = [
    (Location::Us101, 470),
    (Location::Us101, 485),
    (Location::Us101, 500),
    (Location::I80, 960),
    (Location::I80, 1020),
    (Location::I80, 1035),
];

#[test]
fn the_bottleneck_oscillation_widens_the_speed_distribution() {
    use crate::ngsim::stats::summarize;
    let speeds = |amp: f64| {
        let mut p = TrafficParams::for_congestion(Congestion::Medium);
        p.bottleneck_wave_amp = amp;
        p.bottleneck_wave_period_s = 120.0;
        let c = SynthConfig { params: Some(p), minutes: 4.0, seed: 5, ..SynthConfig::default() };
        let ds = calibrate::rows_to_dataset(&c, &simulate(&c).unwrap()).unwrap();
        summarize(&ds).velocity
    };
    let (steady, waves) = (speeds(0.0), speeds(0.6));
    let iqr = |d: &crate::ngsim::stats::Distribution| d.p75 - d.p25;
    // Measured: 3.2 → 4.3 m/s on this seed.
    assert!(
        iqr(&waves) > 1.2 * iqr(&steady),
        "interquartile range {:.2} m/s with waves, {:.2} without",
        iqr(&waves),
        iqr(&steady)
    );
    assert!(waves.p25 < steady.p25, "{waves:?} against {steady:?}");
}

#[test]
fn the_speed_recording_error_is_in_the_recorded_speed_alone() {
    let rows = |sigma: f64| {
        let mut p = TrafficParams::for_congestion(Congestion::Medium);
        p.speed_error_mps = sigma;
        p.speed_error_tau_s = 1.0;
        simulate(&SynthConfig { params: Some(p), minutes: 2.0, seed: 3, ..SynthConfig::default() })
            .unwrap()
    };
    let (exact, noisy) = (rows(0.0), rows(0.65));
    // The simulation is untouched: the same vehicles at the same places, draw for draw.
    assert_eq!(exact.len(), noisy.len());
    for (a, b) in exact.iter().zip(&noisy) {
        assert_eq!(
            (a.vehicle, a.frame, a.local_x, a.local_y),
            (b.vehicle, b.frame, b.local_x, b.local_y)
        );
        assert!(b.v_vel >= 0.0, "{b:?}");
    }
    // The recorded speed departs from its own 1 s mean as NGSIM's does: the real excerpt's
    // 0.27 m/s, against a few hundredths for exact speeds.
    let roughness = |rows: &[SynthRow]| {
        let mut sq = Vec::new();
        for track in rows.chunk_by(|a, b| a.vehicle == b.vehicle) {
            let v: Vec<f64> = track.iter().map(|r| f64::from(r.v_vel) * 0.3048).collect();
            for w in v.windows(11) {
                let mean = w.iter().sum::<f64>() / 11.0;
                sq.push((w[5] - mean).powi(2));
            }
        }
        (sq.iter().sum::<f64>() / sq.len() as f64).sqrt()
    };
    let (r0, r1) = (roughness(&exact), roughness(&noisy));
    assert!(r0 < 0.1, "exact speeds: {r0:.3} m/s");
    assert!((0.2..0.35).contains(&r1), "recorded with error: {r1:.3} m/s");
}

#[test]
fn every_paper_window_has_valid_calibrated_traffic() {
    for (location, start) in PAPER_WINDOWS {
        let p = TrafficParams::for_window(location, start)
            .unwrap_or_else(|| panic!("{location} {start}: no calibrated traffic"));
        p.validate().unwrap_or_else(|e| panic!("{location} {start}: {e}"));
    }
    assert!(TrafficParams::for_window(Location::Us101, 600).is_none());
}

#[test]
fn calibrated_windows_are_closer_to_the_papers_tables_than_the_congestion_levels() {
    use super::calibrate::{WindowStats, checks, dataset, loss};
    // The levels the study used before the calibration, per window.
    let levels = [
        Congestion::Low,
        Congestion::Medium,
        Congestion::High,
        Congestion::Low,
        Congestion::Medium,
        Congestion::High,
    ];
    // Seeds the fit never saw; three minutes per window.
    let seeds = [31, 32];
    let (mut within, mut within_levels, mut total) = (0, 0, 0);
    for ((location, start), level) in PAPER_WINDOWS.into_iter().zip(levels) {
        let (mut l_cal, mut l_level) = (0.0, 0.0);
        for seed in seeds {
            let cfg = SynthConfig {
                location,
                minutes: 3.0,
                seed,
                window_start_minutes: Some(start),
                ..SynthConfig::default()
            };
            assert_eq!(cfg.traffic(), "calibrated");
            let cal = checks(&WindowStats::measure(&dataset(&cfg).unwrap()));
            let old = SynthConfig { congestion: Some(level), ..cfg };
            let lev = checks(&WindowStats::measure(&dataset(&old).unwrap()));
            l_cal += loss(&cal);
            l_level += loss(&lev);
            within += cal.iter().filter(|c| c.pass).count();
            within_levels += lev.iter().filter(|c| c.pass).count();
            total += cal.len();
        }
        assert!(
            l_cal < 0.6 * l_level,
            "{location} {start}: calibrated loss {l_cal:.1} against {l_level:.1} for {level}"
        );
    }
    // 2 × 58 checks. Measured when the calibration was refined with the oscillating
    // bottleneck: 78 of 116 within tolerance (before it 66–70; the congestion levels 28); a
    // fit that regresses by a few checks fails.
    assert!(within >= 72, "{within} of {total} checks within tolerance (levels: {within_levels})");
    assert!(within_levels < within / 2, "levels {within_levels}, calibrated {within}");
}
