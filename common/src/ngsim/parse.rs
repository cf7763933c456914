//! Streaming parser for both NGSIM layouts, plain or gzip.
//!
//! A plain file is memory-mapped and parsed in place, a few parts per core, each part giving
//! back the pages it has read; a gzip file is decompressed on a reader thread and parsed in
//! fixed-size blocks. Either way only the selected rows are kept (as compact [`RawRow`]s in SI
//! units), so memory follows what is kept, not the file size. Numbers are parsed by a
//! word-at-a-time fast path for NGSIM's plain decimals and by the checked parser otherwise.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::window::{Location, WindowSpec};
use crate::{Error, Result, units};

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

fn read_rows_with(
    paths: &[PathBuf],
    opts: &ParseOptions,
    map: bool,
) -> Result<(RowGroups, ParseReport)> {
    let mut groups = RowGroups::new();
    let mut report = ParseReport::default();
    if paths.len() > usize::from(u16::MAX) {
        return Err(Error::invalid("files", format!("at most {} files per parse", u16::MAX)));
    }
    for (index, path) in paths.iter().enumerate() {
        read_file(path, index as u16, opts, map, &mut groups, &mut report)?;
    }
    Ok((groups, report))
}

/// A reader of `file`'s content (decompressed if it is gzip), and whether it is gzip. The
/// magic bytes read to tell are put back in front, so pipes work too.
fn open(path: &Path, mut file: File) -> Result<(Box<dyn Read + Send>, bool)> {
    let mut magic = [0u8; 2];
    let n = read_full(&mut file, &mut magic).map_err(|e| Error::io(path, e))?;
    let reader = std::io::Cursor::new(magic[..n].to_vec()).chain(file);
    if n == 2 && magic == [0x1f, 0x8b] {
        Ok((
            Box::new(flate2::read::MultiGzDecoder::new(std::io::BufReader::with_capacity(
                1 << 20,
                reader,
            ))),
            true,
        ))
    } else {
        Ok((Box::new(reader), false))
    }
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

/// Per-file parsing state.
struct FileCtx<'a> {
    path: &'a Path,
    index: u16,
    layout: Option<Layout>,
    research_location: Option<Location>,
    opts: &'a ParseOptions,
}

/// Rows and skips of one part of a file, parsed on one thread.
///
/// Line numbers in a part (rows' `line` and `skipped`) count from the part's start; the
/// merge adds the number of lines before the part.
struct Part {
    groups: Vec<((Location, i64), Vec<RawRow>)>,
    last: usize,
    /// Room reserved for a new group's rows.
    capacity: usize,
    rows_read: u64,
    outside: u64,
    skipped: Vec<(u64, String)>,
    /// Lines in the part so far (a last line without a newline included).
    lines: u64,
}

impl Part {
    /// An empty part whose groups start with room for `capacity` rows: an estimate from the
    /// part's size, so that a big group grows without reallocation. Reserved but unused room
    /// is never touched, so it costs address space, not memory.
    fn with_capacity(capacity: usize) -> Part {
        Part {
            groups: Vec::new(),
            last: 0,
            capacity,
            rows_read: 0,
            outside: 0,
            skipped: Vec::new(),
            lines: 0,
        }
    }

    /// Keeps a parsed row if the window selects it.
    #[inline]
    fn select(&mut self, ctx: &FileCtx<'_>, location: Location, row: RawRow) {
        let keep = match &ctx.opts.window {
            Some(w) => w.selects(location, row.time_ms, row.origin_ms()),
            None => true,
        };
        if keep {
            self.push((location, row.origin_ms()), row);
        } else {
            self.outside += 1;
        }
    }

    /// Appends a row to its (site, origin) group; consecutive rows almost always share one.
    #[inline]
    fn push(&mut self, key: (Location, i64), row: RawRow) {
        if let Some(g) = self.groups.get_mut(self.last)
            && g.0 == key
        {
            g.1.push(row);
            return;
        }
        match self.groups.iter().position(|g| g.0 == key) {
            Some(i) => self.last = i,
            None => {
                self.groups.push((key, crate::mem::huge_vec(self.capacity)));
                self.last = self.groups.len() - 1;
            }
        }
        self.groups[self.last].1.push(row);
    }

    /// Moves this part's counts and skips into `report` and its rows into `groups`. `base` is
    /// the number of lines of the file before the part. A part of a mapped file becomes a
    /// chunk of its own; a streamed part (`stream_capacity` is the room a new chunk reserves)
    /// is appended to the group's last chunk, renumbered from the file's start.
    fn merge_into(
        self,
        file: &Path,
        base: u64,
        groups: &mut RowGroups,
        report: &mut ParseReport,
        stream_capacity: Option<usize>,
    ) {
        report.rows_read += self.rows_read;
        report.rows_outside_selection += self.outside;
        for (line, reason) in self.skipped {
            report.skip(file, base + line, reason);
        }
        for (key, rows) in self.groups {
            let g = groups.entry(key).or_default();
            match stream_capacity {
                Some(capacity) => g.extend_last(&rows, base, capacity),
                None => g.push_chunk(rows, base),
            }
        }
    }
}

