use super::*;
use std::fs::File;

use super::read::SEGMENT;
use super::row::{fast_export_row, parse_row, parse_row_checked, split_fields};
use super::swar::{
    digit_values, digits_value, swar_dec, swar_export_line, swar_long_uint, swar_skip_one,
    swar_uint,
};
use crate::{Error, units};

#[test]
fn fast_float_path_matches_the_standard_library() {
    for s in ["0", "52.884", "-3.5", "1118846985200", "0.000", "12.", ".5", "1e3", "2.5E-2"] {
        assert_eq!(parse_f64(s.as_bytes()), s.parse::<f64>().ok(), "{s}");
    }
    for s in ["", "-", "abc", "1.2.3", "1,5"] {
        assert_eq!(parse_f64(s.as_bytes()), None, "{s}");
    }
    assert!(parse_f64(b"NaN").unwrap().is_nan());
}

#[test]
fn integers_accept_integral_decimals_only() {
    assert_eq!(parse_int(b"42"), Some(42));
    assert_eq!(parse_int(b"-7"), Some(-7));
    assert_eq!(parse_int(b"5.000"), Some(5));
    assert_eq!(parse_int(b"5.5"), None);
    assert_eq!(parse_int(b""), None);
    assert_eq!(parse_int(b"x1"), None);
}

#[test]
fn the_fast_path_agrees_with_the_checked_parser() {
    let opts = ParseOptions::default();
    let ctx = FileCtx {
        path: Path::new("t.csv"),
        index: 0,
        layout: Some(Layout::Export),
        research_location: None,
        opts: &opts,
    };
    let lines = [
        "31,63,465,1118846985200,52.884,38.174,,,15.500,6.900,2,35.270,0.000,5,,,,,,,0,0,59.320,1.680,us-101",
        "7,1,10,1113433200100,-1.5,0,1,2,14,6,3,0,-11.25,1,0,0,0,0,0,0,3,4,0,0,i-80",
    ];
    for l in lines {
        let fast = fast_export_row(l.as_bytes()).expect("fast path");
        let checked = parse_row_checked(&ctx, l.as_bytes(), 0, Layout::Export).unwrap();
        assert_eq!(fast, checked, "{l}");
    }
    // Unusual but valid input leaves the fast path and is still read.
    for l in [
        "31,63,465,1118846985200, 52.884,38.174,,,15.500,6.900,2,35.270,0.000,5,,,,,,,0,0,59.320,1.680,us-101",
        "31,63,465,1118846985200,5.2884e1,38.174,,,15.500,6.900,2,35.270,0.000,5,,,,,,,0,0,59.320,1.680,US-101",
    ] {
        assert!(fast_export_row(l.as_bytes()).is_none());
        let (loc, row) = parse_row(&ctx, l.as_bytes(), 3).unwrap();
        assert_eq!(loc, Location::Us101);
        assert!((f64::from(row.x) - 52.884 * 0.3048).abs() < 1e-5);
    }
    // Bad input is never accepted by the fast path.
    for l in [
        "31,63,465,1118846985200,abc,38.174,,,15.500,6.900,2,35.270,0.000,5,,,,,,,0,0,59.320,1.680,us-101",
        "31,63,465,1118846985200,52.884,38.174,,,15.500,6.900,2,35.270,0.000,5,,,,,,0,0,59.320,1.680,us-101",
        "31,63,465,1118846985200,52.884,38.174,,,15.500,6.900,2,35.270,0.000,5,,,,,,,0,0,59.320,1.680,mars",
        "31,,465,1118846985200,52.884,38.174,,,15.500,6.900,2,35.270,0.000,5,,,,,,,0,0,59.320,1.680,us-101",
    ] {
        assert!(fast_export_row(l.as_bytes()).is_none(), "{l}");
        assert!(parse_row(&ctx, l.as_bytes(), 1).is_err(), "{l}");
    }
}

