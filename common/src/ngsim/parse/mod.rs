//! Streaming parser for both NGSIM layouts, plain or gzip.
//!
//! A plain file is memory-mapped and parsed in place, a few parts per core, each part giving
//! back the pages it has read; a gzip file is decompressed on a reader thread and parsed in
//! fixed-size blocks. Either way only the selected rows are kept (as compact [`RawRow`]s in SI
//! units), so memory follows what is kept, not the file size. Numbers are parsed by a
//! word-at-a-time fast path for NGSIM's plain decimals and by the checked parser otherwise.
//!
//! Rooms of this module (the row, report and option types and [`read_rows`] are here):
//!
//! - `read`: files to rows: gzip detection, mapped or streamed parallel parts, line dispatch;
//! - `row`: one line to one row: field splitting, fast path, checked parser, number parsers;
//! - `swar`: the word-at-a-time (SWAR) export-line parser;
//! - `tests`: the unit tests.

mod read;
mod row;
mod swar;

pub use row::{parse_f64, parse_int};

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::window::{Location, WindowSpec};
use crate::Result;
use read::read_rows_with;

/// The two NGSIM file layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Layout {
    /// data.transportation.gov export: 25 comma-separated columns with a `Location` column.
    Export,
    /// Research release: 18 columns separated by runs of spaces, one window per file.
    Research,
}

/// Column names of the export layout, in order.
pub const EXPORT_COLUMNS: [&str; 25] = [
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "O_Zone",
    "D_Zone",
    "Int_ID",
    "Section_ID",
    "Direction",
    "Movement",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
    "Location",
];

/// Column names of the research layout, in order.
pub const RESEARCH_COLUMNS: [&str; 18] = [
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_Length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
];

/// How to read NGSIM files.
#[derive(Debug, Clone, Default)]
pub struct ParseOptions {
    /// Rows to keep; `None` keeps every row (of every site and window).
    pub window: Option<WindowSpec>,
    /// Site of research-release files, which carry no `Location` column. When absent it comes
    /// from `window` or the file name.
    pub location: Option<Location>,
    /// Skip malformed rows (and drop vehicles with frame gaps) instead of failing; every skip
    /// is reported in [`ParseReport`].
    pub lenient: bool,
}

/// One selected row, converted to SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawRow {
    /// `Vehicle_ID`.
    pub vehicle: u32,
    /// `Frame_ID` (restarts in each window).
    pub frame: u32,
    /// `Global_Time`, epoch milliseconds.
    pub time_ms: i64,
    /// `Local_X` in metres (lateral, from the left edge).
    pub x: f32,
    /// `Local_Y` in metres (longitudinal).
    pub y: f32,
    /// `v_length` in metres.
    pub length: f32,
    /// `v_Width` in metres.
    pub width: f32,
    /// `v_Vel` in m/s.
    pub speed: f32,
    /// `v_Acc` in m/s².
    pub accel: f32,
    /// `v_Class` (1 motorcycle, 2 car, 3 truck).
    pub class: u8,
    /// `Lane_ID` (1 is the leftmost lane).
    pub lane: u8,
    /// Index of the source file in [`ParseReport::files`].
    pub file: u16,
    /// One-based line number in that file.
    pub line: u32,
}

impl RawRow {
    /// Rows of a made-up track (a car of 4.5 × 2 m in lane 2 at `speed` m/s, window origin 0),
    /// for tests and examples: frames `first .. first + n`, positions `pos(k)` in metres.
    pub fn track(
        vehicle: u32,
        first: u32,
        n: u32,
        speed: f32,
        pos: impl Fn(u32) -> (f32, f32),
    ) -> Vec<RawRow> {
        (0..n)
            .map(|k| {
                let (x, y) = pos(k);
                RawRow {
                    vehicle,
                    frame: first + k,
                    time_ms: 100 * i64::from(first + k),
                    x,
                    y,
                    length: 4.5,
                    width: 2.0,
                    speed,
                    accel: 0.0,
                    class: 2,
                    lane: 2,
                    file: 0,
                    line: 1 + k,
                }
            })
            .collect()
    }

