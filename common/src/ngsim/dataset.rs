//! The indexed form of one NGSIM window: per-vehicle tracks and per-frame occupancy.
//!
//! Rows live in structure-of-arrays form, each vehicle's rows contiguous and in frame order,
//! so a track is a slice. The frame index buckets every frame's vehicles by longitudinal
//! position (bins of [`BIN_M`]); the candidates near `y` at frame `f` are one contiguous slice,
//! found in constant time, so a neighbourhood query costs O(1) plus O(1) per candidate.

use std::collections::HashMap;
use std::path::PathBuf;

use super::parse::{ParseReport, RawRow, Rows};
use super::window::{Location, window_name};
use crate::{Error, Result};

/// Width of a longitudinal bin of the frame index, metres.
pub const BIN_M: f32 = 10.0;

/// One vehicle's recorded trajectory: rows `offset .. offset + len` of the dataset arrays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    /// NGSIM `Vehicle_ID`.
    pub vehicle: u32,
    /// Frame of the first row.
    pub first_frame: u32,
    /// Number of rows (frames), gap-free.
    pub len: u32,
    /// Index of the first row in the dataset arrays.
    pub offset: u32,
    /// Vehicle length, metres.
    pub length: f32,
    /// Vehicle width, metres.
    pub width: f32,
    /// `v_Class` (1 motorcycle, 2 car, 3 truck).
    pub class: u8,
}

impl Track {
    /// Frame after the last row.
    pub fn end_frame(&self) -> u32 {
        self.first_frame + self.len
    }

    /// Row index of `frame`, if the track covers it.
    #[inline]
    pub fn row(&self, frame: u32) -> Option<usize> {
        if frame >= self.first_frame && frame < self.first_frame + self.len {
            Some((self.offset + frame - self.first_frame) as usize)
        } else {
            None
        }
    }

    /// The rows of this track as a range into the dataset arrays.
    pub fn rows(&self) -> std::ops::Range<usize> {
        self.offset as usize..(self.offset + self.len) as usize
    }
}

/// A vehicle present in a frame, as stored in the frame index.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Occupant {
    /// Lateral position, metres.
    pub x: f32,
    /// Longitudinal position, metres.
    pub y: f32,
    /// Index into [`Dataset::tracks`].
    pub track: u32,
    /// Row index into the dataset arrays.
    pub row: u32,
}

/// One indexed 15-minute window (or part of one) of one site, in SI units.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// Window name, e.g. `us-101:0750-0805`.
    pub name: String,
    /// Site.
    pub location: Location,
    /// Window origin: epoch milliseconds of frame 0.
    pub origin_ms: i64,
    /// Files the rows came from.
    pub sources: Vec<PathBuf>,
    /// Tracks ordered by vehicle id.
    pub tracks: Vec<Track>,
    /// Lateral position per row, metres.
    pub x: Vec<f32>,
    /// Longitudinal position per row, metres.
    pub y: Vec<f32>,
    /// Recorded speed (`v_Vel`) per row, m/s.
    pub speed: Vec<f32>,
    /// Recorded acceleration (`v_Acc`) per row, m/s².
    pub accel: Vec<f32>,
    /// `Lane_ID` per row.
    pub lane: Vec<u8>,
    /// Track index per row.
    pub track_of_row: Vec<u32>,
    /// First frame with any vehicle.
    pub first_frame: u32,
    /// Number of frames from `first_frame` to the last frame with any vehicle.
    pub frame_count: u32,
    index: FrameIndex,
    by_vehicle: HashMap<u32, u32>,
}

/// Per-frame occupancy bucketed by longitudinal position.
#[derive(Debug, Clone, Default)]
struct FrameIndex {
    y_min: f32,
    bins: u32,
    /// `offsets[f * bins + b] .. offsets[f * bins + b + 1]` are the entries of frame
    /// `first_frame + f`, bin `b`.
    offsets: Vec<u32>,
    entries: Vec<Occupant>,
}

