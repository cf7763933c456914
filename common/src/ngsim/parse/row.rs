//! One line to one row: field splitting, the one-pass fast path of the export layout, the
//! checked parser of both layouts and the number parsers.

use super::{EXPORT_COLUMNS, FileCtx, Layout, RESEARCH_COLUMNS, RawRow};
use crate::ngsim::Location;
use crate::units;

/// Splits a line into fields, filling `out`; returns the number of fields (which may exceed
/// `out.len()`, in which case the extra fields are only counted).
#[inline]
pub(super) fn split_fields<'l>(line: &'l [u8], layout: Layout, out: &mut [&'l [u8]; 25]) -> usize {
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

pub(super) fn parse_row(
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
pub(super) fn fast_export_row(line: &[u8]) -> Option<(Location, RawRow)> {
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

pub(super) fn parse_row_checked(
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
pub(super) const POW10: [f64; 19] = [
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