/// A small deterministic generator for the randomised comparisons.
struct XorShift(u64);
impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Field values: the shapes NGSIM uses and the edge cases around them.
fn field_cases() -> Vec<String> {
    let mut cases: Vec<String> = [
        "0",
        "7",
        "42",
        "007",
        "0000000",
        "1234567",
        "12345678",
        "123456789",
        "52.884",
        "-3.5",
        "-0.000",
        "0.000",
        "-0",
        "+5",
        "+5.5",
        "12.",
        ".5",
        "-.5",
        ".",
        "-",
        "-.",
        "",
        "1e3",
        "2.5E-2",
        "1.2.3",
        "1,5",
        " 5",
        "5 ",
        "\"5\"",
        "5\t",
        "abc",
        "NaN",
        "inf",
        "2061.841",
        "-2061.841",
        "12345.678",
        "1234567.1234567",
        "0.12345678",
        "12345678.5",
        "1.23456789",
        "9999999.9999999",
        "-9999999.9999999",
        "1118846985200",
        "111884698520012",
        "1118846985200123",
        "11188469852001234",
        "5.000",
        "5.5",
        "--5",
        "5-",
        "0x10",
        "1_000",
        "\r",
        "6451137.641",
        "0.0000001",
        "00000000.0000000",
        "\u{e9}",
        "9\u{e9}",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut rng = XorShift(0x9e37_79b9_7f4a_7c15);
    let alphabet = b"0123456789012345678901234567890123456789..--+eE ,x\r";
    for _ in 0..20_000 {
        let n = rng.below(19);
        cases.push((0..n).map(|_| alphabet[rng.below(alphabet.len())] as char).collect());
    }
    cases
}

#[test]
fn word_digit_values_match_a_digit_loop() {
    let mut rng = XorShift(12345);
    for _ in 0..10_000 {
        let digits: Vec<u8> = (0..8).map(|_| b'0' + rng.below(10) as u8).collect();
        let w = digit_values(u64::from_le_bytes(digits.clone().try_into().unwrap()));
        for n in 1..=8 {
            let expected = digits[..n].iter().fold(0u64, |v, &d| v * 10 + u64::from(d - b'0'));
            assert_eq!(digits_value(w, n), expected, "{:?} {n}", digits);
        }
    }
}

#[test]
fn word_number_parsers_agree_with_the_checked_parsers() {
    let mut accepted = 0;
    for case in field_cases() {
        // The field, its comma, then more bytes (as the rest of a line would be); a case
        // with a comma is the field before it.
        let buf = format!("{case},9,x.-,\n0000000000000000");
        let case = case.split(',').next().unwrap_or_default();
        let b = buf.as_bytes();
        let checked_f = parse_f64(case.as_bytes()).filter(|v| v.is_finite());
        if let Some((v, next)) = swar_dec(b, 0) {
            accepted += 1;
            assert_eq!(next, case.len() + 1, "`{case}`");
            let c = checked_f.unwrap_or_else(|| panic!("`{case}` accepted, checked rejects"));
            assert_eq!(v.to_bits(), c.to_bits(), "`{case}`");
        }
        let checked_i = parse_int(case.as_bytes());
        for (fast, name) in [(swar_uint(b, 0), "uint"), (swar_long_uint(b, 0), "long")] {
            if let Some((v, next)) = fast {
                assert_eq!(next, case.len() + 1, "{name} `{case}`");
                assert_eq!(Some(v as i64), checked_i, "{name} `{case}`");
            }
        }
        if let Some(p) = swar_skip_one(b, 0) {
            assert_eq!(&b[..p], format!("{case},").as_bytes(), "skip `{case}`");
        }
        // Too close to the end of the buffer to read a word: never a panic, only `None`.
        let short = format!("{case},");
        if short.len() < 8 {
            assert!(swar_dec(short.as_bytes(), 0).is_none());
            assert!(swar_uint(short.as_bytes(), 0).is_none());
        }
    }
    assert!(accepted > 1000, "the word parser should take the common shapes ({accepted})");
    // The shapes NGSIM uses all take the word path.
    for case in ["0", "1234567", "52.884", "-3.5", "2061.841", "-2061.841", "0.261", ".5", "12."] {
        let buf = format!("{case},0000000000000000");
        assert!(swar_dec(buf.as_bytes(), 0).is_some(), "{case}");
    }
    for case in ["1118846985200", "1", "123456789012345"] {
        let buf = format!("{case},0000000000000000");
        assert!(swar_long_uint(buf.as_bytes(), 0).is_some(), "{case}");
    }
}

#[test]
fn word_line_parser_agrees_with_the_checked_parser() {
    let opts = ParseOptions::default();
    let ctx = FileCtx {
        path: Path::new("t.csv"),
        index: 0,
        layout: Some(Layout::Export),
        research_location: None,
        opts: &opts,
    };
    let template = "170,1,20,1118847000100,65.822,2061.841,,,14.500,6.400,2,19.191,0.261,6,,,,,,,0,176,0.000,0.000,us-101";
    let real = "515,2330,1123,1118848075000,30.034,188.062,6451203.729,1873252.549,13,6.5,2,34.8,-7.86,2,101,210,0,0,0,0,0,2324,0,0,i-80";
    let mut lines: Vec<String> = vec![template.into(), real.into()];
    for loc in ["us-101", "i-80", "lankershim", "peachtree", "US-101", "us-101\r", "mars", ""] {
        lines.push(format!("{}{loc}", &template[..template.len() - 6]));
    }
    let mut rng = XorShift(777);
    let alphabet = b"0123456789.-,+ e\r\"x";
    for _ in 0..50_000 {
        let mut l: Vec<u8> = if rng.below(2) == 0 { template } else { real }.bytes().collect();
        for _ in 0..1 + rng.below(3) {
            let at = rng.below(l.len());
            let c = alphabet[rng.below(alphabet.len())];
            match rng.below(3) {
                0 => l[at] = c,
                1 => l.insert(at, c),
                _ => {
                    l.remove(at);
                }
            }
        }
        lines.push(String::from_utf8(l).unwrap());
    }
    let mut fast = 0;
    for line in &lines {
        let buf = format!("{line}\n1,2,3\n00000000000000000000000000000000");
        let Some((loc, row, end)) = swar_export_line(buf.as_bytes()) else {
            continue;
        };
        fast += 1;
        assert_eq!(end, line.len(), "{line:?}");
        let stripped = line.strip_suffix('\r').unwrap_or(line);
        let checked = parse_row_checked(&ctx, stripped.as_bytes(), 0, Layout::Export)
            .unwrap_or_else(|e| panic!("{line:?} accepted, checked parser says {e}"));
        assert_eq!((loc, row), checked, "{line:?}");
        // Bit for bit, signed zeros included.
        let bits = |r: &RawRow| [r.x, r.y, r.length, r.width, r.speed, r.accel].map(f32::to_bits);
        assert_eq!(bits(&row), bits(&checked.1), "{line:?}");
    }
    assert!(fast > 1000, "the word parser should take most lines ({fast})");
    // The line must end inside the buffer.
    assert!(swar_export_line(template.as_bytes()).is_none());
}

#[test]
fn line_numbers_and_reports_across_parallel_parts() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.csv");
    let mut f = std::io::BufWriter::new(File::create(&path).unwrap());
    writeln!(f, "{}", EXPORT_COLUMNS.join(",")).unwrap();
    let mut line = 1u64;
    let mut bad = Vec::new();
    for v in 1..=400u32 {
        for frame in 1..=60u32 {
            line += 1;
            let t = 1_118_847_000_000u64 + 100 * u64::from(frame);
            if (v * 60 + frame) % 997 == 0 {
                writeln!(
                    f,
                    "{v},{frame},60,{t},1.5,abc,,,14.5,6.4,2,19.1,0.2,3,,,,,,,0,0,0,0,us-101"
                )
                .unwrap();
                bad.push(line);
            } else if frame % 7 == 0 {
                // Leaves the word path (a space), still valid.
                writeln!(
                    f,
                    "{v},{frame},60,{t}, 1.5,{}.25,,,14.5,6.4,2,19.1,0.2,3,,,,,,,0,0,0,0,us-101",
                    frame * 2
                )
                .unwrap();
            } else {
                writeln!(
                    f,
                    "{v},{frame},60,{t},1.5,{}.25,,,14.5,6.4,2,19.1,0.2,3,,,,,,,0,0,0,0,us-101",
                    frame * 2
                )
                .unwrap();
            }
            if frame == 30 {
                line += 1;
                writeln!(f).unwrap(); // blank lines count as lines
            }
        }
    }
    drop(f);
    assert!(std::fs::metadata(&path).unwrap().len() > 4 * SEGMENT as u64);
    let paths = std::slice::from_ref(&path);
    // Mapped (parts of several segments each) and streamed (blocks) alike.
    for map in [true, false] {
        let err = read_rows_with(paths, &ParseOptions::default(), map).unwrap_err();
        match err {
            Error::Row { line, .. } => assert_eq!(line, bad[0], "map {map}"),
            other => panic!("{other}"),
        }
        let opts = ParseOptions { lenient: true, ..Default::default() };
        let (groups, report) = read_rows_with(paths, &opts, map).unwrap();
        assert_eq!(report.skipped.iter().map(|s| s.line).collect::<Vec<_>>(), bad);
        assert_eq!(report.rows_read, 400 * 60);
        let rows: Vec<RawRow> = groups.into_values().flat_map(Rows::into_vec).collect();
        assert_eq!(rows.len(), 400 * 60 - bad.len());
        for r in &rows {
            // Line of (vehicle, frame): header, 61 lines per vehicle (with the blank one).
            let expected = 1 + 61 * (r.vehicle - 1) + r.frame + u32::from(r.frame > 30);
            assert_eq!(r.line, expected, "map {map}: {r:?}");
            assert_eq!(r.y, units::ft_to_m(f64::from(r.frame * 2) + 0.25) as f32);
        }
    }
}