    /// The window origin of this row: `Global_Time − 100 ms × Frame_ID`.
    #[inline]
    pub fn origin_ms(&self) -> i64 {
        self.time_ms - 100 * i64::from(self.frame)
    }
}

/// A row skipped in lenient mode.
#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    /// File of the row.
    pub file: PathBuf,
    /// One-based line number.
    pub line: u64,
    /// Why it was skipped.
    pub reason: String,
}

/// What a parse read, kept and skipped.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ParseReport {
    /// Files read, in order.
    pub files: Vec<PathBuf>,
    /// Layout detected per file.
    pub layouts: Vec<Layout>,
    /// Bytes of input after decompression.
    pub bytes: u64,
    /// Data rows read (header and blank lines excluded).
    pub rows_read: u64,
    /// Rows not selected by the window or site (not an error).
    pub rows_outside_selection: u64,
    /// Rows skipped as malformed (lenient mode only).
    pub rows_skipped: u64,
    /// The first skipped rows with reasons (at most [`MAX_SKIP_DETAILS`]).
    pub skipped: Vec<Skipped>,
    /// Vehicles dropped whole because their track had a frame gap (lenient mode only), as
    /// (window name, vehicle id, rows).
    pub vehicles_dropped: Vec<(String, u32, u64)>,
}

/// How many skipped rows are listed individually in a report.
pub const MAX_SKIP_DETAILS: usize = 1000;

impl ParseReport {
    /// One line on what lenient mode dropped (the first skipped row and dropped vehicles
    /// named), or `None` when nothing was.
    pub fn drops(&self) -> Option<String> {
        if self.rows_skipped == 0 && self.vehicles_dropped.is_empty() {
            return None;
        }
        let mut parts = Vec::new();
        if self.rows_skipped > 0 {
            let first = self
                .skipped
                .first()
                .map(|s| format!(" (first {}:{}: {})", s.file.display(), s.line, s.reason))
                .unwrap_or_default();
            parts.push(format!("skipped {} malformed row(s){first}", self.rows_skipped));
        }
        if !self.vehicles_dropped.is_empty() {
            let rows: u64 = self.vehicles_dropped.iter().map(|v| v.2).sum();
            let named: Vec<String> = self
                .vehicles_dropped
                .iter()
                .take(5)
                .map(|(w, v, n)| format!("{w} vehicle {v} ({n} rows)"))
                .collect();
            let more = self.vehicles_dropped.len().saturating_sub(named.len());
            parts.push(format!(
                "dropped {} vehicle(s) with frame gaps, {rows} rows: {}{}",
                self.vehicles_dropped.len(),
                named.join(", "),
                if more > 0 { format!(" and {more} more") } else { String::new() }
            ));
        }
        Some(format!("lenient parse: {}", parts.join("; ")))
    }

    fn skip(&mut self, file: &Path, line: u64, reason: String) {
        self.rows_skipped += 1;
        if self.skipped.len() < MAX_SKIP_DETAILS {
            self.skipped.push(Skipped { file: file.to_path_buf(), line, reason });
        }
    }
}

/// The rows of one (site, window origin) in file order, not yet indexed.
///
/// They are kept as the parser produced them: a few large chunks (one per part of a file that
/// a thread parsed on its own), so nothing is copied into one buffer before indexing. Inside a
/// chunk a row's `line` counts from the chunk's line base; [`Rows::iter`] and
/// [`Rows::into_vec`] give the line in the file.
#[derive(Debug, Clone, Default)]
pub struct Rows {
    chunks: Vec<RowChunk>,
}

#[derive(Debug, Clone)]
struct RowChunk {
    rows: Vec<RawRow>,
    /// Lines of the file before the chunk's first line.
    line_base: u32,
}

