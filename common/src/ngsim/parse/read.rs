//! Files to rows: opening (gzip or plain), reading a mapped file in parallel parts or a
//! stream in blocks, the layout detection and the line-by-line dispatch.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use super::row::parse_row;
use super::swar::swar_export_line;
use super::{EXPORT_COLUMNS, FileCtx, Layout, ParseOptions, ParseReport, RawRow, RowGroups};
use crate::ngsim::Location;
use crate::{Error, Result};

pub(super) fn read_rows_with(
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
pub(super) const SEGMENT: usize = if cfg!(test) { 300 << 10 } else { 16 << 20 };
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