/// Size of one read of a streamed file; each block is split at line ends and parsed on all
/// cores.
const BLOCK: usize = 4 << 20;
/// Smallest part a block or a mapped file is split into.
const MIN_PART: usize = 256 << 10;
/// A thread parsing a part of a mapped file releases the pages behind it after each segment
/// of about this size, so resident memory follows the segments in flight, not the file
/// (unit tests use small segments, so that their files span several).
const SEGMENT: usize = if cfg!(test) { 300 << 10 } else { 16 << 20 };
/// Bytes per export row, about: the estimate behind the room a part reserves for its rows.
const ROW_BYTES: usize = 100;

/// Reads `reader` on its own thread in blocks of whole lines (the last block may lack a final
/// newline), so that reading and decompression overlap with parsing. At most two blocks wait
/// in the channel, which bounds memory.
fn spawn_block_reader(
    mut reader: Box<dyn Read + Send>,
) -> (std::sync::mpsc::Receiver<std::io::Result<Vec<u8>>>, std::sync::mpsc::Sender<Vec<u8>>) {
    let (tx, rx) = std::sync::mpsc::sync_channel(2);
    // Parsed blocks come back for reuse, which spares the kernel zeroing fresh pages.
    let (give_back, returned) = std::sync::mpsc::channel::<Vec<u8>>();
    std::thread::spawn(move || {
        let mut carry: Vec<u8> = Vec::new();
        loop {
            let mut buf = returned.try_recv().unwrap_or_default();
            buf.clear();
            buf.reserve(BLOCK + carry.len());
            buf.extend_from_slice(&carry);
            let start = buf.len();
            // read_to_end into reserved capacity: no zero-filling of the block.
            let n = match (&mut reader).take(BLOCK as u64).read_to_end(&mut buf) {
                Ok(n) => n,
                Err(e) => {
                    let _ = tx.send(Err(e));
                    return;
                }
            };
            debug_assert_eq!(buf.len(), start + n);
            let eof = n < BLOCK;
            if eof {
                if !buf.is_empty() {
                    let _ = tx.send(Ok(buf));
                }
                return;
            }
            let cut = match memchr::memrchr(b'\n', &buf) {
                Some(p) => p + 1,
                None => buf.len(), // one over-long line: the parser reports it
            };
            carry.clear();
            carry.extend_from_slice(&buf[cut..]);
            buf.truncate(cut);
            if tx.send(Ok(buf)).is_err() {
                return; // the parser stopped (an error); nothing more to read
            }
        }
    });
    (rx, give_back)
}

/// Reads one file into `groups`: mapped and parsed in place when `map` allows and the file is
/// a plain regular file, streamed otherwise.
fn read_file(
    path: &Path,
    index: u16,
    opts: &ParseOptions,
    map: bool,
    groups: &mut RowGroups,
    report: &mut ParseReport,
) -> Result<()> {
    report.files.push(path.to_path_buf());
    let research_location = opts
        .location
        .or(opts.window.as_ref().map(|w| w.location))
        .or_else(|| path.file_name().and_then(|n| n.to_str()).and_then(Location::from_file_name));
    let mut ctx = FileCtx { path, index, layout: None, research_location, opts };
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let mapped = if map { crate::mem::Mapped::of(&file) } else { None };
    match mapped {
        Some(m) if !m.bytes().starts_with(&[0x1f, 0x8b]) => {
            read_mapped(&mut ctx, &m, groups, report)?
        }
        _ => read_stream(&mut ctx, file, groups, report)?,
    }
    report.layouts.push(ctx.layout.unwrap_or(Layout::Export));
    Ok(())
}

/// Handles lines one at a time until the layout is known (a header, or the first data line);
/// returns where the rest of `data` starts. `line_no` counts the lines handled.
fn detect_layout(
    ctx: &mut FileCtx<'_>,
    data: &[u8],
    line_no: &mut u64,
    groups: &mut RowGroups,
    report: &mut ParseReport,
) -> Result<usize> {
    let mut start = 0usize;
    while ctx.layout.is_none() && start < data.len() {
        let end = memchr::memchr(b'\n', &data[start..]).map_or(data.len(), |p| start + p);
        *line_no += 1;
        let mut part = Part::with_capacity(1 << 10);
        handle_line(ctx, &data[start..end], *line_no, &mut part)?;
        part.merge_into(ctx.path, 0, groups, report, Some(1 << 10));
        start = (end + 1).min(data.len());
    }
    Ok(start)
}

/// Parses a mapped file: the data after the header is split at line ends into a few parts per
/// core, each parsed on its own into chunks of its own, so rows are written once and the
/// file is never copied.
fn read_mapped(
    ctx: &mut FileCtx<'_>,
    map: &crate::mem::Mapped,
    groups: &mut RowGroups,
    report: &mut ParseReport,
) -> Result<()> {
    use rayon::prelude::*;

    let data = map.bytes();
    report.bytes += data.len() as u64;
    let mut line_no = 0u64;
    let start = detect_layout(ctx, data, &mut line_no, groups, report)?;
    let parts = split_at_lines(&data[start..], rayon::current_num_threads() * 2);
    let ctx_ref = &*ctx;
    let results: Vec<std::result::Result<Part, (u64, String)>> = parts
        .par_iter()
        .map(|range| {
            let range = start + range.start..start + range.end;
            let mut part = Part::with_capacity(range.len() / ROW_BYTES + 1024);
            for seg in split_at_lines(&data[range.clone()], range.len().div_ceil(SEGMENT)) {
                let seg = range.start + seg.start..range.start + seg.end;
                parse_lines(ctx_ref, &data[seg.clone()], &mut part)?;
                map.release(seg);
            }
            Ok(part)
        })
        .collect();
    merge_parts(ctx.path, results, &mut line_no, groups, report, None)
}