/// The frame and bin geometry of a frame index under construction.
#[derive(Clone, Copy)]
struct FrameGrid {
    first: u32,
    y_min: f32,
    bins: u32,
}

impl FrameGrid {
    /// Fills the frames `frames` (counted from `first`) of a frame index: `entries` are theirs,
    /// starting at entry `base` of the whole index, and `offsets` their `frames.len() × bins`
    /// bin offsets.
    ///
    /// A frame-major sweep over the tracks active at each frame: each frame's entries are
    /// written contiguously (sorted by bin), and each track is read sequentially, which keeps
    /// the build cache-friendly (a row-major scatter misses the cache on every row).
    #[allow(clippy::too_many_arguments)]
    fn fill(
        self,
        tracks: &[Track],
        x: &[f32],
        y: &[f32],
        frames: std::ops::Range<u32>,
        base: u32,
        entries: &mut [Occupant],
        offsets: &mut [u32],
    ) {
        let nb = self.bins as usize;
        let frame0 = self.first + frames.start;
        let mut active: Vec<u32> = (0..tracks.len() as u32)
            .filter(|&t| {
                let tr = &tracks[t as usize];
                tr.first_frame <= frame0 && tr.end_frame() > frame0
            })
            .collect();
        let mut order: Vec<u32> =
            (0..tracks.len() as u32).filter(|&t| tracks[t as usize].first_frame > frame0).collect();
        order.sort_by_key(|&t| tracks[t as usize].first_frame);
        let mut next = 0usize;
        let mut frame_entries: Vec<(u32, Occupant)> = Vec::new();
        let mut bin_counts = vec![0u32; nb];
        let mut pos = 0usize;
        for f in frames.clone() {
            let frame = self.first + f;
            while next < order.len() && tracks[order[next] as usize].first_frame == frame {
                active.push(order[next]);
                next += 1;
            }
            active.retain(|&t| tracks[t as usize].end_frame() > frame);
            frame_entries.clear();
            for &t in &active {
                let tr = &tracks[t as usize];
                let row = (tr.offset + frame - tr.first_frame) as usize;
                let (x, y) = (x[row], y[row]);
                let bin = (((y - self.y_min) / BIN_M) as u32).min(self.bins - 1);
                frame_entries.push((bin, Occupant { x, y, track: t, row: row as u32 }));
            }
            // Counting sort of this frame's entries by bin.
            let local = (f - frames.start) as usize * nb;
            bin_counts.iter_mut().for_each(|c| *c = 0);
            for e in &frame_entries {
                bin_counts[e.0 as usize] += 1;
            }
            let mut acc = pos;
            for b in 0..nb {
                offsets[local + b] = base + acc as u32;
                let c = bin_counts[b] as usize;
                bin_counts[b] = acc as u32;
                acc += c;
            }
            for e in &frame_entries {
                let slot = &mut bin_counts[e.0 as usize];
                entries[*slot as usize] = e.1;
                *slot += 1;
            }
            pos = acc;
        }
    }
}

/// Frames one window may span: NGSIM's windows hold about 9,000 (15 minutes at 10 Hz); 200,000
/// is five and a half hours. A larger span is a damaged `Frame_ID`, refused before the frame
/// index is sized by it.
pub const MAX_FRAME_SPAN: u32 = 200_000;
/// Metres the longitudinal positions of one window may span: 100 km (NGSIM's sections are
/// 500–640 m; tests and converted recordings drive longer tracks).
pub const MAX_Y_SPAN_M: f32 = 100_000.0;
/// Cells (frames × position bins) the frame index of one window may have: 20 M (80 MB of
/// offsets); a 15-minute NGSIM window needs about 0.6 M.
pub const MAX_INDEX_CELLS: u64 = 20_000_000;