impl Rows {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.chunks.iter().map(|c| c.rows.len()).sum()
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.chunks.iter().all(|c| c.rows.is_empty())
    }

    /// The rows in order, each with `line` the one-based line in its file.
    pub fn iter(&self) -> impl Iterator<Item = RawRow> + '_ {
        self.chunks.iter().flat_map(|c| {
            c.rows.iter().map(move |r| RawRow { line: r.line.saturating_add(c.line_base), ..*r })
        })
    }

    /// The rows in order as one vector, each with `line` the one-based line in its file.
    pub fn into_vec(self) -> Vec<RawRow> {
        if let [c] = self.chunks.as_slice()
            && c.line_base == 0
        {
            return self.chunks.into_iter().next().map(|c| c.rows).unwrap_or_default();
        }
        let mut out = crate::mem::huge_vec(self.len());
        out.extend(self.iter());
        out
    }

    /// The chunks' rows in order (`line` relative to each chunk's base).
    pub(crate) fn chunks(&self) -> impl Iterator<Item = &[RawRow]> + '_ {
        self.chunks.iter().map(|c| c.rows.as_slice())
    }

    /// The chunks' rows in order (`line` relative to each chunk's base), each chunk given up
    /// to its taker, who frees it when done with it.
    pub(crate) fn into_chunks(self) -> impl Iterator<Item = Vec<RawRow>> {
        self.chunks.into_iter().map(|c| c.rows)
    }

    /// Appends a chunk whose rows' lines count from `line_base`.
    fn push_chunk(&mut self, rows: Vec<RawRow>, line_base: u64) {
        if !rows.is_empty() {
            let line_base = u32::try_from(line_base).unwrap_or(u32::MAX);
            self.chunks.push(RowChunk { rows, line_base });
        }
    }

    /// Appends rows whose lines count from `line_base` to the last chunk (made with room for
    /// `capacity` rows if needed), numbering them from the file's start: for small pieces of a
    /// stream, which would otherwise make many small chunks.
    fn extend_last(&mut self, rows: &[RawRow], line_base: u64, capacity: usize) {
        if !matches!(self.chunks.last(), Some(c) if c.line_base == 0) {
            self.chunks.push(RowChunk {
                rows: crate::mem::huge_vec(capacity.max(rows.len())),
                line_base: 0,
            });
        }
        let Some(last) = self.chunks.last_mut() else { return };
        if line_base == 0 {
            last.rows.extend_from_slice(rows);
        } else {
            let line = |l: u32| u32::try_from(line_base + u64::from(l)).unwrap_or(u32::MAX);
            last.rows.extend(rows.iter().map(|r| RawRow { line: line(r.line), ..*r }));
        }
    }
}

impl From<Vec<RawRow>> for Rows {
    fn from(rows: Vec<RawRow>) -> Rows {
        let mut out = Rows::default();
        out.push_chunk(rows, 0);
        out
    }
}

/// Rows of each (site, window origin), not yet indexed.
pub type RowGroups = HashMap<(Location, i64), Rows>;

/// Reads `paths` and groups the selected rows by (site, window origin).
///
/// Plain files are memory-mapped and parsed in place on all cores (see [`crate::mem::Mapped`]
/// for why such a file must not be written meanwhile); gzip files and anything that cannot be
/// mapped are streamed through a reader thread in fixed-size blocks.
pub fn read_rows(paths: &[PathBuf], opts: &ParseOptions) -> Result<(RowGroups, ParseReport)> {
    read_rows_with(paths, opts, true)
}

/// The word-at-a-time export-line parser alone, over the lines of `data` in memory, for the
/// parser's micro benchmark: (lines it parsed, lines it left to the checked parser, a checksum
/// of the rows so that nothing is optimised away).
#[doc(hidden)]
pub fn fast_export_lines(data: &[u8]) -> (u64, u64, u64) {
    let (mut parsed, mut left, mut sum) = (0u64, 0u64, 0u64);
    let mut start = 0;
    while start < data.len() {
        let rest = &data[start..];
        if let Some((_, row, end)) = swar::swar_export_line(rest) {
            parsed += 1;
            sum = sum.wrapping_add(u64::from(row.frame) ^ u64::from(row.x.to_bits()));
            start += end + 1;
        } else {
            left += 1;
            start += memchr::memchr(b'\n', rest).map_or(rest.len(), |p| p + 1);
        }
    }
    (parsed, left, sum)
}

/// Per-file parsing state.
struct FileCtx<'a> {
    path: &'a Path,
    index: u16,
    layout: Option<Layout>,
    research_location: Option<Location>,
    opts: &'a ParseOptions,
}

#[cfg(test)]
mod tests;