#[test]
fn mapped_chunks_index_like_one_vector() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.csv");
    let mut f = std::io::BufWriter::new(File::create(&path).unwrap());
    writeln!(f, "{}", EXPORT_COLUMNS.join(",")).unwrap();
    for v in 1..=300u32 {
        for frame in v..v + 90 {
            let t = 1_118_847_000_000u64 + 100 * u64::from(frame);
            let y = 3 * frame + v;
            writeln!(
                f,
                "{v},{frame},90,{t},1.5,{y}.5,,,14.5,6.4,2,19.1,0.2,3,,,,,,,0,0,0,0,us-101"
            )
            .unwrap();
        }
    }
    drop(f);
    let (groups, mut report) =
        read_rows(std::slice::from_ref(&path), &ParseOptions::default()).unwrap();
    let ((location, origin), rows) = groups.into_iter().next().unwrap();
    assert!(rows.chunks().count() > 1, "the file should span several parts");
    let one = crate::ngsim::Dataset::from_rows(
        location,
        origin,
        rows.clone().into_vec(),
        &mut report,
        false,
    )
    .unwrap();
    let chunked =
        crate::ngsim::Dataset::from_rows(location, origin, rows, &mut report, false).unwrap();
    assert_eq!(chunked.tracks, one.tracks);
    assert_eq!((chunked.x.clone(), chunked.y.clone()), (one.x.clone(), one.y.clone()));
    assert_eq!(chunked.track_of_row, one.track_of_row);
    assert_eq!(chunked.tracks.len(), 300);
    for frame in [1, 150, 389] {
        assert_eq!(chunked.occupants(frame), one.occupants(frame));
    }
    assert_eq!(chunked.occupants(150).len(), 90);
}