/// Refuses a window whose frames or positions span more than a recording can (the frame
/// index's size follows from them), naming the two rows at the extremes by file and line.
fn check_extent(name: &str, rows: &Rows, report: &ParseReport) -> Result<()> {
    let mut it = rows.iter();
    let Some(first) = it.next() else { return Ok(()) };
    let (mut f_lo, mut f_hi, mut y_lo, mut y_hi) = (first, first, first, first);
    for r in it {
        if r.frame < f_lo.frame {
            f_lo = r;
        }
        if r.frame > f_hi.frame {
            f_hi = r;
        }
        if r.y < y_lo.y {
            y_lo = r;
        }
        if r.y > y_hi.y {
            y_hi = r;
        }
    }
    let at = |r: &RawRow| {
        let file = report.files.get(r.file as usize).map(|p| p.display().to_string());
        format!("{}:{}", file.unwrap_or_else(|| "row".into()), r.line)
    };
    let frames = f_hi.frame - f_lo.frame;
    if frames > MAX_FRAME_SPAN {
        return Err(Error::invalid(
            "data",
            format!(
                "window {name}: {} has Frame_ID {} and {} has Frame_ID {}: {frames} frames apart, \
                 more than a window may span ({MAX_FRAME_SPAN})",
                at(&f_lo),
                f_lo.frame,
                at(&f_hi),
                f_hi.frame
            ),
        ));
    }
    let span = y_hi.y - y_lo.y;
    if !(span.is_finite() && span <= MAX_Y_SPAN_M) {
        return Err(Error::invalid(
            "data",
            format!(
                "window {name}: {} has Local_Y {:.1} m and {} has {:.1} m: {span:.0} m apart, \
                 more than a section may span ({MAX_Y_SPAN_M} m)",
                at(&y_lo),
                y_lo.y,
                at(&y_hi),
                y_hi.y
            ),
        ));
    }
    let cells = (u64::from(frames) + 1) * ((span / BIN_M).floor() as u64 + 1);
    if cells > MAX_INDEX_CELLS {
        return Err(Error::invalid(
            "data",
            format!(
                "window {name}: {} frames over {span:.0} m would need a frame index of {cells} \
                 cells, more than {MAX_INDEX_CELLS} (rows {} to {})",
                frames + 1,
                at(&f_lo),
                at(&f_hi)
            ),
        ));
    }
    Ok(())
}

impl Dataset {
    /// Validates and indexes the rows of one window. `report` receives lenient-mode drops;
    /// in strict mode a duplicate (vehicle, frame) or a frame gap is an error naming both lines.
    ///
    /// Rows sorted by vehicle, then frame, with gap-free tracks (NGSIM's own order) are indexed
    /// straight from the parser's chunks; anything else is sorted and checked first.
    pub fn from_rows(
        location: Location,
        origin_ms: i64,
        rows: impl Into<Rows>,
        report: &mut ParseReport,
        lenient: bool,
    ) -> Result<Dataset> {
        let rows = rows.into();
        let name = window_name(location, origin_ms);
        if rows.len() > u32::MAX as usize {
            return Err(Error::invalid("rows", "more than 2^32 rows in one window"));
        }
        check_extent(&name, &rows, report)?;
        if let Some(tracks) = Self::tracks(&rows, true) {
            return Ok(Self::build(name, location, origin_ms, report, rows, tracks));
        }
        let kept = Rows::from(Self::validate(&name, rows.into_vec(), report, lenient)?);
        // Validated rows are sorted and gap-free, so the tracks follow without checks.
        let tracks = Self::tracks(&kept, false).unwrap_or_default();
        Ok(Self::build(name, location, origin_ms, report, kept, tracks))
    }