/// Streams a file (gzip, or one that cannot be mapped) in blocks; each block is split at line
/// ends and parsed on all cores while the reader thread fetches the next.
fn read_stream(
    ctx: &mut FileCtx<'_>,
    file: File,
    groups: &mut RowGroups,
    report: &mut ParseReport,
) -> Result<()> {
    use rayon::prelude::*;

    let path = ctx.path;
    // About 100 bytes per export row; gzip shrinks NGSIM about 5 times.
    let len = file.metadata().map(|m| m.len()).unwrap_or(0) as usize;
    let (reader, gzip) = open(path, file)?;
    let (blocks, give_back) = spawn_block_reader(reader);
    let expected_rows = if gzip { len * 5 / ROW_BYTES } else { len / ROW_BYTES };
    let mut line_no: u64 = 0;
    for block in blocks {
        let block = block.map_err(|e| Error::io(path, e))?;
        report.bytes += block.len() as u64;
        let start = detect_layout(ctx, &block, &mut line_no, groups, report)?;
        let rest = &block[start..];
        if rest.is_empty() {
            continue;
        }
        if rest.len() >= BLOCK && memchr::memchr(b'\n', rest).is_none() {
            return Err(Error::Row {
                file: path.to_path_buf(),
                line: line_no + 1,
                message: format!("line longer than {BLOCK} bytes"),
            });
        }
        let parts = split_at_lines(rest, rayon::current_num_threads() * 2);
        let ctx_ref = &*ctx;
        let results: Vec<std::result::Result<Part, (u64, String)>> = parts
            .par_iter()
            .map(|range| {
                let mut part = Part::with_capacity(1 << 14);
                parse_lines(ctx_ref, &rest[range.clone()], &mut part)?;
                Ok(part)
            })
            .collect();
        merge_parts(path, results, &mut line_no, groups, report, Some(expected_rows))?;
        let _ = give_back.send(block);
    }
    Ok(())
}

/// Merges parsed parts in file order (`line_no` counts the lines before each), or returns the
/// first part's error with its line in the file.
fn merge_parts(
    path: &Path,
    results: Vec<std::result::Result<Part, (u64, String)>>,
    line_no: &mut u64,
    groups: &mut RowGroups,
    report: &mut ParseReport,
    stream_capacity: Option<usize>,
) -> Result<()> {
    for r in results {
        match r {
            Ok(part) => {
                let lines = part.lines;
                part.merge_into(path, *line_no, groups, report, stream_capacity);
                *line_no += lines;
            }
            Err((line, message)) => {
                return Err(Error::Row {
                    file: path.to_path_buf(),
                    line: *line_no + line,
                    message,
                });
            }
        }
    }
    Ok(())
}

/// Splits `block` into about `n` ranges, each ending at a line end (the last at the block
/// end), none shorter than [`MIN_PART`] unless the block is.
fn split_at_lines(block: &[u8], n: usize) -> Vec<std::ops::Range<usize>> {
    let n = n.clamp(1, (block.len() / MIN_PART).max(1));
    let mut parts = Vec::with_capacity(n);
    let mut start = 0;
    for i in 1..n {
        let target = (block.len() * i / n).max(start);
        match memchr::memchr(b'\n', &block[target..]) {
            Some(p) => {
                let end = target + p + 1;
                parts.push(start..end);
                start = end;
            }
            None => break,
        }
    }
    parts.push(start..block.len());
    parts
}

/// Parses the lines of `data` into `out`, numbering them on from `out.lines`; an error is
/// (line, message).
fn parse_lines(
    ctx: &FileCtx<'_>,
    data: &[u8],
    out: &mut Part,
) -> std::result::Result<(), (u64, String)> {
    let mut start = 0;
    let swar = ctx.layout == Some(Layout::Export);
    while start < data.len() {
        out.lines += 1;
        let line_no = out.lines;
        let rest = &data[start..];
        if swar && let Some((location, mut row, end)) = swar_export_line(rest) {
            row.file = ctx.index;
            row.line = u32::try_from(line_no).unwrap_or(u32::MAX);
            out.rows_read += 1;
            out.select(ctx, location, row);
            start += end + 1;
            continue;
        }
        let end = memchr::memchr(b'\n', rest).unwrap_or(rest.len());
        data_line(ctx, &rest[..end], line_no, out).map_err(|e| match e {
            Error::Row { line, message, .. } => (line, message),
            other => (line_no, other.to_string()),
        })?;
        start += end + 1;
    }
    Ok(())
}