#[test]
fn splits_both_layouts() {
    let mut f: [&[u8]; 25] = [&[]; 25];
    assert_eq!(split_fields(b"a,b,,d", Layout::Export, &mut f), 4);
    assert_eq!(f[2], b"");
    assert_eq!(split_fields(b"  1   2 3\t4  ", Layout::Research, &mut f), 4);
    assert_eq!(f[3], b"4");
}

/// The first `lines` lines of the shipped excerpt (header included), decompressed.
fn excerpt_head(lines: usize) -> Vec<u8> {
    use std::io::{BufRead, BufReader};
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
    let f = BufReader::new(flate2::read::GzDecoder::new(File::open(path).unwrap()));
    let mut out = Vec::new();
    for l in f.lines().take(lines) {
        out.extend_from_slice(l.unwrap().as_bytes());
        out.push(b'\n');
    }
    out
}

/// Fuzz harness of the NGSIM parsers (crate::fuzz): mutated pieces of the real excerpt (export
/// layout) and of a synthetic research-release file go through `load`, strict and lenient.
/// Every refusal names the file; nothing panics; what strict mode accepts, lenient mode accepts
/// with the same rows.
#[test]
fn fuzz_the_ngsim_parsers() {
    use crate::synth::{Congestion, SynthConfig, SynthFormat, simulate, write};
    let dir = tempfile::tempdir().unwrap();
    let export = excerpt_head(400);
    let cfg = SynthConfig {
        congestion: Some(Congestion::Low),
        minutes: 0.05,
        seed: 3,
        ..SynthConfig::default()
    };
    let rows = simulate(&cfg).unwrap();
    let mut research = Vec::new();
    write(&rows[..rows.len().min(300)], Location::Us101, SynthFormat::Research, &mut research)
        .unwrap();
    for (name, corpus) in
        [("trajectories-export.csv", export), ("trajectories-0750am-0805am.txt", research)]
    {
        let path = dir.path().join(name);
        let paths = [path.clone()];
        let strict = ParseOptions::default();
        let lenient = ParseOptions { lenient: true, ..ParseOptions::default() };
        let shown = path.display().to_string();
        let stats = crate::fuzz::run(name, &[corpus], crate::fuzz::iterations(600), 23, |b| {
            std::fs::write(&path, b).unwrap();
            let got = crate::ngsim::load(&paths, &strict);
            let loose = crate::ngsim::load(&paths, &lenient);
            match got {
                Ok((sets, _)) => {
                    let (lsets, _) =
                        loose.map_err(|e| format!("lenient refused what strict read: {e}"))?;
                    let n: usize = sets.iter().map(|d| d.rows()).sum();
                    let ln: usize = lsets.iter().map(|d| d.rows()).sum();
                    assert_eq!(n, ln, "lenient mode must keep what strict mode keeps");
                    Ok(())
                }
                Err(e) => {
                    let msg = e.to_string();
                    assert!(
                        msg.contains(&shown) || msg.contains("no rows"),
                        "the error must name the file: {msg}"
                    );
                    Err(msg)
                }
            }
        });
        assert!(stats.refused > 0 && stats.accepted > 0, "{name}: {stats}");
    }
}