    /// The tracks of rows sorted by vehicle and frame. With `check`, `None` as soon as the rows
    /// are out of order, repeat a frame or skip one.
    fn tracks(rows: &Rows, check: bool) -> Option<Vec<Track>> {
        let mut tracks: Vec<Track> = Vec::new();
        let mut offset = 0u32;
        for chunk in rows.chunks() {
            for r in chunk {
                match tracks.last_mut() {
                    Some(t) if t.vehicle == r.vehicle => {
                        if check && r.frame != t.end_frame() {
                            return None;
                        }
                        t.len += 1;
                    }
                    last => {
                        if check && last.is_some_and(|t| t.vehicle > r.vehicle) {
                            return None;
                        }
                        tracks.push(Track {
                            vehicle: r.vehicle,
                            first_frame: r.frame,
                            len: 1,
                            offset,
                            length: r.length,
                            width: r.width,
                            class: r.class,
                        });
                    }
                }
                offset += 1;
            }
        }
        Some(tracks)
    }

    /// Sorts `rows` by vehicle and frame and checks each track: a duplicate frame or a gap is
    /// an error, or in lenient mode a skipped row or a dropped vehicle (both reported).
    fn validate(
        name: &str,
        mut rows: Vec<RawRow>,
        report: &mut ParseReport,
        lenient: bool,
    ) -> Result<Vec<RawRow>> {
        let key = |r: &RawRow| (u64::from(r.vehicle) << 32) | u64::from(r.frame);
        if !rows.windows(2).all(|w| key(&w[0]) <= key(&w[1])) {
            rows.sort_by_key(key);
        }
        let file_of =
            |r: &RawRow| report.files.get(usize::from(r.file)).cloned().unwrap_or_default();

        // Duplicates and gaps, per vehicle.
        let mut keep = vec![true; rows.len()];
        let mut i = 0;
        let mut dropped: Vec<(u32, u64)> = Vec::new();
        let mut skipped: Vec<(PathBuf, u64, String)> = Vec::new();
        while i < rows.len() {
            let v = rows[i].vehicle;
            let mut j = i;
            let mut gap = false;
            while j + 1 < rows.len() && rows[j + 1].vehicle == v {
                let (a, b) = (&rows[j], &rows[j + 1]);
                if b.frame == a.frame {
                    let message =
                        format!("duplicate frame {} (lines {} and {})", a.frame, a.line, b.line);
                    if !lenient {
                        return Err(Error::Track { file: file_of(b), vehicle: v, message });
                    }
                    keep[j + 1] = false;
                    skipped.push((
                        file_of(b),
                        u64::from(b.line),
                        format!("vehicle {v}: {message}"),
                    ));
                    // Compare the next row with the kept one.
                    rows.swap(j, j + 1);
                    keep.swap(j, j + 1);
                } else if b.frame != a.frame + 1 && keep[j] {
                    let message = format!(
                        "frame gap: frame {} (line {}) is followed by frame {} (line {})",
                        a.frame, a.line, b.frame, b.line
                    );
                    if !lenient {
                        return Err(Error::Track { file: file_of(b), vehicle: v, message });
                    }
                    gap = true;
                }
                j += 1;
            }
            if gap {
                let n = (i..=j).filter(|&k| keep[k]).count() as u64;
                for k in keep.iter_mut().take(j + 1).skip(i) {
                    *k = false;
                }
                dropped.push((v, n));
            }
            i = j + 1;
        }
        for (file, line, reason) in skipped {
            report.rows_skipped += 1;
            if report.skipped.len() < super::parse::MAX_SKIP_DETAILS {
                report.skipped.push(super::parse::Skipped { file, line, reason });
            }
        }
        for (v, n) in dropped {
            report.vehicles_dropped.push((name.to_string(), v, n));
        }

        Ok(if keep.iter().all(|&k| k) {
            rows
        } else {
            rows.into_iter().zip(keep).filter_map(|(r, k)| k.then_some(r)).collect()
        })
    }