/// Handles a line while the layout is still unknown: a header, or the first data line.
fn handle_line(ctx: &mut FileCtx<'_>, line: &[u8], line_no: u64, part: &mut Part) -> Result<()> {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    if line.iter().all(|b| b.is_ascii_whitespace()) {
        return Ok(());
    }
    let first = line.iter().find(|b| !b.is_ascii_whitespace()).copied().unwrap_or(b'0');
    if first.is_ascii_alphabetic() {
        return check_header(ctx, line, line_no);
    }
    ctx.layout =
        Some(if memchr::memchr(b',', line).is_some() { Layout::Export } else { Layout::Research });
    if ctx.layout == Some(Layout::Research) && ctx.research_location.is_none() {
        return Err(Error::Row {
            file: ctx.path.to_path_buf(),
            line: line_no,
            message: "research-layout file without a Location column: name its site with \
                      --window (e.g. us-101:0750-0805) or --location"
                .into(),
        });
    }
    data_line(ctx, line, line_no, part)
}

/// Parses one data line into `part` (or records it as skipped in lenient mode).
#[inline]
fn data_line(ctx: &FileCtx<'_>, line: &[u8], line_no: u64, part: &mut Part) -> Result<()> {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    if line.is_empty() || line.iter().all(|b| b.is_ascii_whitespace()) {
        return Ok(());
    }
    part.rows_read += 1;
    match parse_row(ctx, line, line_no) {
        Ok((location, row)) => {
            part.select(ctx, location, row);
            Ok(())
        }
        Err(message) if ctx.opts.lenient => {
            part.skipped.push((line_no, message));
            Ok(())
        }
        Err(message) => Err(Error::Row { file: ctx.path.to_path_buf(), line: line_no, message }),
    }
}

fn check_header(ctx: &mut FileCtx<'_>, line: &[u8], line_no: u64) -> Result<()> {
    let text = String::from_utf8_lossy(line);
    let names: Vec<&str> = text.split(',').map(str::trim).collect();
    let matches = names.len() == EXPORT_COLUMNS.len()
        && names.iter().zip(EXPORT_COLUMNS).all(|(a, b)| a.eq_ignore_ascii_case(b));
    if !matches {
        return Err(Error::Row {
            file: ctx.path.to_path_buf(),
            line: line_no,
            message: format!(
                "header is not the NGSIM export layout ({} columns `{}`…); expected {} columns \
                 starting `Vehicle_ID,Frame_ID,Total_Frames,Global_Time`",
                names.len(),
                names.iter().take(4).copied().collect::<Vec<_>>().join(","),
                EXPORT_COLUMNS.len()
            ),
        });
    }
    ctx.layout = Some(Layout::Export);
    Ok(())
}

/// Splits a line into fields, filling `out`; returns the number of fields (which may exceed
/// `out.len()`, in which case the extra fields are only counted).
#[inline]
fn split_fields<'l>(line: &'l [u8], layout: Layout, out: &mut [&'l [u8]; 25]) -> usize {
    let mut n = 0;
    match layout {
        Layout::Export => {
            // A plain byte loop: lines are short, so memchr's set-up costs more than it saves.
            let mut start = 0;
            for (pos, &b) in line.iter().enumerate() {
                if b == b',' {
                    if n < out.len() {
                        out[n] = &line[start..pos];
                    }
                    n += 1;
                    start = pos + 1;
                }
            }
            if n < out.len() {
                out[n] = &line[start..];
            }
            n + 1
        }
        Layout::Research => {
            let mut i = 0;
            let len = line.len();
            loop {
                while i < len && (line[i] == b' ' || line[i] == b'\t') {
                    i += 1;
                }
                if i >= len {
                    break;
                }
                let s = i;
                while i < len && line[i] != b' ' && line[i] != b'\t' {
                    i += 1;
                }
                if n < out.len() {
                    out[n] = &line[s..i];
                }
                n += 1;
            }
            n
        }
    }
}

/// Column positions of the fields a row needs, per layout.
struct Columns {
    vehicle: usize,
    frame: usize,
    time: usize,
    x: usize,
    y: usize,
    length: usize,
    width: usize,
    class: usize,
    speed: usize,
    accel: usize,
    lane: usize,
}

const COLUMNS: Columns = Columns {
    vehicle: 0,
    frame: 1,
    time: 3,
    x: 4,
    y: 5,
    length: 8,
    width: 9,
    class: 10,
    speed: 11,
    accel: 12,
    lane: 13,
};

fn parse_row(
    ctx: &FileCtx<'_>,
    line: &[u8],
    line_no: u64,
) -> std::result::Result<(Location, RawRow), String> {
    let layout = ctx.layout.unwrap_or(Layout::Export);
    if layout == Layout::Export
        && let Some((location, mut row)) = fast_export_row(line)
    {
        row.file = ctx.index;
        row.line = u32::try_from(line_no).unwrap_or(u32::MAX);
        return Ok((location, row));
    }
    parse_row_checked(ctx, line, line_no, layout)
}

/// A cursor over the fields of an export line for the fast path.
struct Cursor<'l> {
    s: &'l [u8],
    i: usize,
}

impl<'l> Cursor<'l> {
    /// Accumulates a run of digits from the cursor into `m`; returns how many there were.
    #[inline(always)]
    fn digits(&mut self, m: &mut u64) -> usize {
        let rest = &self.s[self.i.min(self.s.len())..];
        let mut n = 0;
        for &b in rest {
            let d = b.wrapping_sub(b'0');
            if d > 9 {
                break;
            }
            *m = m.wrapping_mul(10).wrapping_add(u64::from(d));
            n += 1;
        }
        self.i += n;
        n
    }

