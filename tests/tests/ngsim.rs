//! NGSIM parsing on real and deliberately broken files: layouts, gzip, windows, errors.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use pmp_common::ngsim::{self, Location, ParseOptions, WindowSpec};

use crate::cli::excerpt;

/// The excerpt's text, decompressed.
fn excerpt_text() -> String {
    let mut s = String::new();
    flate2_read(&excerpt()).read_to_string(&mut s).expect("read excerpt");
    s
}

fn flate2_read(p: &Path) -> impl Read {
    pmp_tests::gunzip(std::fs::File::open(p).expect("open excerpt"))
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::File::create(&p).and_then(|mut f| f.write_all(text.as_bytes())).expect("write");
    p
}

/// The excerpt's header and its first `n` data lines.
fn head(n: usize) -> Vec<String> {
    excerpt_text().lines().take(n + 1).map(str::to_string).collect()
}

fn strict() -> ParseOptions {
    ParseOptions::default()
}

fn err_of(path: &Path, opts: &ParseOptions) -> String {
    match ngsim::load(&[path.to_path_buf()], opts) {
        Ok(_) => panic!("{} parsed, expected an error", path.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn plain_and_gzip_parse_to_the_same_rows() {
    let dir = tempfile::tempdir().unwrap();
    let plain = write(dir.path(), "plain.csv", &excerpt_text());
    let (a, _) = ngsim::load_one(&[plain], &strict()).unwrap();
    let (b, rep) = ngsim::load_one(&[excerpt()], &strict()).unwrap();
    assert_eq!(rep.rows_read, 155_604);
    assert_eq!(a.rows(), b.rows());
    assert_eq!(a.x, b.x);
    assert_eq!(a.y, b.y);
    assert_eq!(a.tracks, b.tracks);
    // Feet → metres once: the first row is Local_X 52.884 ft, Local_Y 38.174 ft.
    let t = &b.tracks[b.track_index(31).unwrap()];
    let r = t.rows().start;
    assert!((f64::from(b.x[r]) - 52.884 * 0.3048).abs() < 1e-5);
    assert!((f64::from(b.y[r]) - 38.174 * 0.3048).abs() < 1e-5);
    assert!((f64::from(b.speed[r]) - 35.270 * 0.3048).abs() < 1e-5);
}

#[test]
fn research_layout_parses_like_the_export() {
    let dir = tempfile::tempdir().unwrap();
    // Research layout: export's first 13 columns, then Lane_ID Preceding Following
    // Space_Headway Time_Headway, separated by runs of spaces, no header.
    let mut txt = String::new();
    for line in excerpt_text().lines().skip(1).take(5000) {
        let f: Vec<&str> = line.split(',').collect();
        let cols: Vec<&str> =
            f[..13].iter().chain(&[f[13], f[20], f[21], f[22], f[23]]).copied().collect();
        let cols: Vec<&str> =
            cols.into_iter().map(|c| if c.is_empty() { "0" } else { c }).collect();
        txt.push_str(&cols.join("   "));
        txt.push('\n');
    }
    let p = write(dir.path(), "trajectories-0750am-0805am.txt", &txt);
    let (r, _) = ngsim::load_one(&[p.clone()], &strict()).unwrap();
    assert_eq!(r.location, Location::Us101, "site from the research file name");
    assert_eq!(r.name, "us-101:0750-0805");
    let mut csv = head(0).join("\n");
    for line in excerpt_text().lines().skip(1).take(5000) {
        csv.push('\n');
        csv.push_str(line);
    }
    let e = write(dir.path(), "e.csv", &csv);
    let (x, _) = ngsim::load_one(&[e], &strict()).unwrap();
    assert_eq!(r.x, x.x);
    assert_eq!(r.y, x.y);
    assert_eq!(r.tracks, x.tracks);
    // Without a site in the name or the options it is an error, not a guess.
    let anon = write(dir.path(), "anon.txt", &txt);
    let msg = err_of(&anon, &strict());
    assert!(msg.contains("anon.txt:1") && msg.contains("--window"), "{msg}");
    let opts = ParseOptions { location: Some(Location::I80), ..strict() };
    assert_eq!(ngsim::load_one(&[anon], &opts).unwrap().0.location, Location::I80);
}

/// The excerpt's first rows with line `k` (1-based data line) replaced.
fn broken(dir: &Path, k: usize, f: impl Fn(&mut Vec<String>)) -> PathBuf {
    let mut lines = head(200);
    let mut fields: Vec<String> = lines[k].split(',').map(str::to_string).collect();
    f(&mut fields);
    lines[k] = fields.join(",");
    write(dir, &format!("broken{k}.csv"), &(lines.join("\n") + "\n"))
}

#[test]
fn malformed_rows_are_errors_naming_file_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let p = broken(dir.path(), 7, |f| f[4] = "abc".into());
    let msg = err_of(&p, &strict());
    assert!(
        msg.contains("broken7.csv:8") && msg.contains("Local_X") && msg.contains("abc"),
        "{msg}"
    );

    let p = broken(dir.path(), 9, |f| f[11] = "NaN".into());
    let msg = err_of(&p, &strict());
    assert!(msg.contains(":10") && msg.contains("v_Vel") && msg.contains("finite"), "{msg}");

    let p = broken(dir.path(), 11, |f| {
        f.pop();
    });
    let msg = err_of(&p, &strict());
    assert!(msg.contains(":12") && msg.contains("24 columns, expected 25"), "{msg}");

    let p = broken(dir.path(), 12, |f| f[24] = "mars".into());
    let msg = err_of(&p, &strict());
    assert!(msg.contains(":13") && msg.contains("Location") && msg.contains("mars"), "{msg}");

    let p = broken(dir.path(), 13, |f| f[0] = String::new());
    let msg = err_of(&p, &strict());
    assert!(msg.contains(":14") && msg.contains("Vehicle_ID") && msg.contains("empty"), "{msg}");

    let p = write(dir.path(), "hdr.csv", "Vehicle,Frame\n1,2\n");
    let msg = err_of(&p, &strict());
    assert!(msg.contains("hdr.csv:1") && msg.contains("header"), "{msg}");
}

/// Index in `lines` (0 is the header, so it is also the data line number) of a vehicle's frame.
fn find(lines: &[String], vehicle: u32, frame: u32) -> usize {
    let prefix = format!("{vehicle},{frame},");
    lines.iter().position(|l| l.starts_with(&prefix)).expect("row in the excerpt head")
}

#[test]
fn frame_gaps_and_duplicates_are_errors_naming_the_lines() {
    let dir = tempfile::tempdir().unwrap();
    let mut lines = head(400);
    let gap = find(&lines, 31, 90);
    lines.remove(gap);
    let (before, after) = (find(&lines, 31, 89) + 1, find(&lines, 31, 91) + 1);
    let p = write(dir.path(), "gap.csv", &(lines.join("\n") + "\n"));
    let msg = err_of(&p, &strict());
    let want =
        format!("frame gap: frame 89 (line {before}) is followed by frame 91 (line {after})");
    assert!(msg.contains("gap.csv") && msg.contains("vehicle 31") && msg.contains(&want), "{msg}");

    let mut lines = head(400);
    let original = find(&lines, 31, 92);
    let dup = lines[original].clone();
    lines.push(dup);
    let p = write(dir.path(), "dup.csv", &(lines.join("\n") + "\n"));
    let msg = err_of(&p, &strict());
    let want = format!("duplicate frame 92 (lines {} and {})", original + 1, lines.len());
    assert!(msg.contains("vehicle 31") && msg.contains(&want), "{msg}");
}

#[test]
fn lenient_mode_skips_and_reports_every_bad_row() {
    let dir = tempfile::tempdir().unwrap();
    let mut lines = head(3000);
    lines[5] = lines[5].replacen(',', ",x", 1);
    lines[6] = "1,2,3".into();
    // Vehicle 31 loses frame 200 (a gap): it is dropped whole.
    let victim = 31;
    let gap = find(&lines, victim, 200);
    lines.remove(gap);
    let p = write(dir.path(), "bad.csv", &(lines.join("\n") + "\n"));
    let opts = ParseOptions { lenient: true, ..strict() };
    let (sets, report) = ngsim::load(&[p], &opts).unwrap();
    assert_eq!(report.rows_skipped, 2);
    assert_eq!(report.skipped.iter().map(|s| s.line).collect::<Vec<_>>(), vec![6, 7]);
    assert!(report.skipped[1].reason.contains("3 columns"));
    assert_eq!(report.vehicles_dropped.len(), 1);
    assert_eq!(report.vehicles_dropped[0].1, victim);
    let kept: usize = sets.iter().map(|d| d.rows()).sum();
    let dropped_rows = report.vehicles_dropped[0].2 as usize;
    assert_eq!(kept + dropped_rows + 2, 3000 - 1, "every row is kept, skipped or dropped");
    assert!(sets[0].track_index(victim).is_none());
}

#[test]
fn windows_select_by_name_or_range_and_split_by_origin() {
    let dir = tempfile::tempdir().unwrap();
    let text = excerpt_text();
    // A second window: the same rows moved 15 minutes later (the next window's origin).
    let mut two = text.clone();
    for line in text.lines().skip(1).take(20_000) {
        let mut f: Vec<String> = line.split(',').map(str::to_string).collect();
        let t: i64 = f[3].parse().unwrap();
        f[3] = (t + 15 * 60 * 1000).to_string();
        two.push_str(&f.join(","));
        two.push('\n');
    }
    let p = write(dir.path(), "two.csv", &two);
    let (sets, _) = ngsim::load(&[p.clone()], &strict()).unwrap();
    let names: Vec<&str> = sets.iter().map(|d| d.name.as_str()).collect();
    assert_eq!(names, ["us-101:0750-0805", "us-101:0805-0820"]);
    let opts = |w: &str| ParseOptions { window: Some(WindowSpec::parse(w).unwrap()), ..strict() };
    let (second, rep) = ngsim::load_one(&[p.clone()], &opts("us-101:0805-0820")).unwrap();
    assert_eq!(second.rows(), 20_000);
    assert_eq!(rep.rows_outside_selection, 155_604);
    assert!(
        ngsim::load_one(&[p.clone()], &strict()).unwrap_err().to_string().contains("2 windows")
    );
    assert!(ngsim::load_one(&[p.clone()], &opts("i-80")).is_err());
    // A clock range: 07:55 to 08:00 local time.
    let (part, _) = ngsim::load_one(&[excerpt()], &opts("us-101:0755-0800")).unwrap();
    let first_ms = part.origin_ms + 100 * i64::from(part.first_frame);
    assert!(part.rows() > 1000 && part.rows() < 155_604);
    assert!(first_ms >= Location::Us101.local_midnight_ms() + (7 * 60 + 55) * 60_000);
}

#[test]
fn frame_index_finds_every_neighbour() {
    let (ds, _) = ngsim::load_one(&[excerpt()], &strict()).unwrap();
    let mut checked = 0;
    for (i, t) in ds.tracks.iter().enumerate().step_by(7) {
        for row in t.rows().step_by(97) {
            let frame = t.first_frame + (row - t.rows().start) as u32;
            let (y, reach) = (ds.y[row], 30.0f32);
            let mut fast: Vec<u32> = ds
                .near(frame, y, reach)
                .iter()
                .filter(|o| (o.y - y).abs() <= reach)
                .map(|o| o.track)
                .collect();
            let mut slow: Vec<u32> = (0..ds.tracks.len() as u32)
                .filter(|&k| {
                    ds.tracks[k as usize].row(frame).is_some_and(|r| (ds.y[r] - y).abs() <= reach)
                })
                .collect();
            fast.sort_unstable();
            slow.sort_unstable();
            assert_eq!(fast, slow, "track {i} frame {frame}");
            assert!(fast.contains(&(i as u32)));
            checked += 1;
        }
    }
    assert!(checked > 50);
    assert_eq!(ds.occupants(ds.first_frame + ds.frame_count + 5).len(), 0);
}