    /// Indexes validated rows with their `tracks`: the per-row columns, and the frame index
    /// beside them.
    ///
    /// The rows are consumed a chunk at a time, each chunk freed as soon as its columns are
    /// written, and the frame index is built after the last: the columns and the index then
    /// take most of their pages from the rows just freed, which the kernel hands out again at
    /// once, instead of pages never touched before (on a virtual machine whose host reclaims
    /// free memory, a fresh page costs ten times more than a recycled one; see
    /// docs/performance.md, "Parser").
    fn build(
        name: String,
        location: Location,
        origin_ms: i64,
        report: &ParseReport,
        rows: Rows,
        tracks: Vec<Track>,
    ) -> Dataset {
        let n = rows.len();
        let (mut x, mut y) = (crate::mem::huge_vec(n), crate::mem::huge_vec(n));
        let (mut speed, mut accel) = (crate::mem::huge_vec(n), crate::mem::huge_vec(n));
        let mut lane = crate::mem::huge_vec(n);
        for chunk in rows.into_chunks() {
            // Two halves of about equal work: the positions, and the other columns.
            rayon::join(
                || {
                    x.extend(chunk.iter().map(|r| r.x));
                    y.extend(chunk.iter().map(|r| r.y));
                },
                || {
                    speed.extend(chunk.iter().map(|r| r.speed));
                    accel.extend(chunk.iter().map(|r| r.accel));
                    lane.extend(chunk.iter().map(|r| r.lane));
                },
            );
            drop(chunk);
        }
        let ((first_frame, frame_count, index), track_of_row) = rayon::join(
            || Self::frame_index(&tracks, &x, &y),
            || {
                let mut track_of_row = crate::mem::huge_vec(n);
                for (ti, t) in tracks.iter().enumerate() {
                    track_of_row.extend(std::iter::repeat_n(ti as u32, t.len as usize));
                }
                track_of_row
            },
        );
        let by_vehicle = tracks.iter().enumerate().map(|(i, t)| (t.vehicle, i as u32)).collect();
        Dataset {
            name,
            location,
            origin_ms,
            sources: report.files.clone(),
            tracks,
            x,
            y,
            speed,
            accel,
            lane,
            track_of_row,
            first_frame,
            frame_count,
            index,
            by_vehicle,
        }
    }

    /// The frame index of `tracks` over positions `x`, `y`: (first frame, frame count, index).
    ///
    /// Each frame's entry count is known from the tracks alone, so the frames are cut into a
    /// few ranges of about equal entries, built in parallel, each into its own part of the
    /// arrays.
    fn frame_index(tracks: &[Track], x: &[f32], y: &[f32]) -> (u32, u32, FrameIndex) {
        use rayon::prelude::*;

        if tracks.is_empty() {
            return (0, 0, FrameIndex::default());
        }
        let first = tracks.iter().map(|t| t.first_frame).min().unwrap_or(0);
        let end = tracks.iter().map(|t| t.end_frame()).max().unwrap_or(0);
        let frame_count = end - first;
        let fc = frame_count as usize;
        let (mut y_min, mut y_max) = (f32::INFINITY, f32::NEG_INFINITY);
        for &v in y {
            y_min = y_min.min(v);
            y_max = y_max.max(v);
        }
        let bins = (((y_max - y_min) / BIN_M).floor() as u32 + 1).max(1);
        let nb = bins as usize;
        // Vehicles present per frame (tracks are gap-free), then where each frame's entries
        // start.
        let mut starts = vec![0u32; fc + 1];
        let mut ends = vec![0u32; fc + 1];
        for t in tracks {
            starts[(t.first_frame - first) as usize] += 1;
            ends[(t.end_frame() - first) as usize] += 1;
        }
        let mut frame_start = Vec::with_capacity(fc + 1);
        let (mut present, mut at) = (0u32, 0u32);
        for f in 0..=fc {
            frame_start.push(at);
            present = present + starts[f] - ends[f];
            at += present;
        }
        let total = frame_start[fc] as usize;

        // Frame ranges of about equal entries, and their disjoint parts of the arrays.
        let parts = (rayon::current_num_threads() * 2).clamp(1, fc.max(1));
        let mut cuts = vec![0usize];
        for i in 1..parts {
            let target = (total * i / parts) as u32;
            let f = frame_start.partition_point(|&s| s < target).min(fc);
            if f > *cuts.last().unwrap_or(&0) {
                cuts.push(f);
            }
        }
        cuts.push(fc);
        cuts.dedup();
        let mut entries: Vec<Occupant> = crate::mem::huge_vec(total);
        entries.resize(total, Occupant { x: 0.0, y: 0.0, track: 0, row: 0 });
        let mut offsets = vec![0u32; fc * nb + 1];
        offsets[fc * nb] = total as u32;
        let mut jobs = Vec::with_capacity(cuts.len());
        let (mut rest_e, mut rest_o) = (&mut entries[..], &mut offsets[..fc * nb]);
        for w in cuts.windows(2) {
            let (f0, f1) = (w[0], w[1]);
            let n = (frame_start[f1] - frame_start[f0]) as usize;
            let (e, re) = std::mem::take(&mut rest_e).split_at_mut(n);
            let (o, ro) = std::mem::take(&mut rest_o).split_at_mut((f1 - f0) * nb);
            (rest_e, rest_o) = (re, ro);
            jobs.push((f0, f1, e, o));
        }
        let grid = FrameGrid { first, y_min, bins };
        jobs.into_par_iter().for_each(|(f0, f1, e, o)| {
            grid.fill(tracks, x, y, f0 as u32..f1 as u32, frame_start[f0], e, o);
        });
        (first, frame_count, FrameIndex { y_min, bins, offsets, entries })
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.x.len()
    }