    /// Consumes `byte` if it is next.
    #[inline(always)]
    fn eat(&mut self, byte: u8) -> bool {
        if self.s.get(self.i) == Some(&byte) {
            self.i += 1;
            true
        } else {
            false
        }
    }

    /// A field of plain digits followed by a comma.
    #[inline(always)]
    fn uint(&mut self) -> Option<u64> {
        let mut v = 0;
        let n = self.digits(&mut v);
        (n > 0 && n <= 18 && self.eat(b',')).then_some(v)
    }

    /// A field `-?digits(.digits)?` of at most 15 digits followed by a comma; exact (one
    /// correctly rounded division of two exact values).
    #[inline(always)]
    fn dec(&mut self) -> Option<f64> {
        let neg = self.eat(b'-');
        let mut m = 0;
        let mut digits = self.digits(&mut m);
        let mut frac = 0;
        if self.eat(b'.') {
            frac = self.digits(&mut m);
            digits += frac;
        }
        if digits == 0 || digits > 15 || !self.eat(b',') {
            return None;
        }
        let v = m as f64 / POW10[frac];
        Some(if neg { -v } else { v })
    }

    /// Skips a field (any content) and its comma.
    #[inline(always)]
    fn skip(&mut self) -> Option<()> {
        let p = memchr::memchr(b',', self.s.get(self.i..)?)?;
        self.i += p + 1;
        Some(())
    }
}

/// The export layout's common case in one pass: plain numbers, 25 columns, a known site.
/// Anything unusual returns `None`, and the checked parser then reads the line (and names
/// the field if it is bad), so this path never changes what is accepted.
#[inline]
fn fast_export_row(line: &[u8]) -> Option<(Location, RawRow)> {
    // Counted 32 bytes at a time with byte-wide sums, which the compiler vectorises.
    let mut chunks = line.chunks_exact(32);
    let mut commas = 0usize;
    for c in &mut chunks {
        commas += usize::from(c.iter().map(|&b| u8::from(b == b',')).sum::<u8>());
    }
    commas += chunks.remainder().iter().filter(|&&b| b == b',').count();
    if commas != EXPORT_COLUMNS.len() - 1 {
        return None;
    }
    let mut c = Cursor { s: line, i: 0 };
    let vehicle = u32::try_from(c.uint()?).ok()?;
    let frame = c.uint()?;
    if frame > u64::from(u32::MAX / 2) {
        return None;
    }
    c.skip()?; // Total_Frames
    let time_ms = i64::try_from(c.uint()?).ok()?;
    let x = c.dec()?;
    let y = c.dec()?;
    c.skip()?; // Global_X
    c.skip()?; // Global_Y
    let length = c.dec()?;
    let width = c.dec()?;
    let class = u8::try_from(c.uint()?).ok()?;
    let speed = c.dec()?;
    let accel = c.dec()?;
    let lane = u8::try_from(c.uint()?).ok()?;
    let last = memchr::memrchr(b',', line)?;
    let location = Location::from_bytes(&line[last + 1..])?;
    let m = |v: f64| units::ft_to_m(v) as f32;
    Some((
        location,
        RawRow {
            vehicle,
            frame: frame as u32,
            time_ms,
            x: m(x),
            y: m(y),
            length: m(length),
            width: m(width),
            speed: m(speed),
            accel: m(accel),
            class,
            lane,
            file: 0,
            line: 0,
        },
    ))
}

// ---- Word-at-a-time (SWAR) export-line parser ----------------------------------------------
//
// NGSIM's export rows are short fields of plain digits: integers of at most 8 digits (16 for
// `Global_Time`) and decimals `-?d*.d*` with a few digits each side. [`swar_export_line`]
// reads each field as one or two little-endian 8-byte words: a field's digit count is the
// position of its first non-digit byte, its value comes from three multiplications, and the
// delimiter after it is a byte of the same word. It finds the end of the line itself, so a
// line is read once. Anything it does not expect returns `None` and the line goes through
// the checked parser, so it never changes what is accepted or the value produced.

const ONES: u64 = 0x0101_0101_0101_0101;
const LOW7: u64 = 0x7f7f_7f7f_7f7f_7f7f;
const HIGH: u64 = 0x8080_8080_8080_8080;

/// Powers of ten as integers, for joining the two halves of a decimal.
const POW10_U64: [u64; 9] =
    [1, 10, 100, 1_000, 10_000, 100_000, 1_000_000, 10_000_000, 100_000_000];

/// The 8 bytes at `p` as a little-endian word (the first byte lowest).
#[inline(always)]
fn load8(s: &[u8], p: usize) -> Option<u64> {
    let bytes: [u8; 8] = s.get(p..p.checked_add(8)?)?.try_into().ok()?;
    Some(u64::from_le_bytes(bytes))
}

/// `w` with ASCII digits turned into their values 0..=9 (other bytes become 10 or more).
#[inline(always)]
fn digit_values(w: u64) -> u64 {
    w ^ (ONES * u64::from(b'0'))
}

/// The high bit of bytes of `d` (from [`digit_values`]) that are not digits. Exact up to and
/// including the first non-digit byte, and the second one too when the first is a `.`: a
/// carry can only come out of a non-digit byte other than `.`, and only goes upwards.
#[inline(always)]
fn non_digits(d: u64) -> u64 {
    (d.wrapping_add(ONES * 0x76) | d) & HIGH
}