/// A damaged `Frame_ID` or `Local_Y` that would size the frame index beyond any recording is
/// refused naming the file and the lines at both extremes, instead of an allocation of tens of
/// gigabytes (found by `fuzz_the_ngsim_parsers`).
#[test]
fn a_window_spanning_more_than_a_recording_can_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let head = String::from_utf8(excerpt_head(50)).unwrap();
    let lines: Vec<String> = head.lines().map(str::to_string).collect();
    let path = dir.path().join("damaged.csv");
    // A vehicle of one row at Frame_ID 4,000,000 of the same window (its Global_Time moved
    // with it), appended as line 51; a Local_Y of 3e7 ft on line 21.
    let f: Vec<&str> = lines[20].split(',').collect();
    let frame: i64 = f[1].parse().unwrap();
    let time: i64 = f[3].parse().unwrap();
    let far_time = (time + (4_000_000 - frame) * 100).to_string();
    let mut lone = f.clone();
    lone[0] = "99999";
    lone[1] = "4000000";
    lone[3] = &far_time;
    let mut with_lone = lines.clone();
    with_lone.push(lone.join(","));
    let mut far_y = lines.clone();
    let mut g = f.clone();
    g[5] = "3e7";
    far_y[20] = g.join(",");
    let load =
        |p: &std::path::Path| crate::ngsim::load(&[p.to_path_buf()], &ParseOptions::default());
    for (l, what, line) in [(with_lone, "Frame_ID", 51), (far_y, "Local_Y", 21)] {
        std::fs::write(&path, l.join("\n") + "\n").unwrap();
        let msg = load(&path).unwrap_err().to_string();
        assert!(msg.contains(what) && msg.contains(&format!("{}:{line}", path.display())), "{msg}");
    }
    std::fs::write(&path, lines.join("\n") + "\n").unwrap();
    assert!(load(&path).is_ok());
}