    /// Index into [`Dataset::tracks`] of a vehicle id.
    pub fn track_index(&self, vehicle: u32) -> Option<usize> {
        self.by_vehicle.get(&vehicle).map(|&i| i as usize)
    }

    /// Every vehicle present at `frame`.
    pub fn occupants(&self, frame: u32) -> &[Occupant] {
        let ix = &self.index;
        if frame < self.first_frame || frame >= self.first_frame + self.frame_count {
            return &[];
        }
        let f = (frame - self.first_frame) as usize * ix.bins as usize;
        &ix.entries[ix.offsets[f] as usize..ix.offsets[f + ix.bins as usize] as usize]
    }

    /// Candidates near longitudinal position `y` at `frame`: every vehicle with
    /// `|y_v − y| ≤ reach` is in the returned slice (others within one bin may be too).
    #[inline]
    pub fn near(&self, frame: u32, y: f32, reach: f32) -> &[Occupant] {
        let ix = &self.index;
        if frame < self.first_frame || frame >= self.first_frame + self.frame_count {
            return &[];
        }
        let lo = ((y - reach - ix.y_min) / BIN_M).floor();
        let hi = ((y + reach - ix.y_min) / BIN_M).floor();
        if hi < 0.0 || lo >= ix.bins as f32 || !lo.is_finite() || !hi.is_finite() {
            return &[];
        }
        let lo = lo.max(0.0) as usize;
        let hi = (hi as usize).min(ix.bins as usize - 1);
        let f = (frame - self.first_frame) as usize * ix.bins as usize;
        &ix.entries[ix.offsets[f + lo] as usize..ix.offsets[f + hi + 1] as usize]
    }

    /// A 64-bit fingerprint of the window's content (tracks and positions), for cache keys.
    pub fn fingerprint(&self) -> u64 {
        let mut h = xxhash_rust::xxh3::Xxh3::new();
        h.update(self.name.as_bytes());
        let mut buf = Vec::with_capacity(1 << 16);
        for t in &self.tracks {
            buf.extend_from_slice(&t.vehicle.to_le_bytes());
            buf.extend_from_slice(&t.first_frame.to_le_bytes());
            buf.extend_from_slice(&t.len.to_le_bytes());
        }
        h.update(&buf);
        for col in [&self.x, &self.y] {
            for chunk in col.chunks(8192) {
                buf.clear();
                for v in chunk {
                    buf.extend_from_slice(&v.to_le_bytes());
                }
                h.update(&buf);
            }
        }
        h.digest()
    }
}