/// The high bit of every byte of `w` equal to `byte` (exact).
#[inline(always)]
fn bytes_equal(w: u64, byte: u8) -> u64 {
    let x = w ^ (ONES * u64::from(byte));
    !(((x & LOW7) + LOW7) | x) & HIGH
}

/// Number of leading digits of `d` (from [`digit_values`]; 8 when all are digits).
#[inline(always)]
fn leading_digits(d: u64) -> usize {
    (non_digits(d).trailing_zeros() / 8) as usize
}

/// Value of the first `n` bytes of `d`, which are digit values (0..=9); `n` in `1..=8`.
#[inline(always)]
fn digits_value(d: u64, n: usize) -> u64 {
    debug_assert!((1..=8).contains(&n));
    // Right-align the digits in the word (leading zero digits below; the other bytes shift
    // out), then combine pairs, quads and halves: 8 digits in three multiplications.
    let v = d << (8 * (8 - n));
    let v = (v.wrapping_mul(10 << 8 | 1) >> 8) & 0x00ff_00ff_00ff_00ff;
    let v = (v.wrapping_mul(100 << 16 | 1) >> 16) & 0x0000_ffff_0000_ffff;
    v.wrapping_mul(10_000 << 32 | 1) >> 32
}

/// Byte `n` (`0..8`) of `d` (from [`digit_values`]) as the original ASCII byte.
#[inline(always)]
fn byte_of(d: u64, n: usize) -> u8 {
    (d >> (8 * n)) as u8 ^ b'0'
}

/// An 8-byte word at `p` as digit values (see [`digit_values`]).
#[inline(always)]
fn load_digits(s: &[u8], p: usize) -> Option<u64> {
    load8(s, p).map(digit_values)
}

/// An unsigned integer field of 1 to 7 digits at `p`, followed by a comma: (value, start of
/// the next field).
#[inline(always)]
fn swar_uint(s: &[u8], p: usize) -> Option<(u64, usize)> {
    let w = load_digits(s, p)?;
    let n = leading_digits(w);
    if n == 0 || n == 8 || byte_of(w, n) != b',' {
        return None;
    }
    Some((digits_value(w, n), p + n + 1))
}

/// An unsigned integer field of 1 to 15 digits at `p` (`Global_Time`), followed by a comma.
#[inline(always)]
fn swar_long_uint(s: &[u8], p: usize) -> Option<(u64, usize)> {
    let w = load_digits(s, p)?;
    let n = leading_digits(w);
    if n < 8 {
        if n == 0 || byte_of(w, n) != b',' {
            return None;
        }
        return Some((digits_value(w, n), p + n + 1));
    }
    let w2 = load_digits(s, p + 8)?;
    let n2 = leading_digits(w2);
    if n2 == 8 || byte_of(w2, n2) != b',' {
        return None;
    }
    let high = digits_value(w, 8);
    let v = if n2 == 0 { high } else { high * POW10_U64[n2] + digits_value(w2, n2) };
    Some((v, p + 8 + n2 + 1))
}

/// A decimal field `-?d{0,7}(.d{0,7})?` with at least one digit at `p`, followed by a comma:
/// the value exactly as [`parse_f64`] computes it, and the start of the next field.
#[inline(always)]
fn swar_dec(s: &[u8], p: usize) -> Option<(f64, usize)> {
    let mut p = p;
    let mut w = load_digits(s, p)?;
    let neg = byte_of(w, 0) == b'-';
    if neg {
        p += 1;
        w = load_digits(s, p)?;
    }
    let nd = non_digits(w);
    let a = (nd.trailing_zeros() / 8) as usize;
    if a == 8 {
        return None;
    }
    let (m, frac, next) = match byte_of(w, a) {
        b',' if a > 0 => (digits_value(w, a), 0, p + a + 1),
        b'.' => {
            let rest = nd & (nd - 1);
            if rest != 0 {
                // The whole field is in this word: drop the point and convert once.
                let e = (rest.trailing_zeros() / 8) as usize;
                let n = e - 1;
                if byte_of(w, e) != b',' || n == 0 {
                    return None;
                }
                let low = w & ((1u64 << (8 * a)) - 1);
                let joined = low | ((w >> (8 * (a + 1))) << (8 * a));
                (digits_value(joined, n), e - a - 1, p + e + 1)
            } else {
                let q = p + a + 1;
                let w2 = load_digits(s, q)?;
                let f = leading_digits(w2);
                if f == 8 || byte_of(w2, f) != b',' {
                    return None;
                }
                let int = if a == 0 { 0 } else { digits_value(w, a) };
                let m = if f == 0 { int } else { int * POW10_U64[f] + digits_value(w2, f) };
                if a + f == 0 {
                    return None;
                }
                (m, f, q + f + 1)
            }
        }
        _ => return None,
    };
    // `m` < 2^53: the signed conversion is the same and cheaper.
    let v = m as i64 as f64 / POW10[frac];
    Some((if neg { -v } else { v }, next))
}

/// Skips `k ≥ 1` fields starting at `p` (any content but a line end): the start of the field
/// after them.
#[inline(always)]
fn swar_skip(s: &[u8], mut p: usize, mut k: u32) -> Option<usize> {
    loop {
        let w = load8(s, p)?;
        let nl = bytes_equal(w, b'\n');
        // Commas before the first line end of this word.
        let mut commas = bytes_equal(w, b',') & (nl & nl.wrapping_neg()).wrapping_sub(1);
        while commas != 0 {
            k -= 1;
            if k == 0 {
                return Some(p + (commas.trailing_zeros() / 8) as usize + 1);
            }
            commas &= commas - 1;
        }
        if nl != 0 {
            return None;
        }
        p += 8;
    }
}

/// Skips one field of digits (the common case) or anything else but a line end.
#[inline(always)]
fn swar_skip_one(s: &[u8], p: usize) -> Option<usize> {
    let w = load_digits(s, p)?;
    let n = leading_digits(w);
    if n < 8 && byte_of(w, n) == b',' {
        return Some(p + n + 1);
    }
    swar_skip(s, p, 1)
}

/// The last `k` fields from `p` to the line end, the last of which is `Location`: its site,
/// when it is one of the exact names, and the position of the line's `\n`. Exactly `k − 1`
/// commas must come before the `\n`.
#[inline(always)]
fn swar_tail(s: &[u8], mut p: usize, k: u32) -> Option<(Location, usize)> {
    let mut commas_seen = 0u32;
    let mut last_comma = p.checked_sub(1)?;
    loop {
        let w = load8(s, p)?;
        let nl = bytes_equal(w, b'\n');
        let commas = bytes_equal(w, b',') & (nl & nl.wrapping_neg()).wrapping_sub(1);
        if commas != 0 {
            // One flag per comma byte, summed by a multiplication (at most 8, no overflow).
            commas_seen += (((commas >> 7).wrapping_mul(ONES)) >> 56) as u32;
            last_comma = p + (63 - commas.leading_zeros() as usize) / 8;
        }
        if nl != 0 {
            if commas_seen != k - 1 {
                return None;
            }
            let end = p + (nl.trailing_zeros() / 8) as usize;
            let field = s.get(last_comma + 1..end)?;
            let field = field.strip_suffix(b"\r").unwrap_or(field);
            let location = match field {
                b"us-101" => Location::Us101,
                b"i-80" => Location::I80,
                b"lankershim" => Location::Lankershim,
                b"peachtree" => Location::Peachtree,
                _ => return None,
            };
            return Some((location, end));
        }
        p += 8;
    }
}

/// Parses the export line at the start of `s` (which holds at least the whole line and its
/// `\n`) when it has NGSIM's usual shape: the row (with `file` and `line` unset), its site and
/// the position of the line's `\n`. `None` when anything is unusual, including a line that
/// does not end inside `s`; the checked parser then reads the line.
#[inline]
fn swar_export_line(s: &[u8]) -> Option<(Location, RawRow, usize)> {
    let (vehicle, p) = swar_uint(s, 0)?;
    let (frame, p) = swar_uint(s, p)?;
    let p = swar_skip_one(s, p)?; // Total_Frames
    let (time_ms, p) = swar_long_uint(s, p)?;
    let (x, p) = swar_dec(s, p)?;
    let (y, p) = swar_dec(s, p)?;
    let p = swar_skip(s, p, 2)?; // Global_X, Global_Y
    let (length, p) = swar_dec(s, p)?;
    let (width, p) = swar_dec(s, p)?;
    let (class, p) = swar_uint(s, p)?;
    let (speed, p) = swar_dec(s, p)?;
    let (accel, p) = swar_dec(s, p)?;
    let (lane, p) = swar_uint(s, p)?;
    let (location, end) = swar_tail(s, p, 11)?; // O_Zone .. Time_Headway, Location
    // At most 7 digits: `vehicle` and `frame` are in range (frame ≤ u32::MAX / 2).
    let class = u8::try_from(class).ok()?;
    let lane = u8::try_from(lane).ok()?;
    let m = |v: f64| units::ft_to_m(v) as f32;
    Some((
        location,
        RawRow {
            vehicle: vehicle as u32,
            frame: frame as u32,
            time_ms: time_ms as i64,
            x: m(x),
            y: m(y),
            length: m(length),
            width: m(width),
            speed: m(speed),
            accel: m(accel),
            class,
            lane,
            file: 0,
            line: 0,
        },
        end,
    ))
}

fn parse_row_checked(
    ctx: &FileCtx<'_>,
    line: &[u8],
    line_no: u64,
    layout: Layout,
) -> std::result::Result<(Location, RawRow), String> {
    let mut f: [&[u8]; 25] = [&[]; 25];
    let n = split_fields(line, layout, &mut f);
    let (expected, names): (usize, &[&str]) = match layout {
        Layout::Export => (EXPORT_COLUMNS.len(), &EXPORT_COLUMNS),
        Layout::Research => (RESEARCH_COLUMNS.len(), &RESEARCH_COLUMNS),
    };
    if n != expected {
        return Err(format!(
            "{n} columns, expected {expected} ({} layout)",
            match layout {
                Layout::Export => "export",
                Layout::Research => "research",
            }
        ));
    }
    let c = &COLUMNS;
    let int = |i: usize| -> std::result::Result<i64, String> {
        parse_int(f[i]).ok_or_else(|| bad_field(names[i], i, f[i], "an integer"))
    };
    let num = |i: usize| -> std::result::Result<f64, String> {
        match parse_f64(f[i]) {
            Some(v) if v.is_finite() => Ok(v),
            Some(_) => Err(bad_field(names[i], i, f[i], "a finite number")),
            None => Err(bad_field(names[i], i, f[i], "a number")),
        }
    };
    let vehicle = int(c.vehicle)?;
    let frame = int(c.frame)?;
    let time_ms = int(c.time)?;
    let lane = int(c.lane)?;
    let class = int(c.class)?;
    let range = |v: i64, lo: i64, hi: i64, i: usize| -> std::result::Result<i64, String> {
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(format!("field `{}` (column {}): {v} is outside {lo}..={hi}", names[i], i + 1))
        }
    };
    let vehicle = range(vehicle, 0, i64::from(u32::MAX), c.vehicle)? as u32;
    let frame = range(frame, 0, i64::from(u32::MAX) / 2, c.frame)? as u32;
    let lane = range(lane, 0, 255, c.lane)? as u8;
    let class = range(class, 0, 255, c.class)? as u8;
    let location = match layout {
        Layout::Export => {
            let raw = f[24];
            Location::from_bytes(raw).ok_or_else(|| {
                format!(
                    "field `Location` (column 25): `{}` is not an NGSIM site (us-101, i-80, \
                     lankershim, peachtree)",
                    String::from_utf8_lossy(raw)
                )
            })?
        }
        Layout::Research => ctx.research_location.unwrap_or(Location::Us101),
    };
    let m = |v: f64| units::ft_to_m(v) as f32;
    let row = RawRow {
        vehicle,
        frame,
        time_ms,
        x: m(num(c.x)?),
        y: m(num(c.y)?),
        length: m(num(c.length)?),
        width: m(num(c.width)?),
        speed: m(num(c.speed)?),
        accel: m(num(c.accel)?),
        class,
        lane,
        file: ctx.index,
        line: u32::try_from(line_no).unwrap_or(u32::MAX),
    };
    Ok((location, row))
}

fn bad_field(name: &str, index: usize, raw: &[u8], what: &str) -> String {
    let shown = String::from_utf8_lossy(raw);
    if raw.is_empty() {
        format!("field `{name}` (column {}): empty, expected {what}", index + 1)
    } else {
        format!("field `{name}` (column {}): `{shown}` is not {what}", index + 1)
    }
}

/// Powers of ten that are exact in `f64`.
const POW10: [f64; 19] = [
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16,
    1e17, 1e18,
];

/// Parses a decimal number. Plain decimals of at most 15 significant digits take an exact fast
/// path (both operands exact, one correctly rounded division); anything else (exponents, long
/// mantissas, `NaN`, `inf`) goes to the standard library.
#[inline]
pub fn parse_f64(s: &[u8]) -> Option<f64> {
    let s = trim(s);
    let (neg, digits) = match s.first()? {
        b'-' => (true, &s[1..]),
        b'+' => (false, &s[1..]),
        _ => (false, s),
    };
    let mut mantissa: u64 = 0;
    let mut count = 0usize;
    let mut frac = 0usize;
    let mut seen_dot = false;
    let mut any = false;
    for &b in digits {
        match b {
            b'0'..=b'9' => {
                mantissa = mantissa.wrapping_mul(10).wrapping_add(u64::from(b - b'0'));
                count += 1;
                any = true;
                if seen_dot {
                    frac += 1;
                }
            }
            b'.' if !seen_dot => seen_dot = true,
            _ => return std::str::from_utf8(s).ok()?.parse::<f64>().ok(),
        }
    }
    if !any {
        return None;
    }
    if count > 15 {
        return std::str::from_utf8(s).ok()?.parse::<f64>().ok();
    }
    let v = mantissa as f64 / POW10[frac];
    Some(if neg { -v } else { v })
}

/// Parses an integer; accepts an integral decimal such as `5.0` or `5.000`.
#[inline]
pub fn parse_int(s: &[u8]) -> Option<i64> {
    let s = trim(s);
    let (neg, digits) = match s.first()? {
        b'-' => (true, &s[1..]),
        b'+' => (false, &s[1..]),
        _ => (false, s),
    };
    if digits.is_empty() || digits.len() > 18 {
        return None;
    }
    let mut v: i64 = 0;
    for (i, &b) in digits.iter().enumerate() {
        match b {
            b'0'..=b'9' => v = v * 10 + i64::from(b - b'0'),
            b'.' if i > 0 && digits[i + 1..].iter().all(|&d| d == b'0') => break,
            _ => return None,
        }
    }
    Some(if neg { -v } else { v })
}

#[inline]
fn trim(mut s: &[u8]) -> &[u8] {
    while let [b' ' | b'\t' | b'"', rest @ ..] = s {
        s = rest;
    }
    while let [rest @ .., b' ' | b'\t' | b'"'] = s {
        s = rest;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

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
        for case in
            ["0", "1234567", "52.884", "-3.5", "2061.841", "-2061.841", "0.261", ".5", "12."]
        {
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
            let bits =
                |r: &RawRow| [r.x, r.y, r.length, r.width, r.speed, r.accel].map(f32::to_bits);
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
                    writeln!(f, "{v},{frame},60,{t}, 1.5,{}.25,,,14.5,6.4,2,19.1,0.2,3,,,,,,,0,0,0,0,us-101", frame * 2).unwrap();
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
}
