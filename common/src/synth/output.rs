//! Writing rows in the NGSIM layouts: numbers in NGSIM's style, [`write()`] and [`write_file`].

use std::io::Write;
use std::path::Path;

use super::{SynthConfig, SynthFormat, SynthRow, SynthSummary, simulate, summarize};
use crate::ngsim::{EXPORT_COLUMNS, Location};
use crate::{Error, Result};

/// Appends an unsigned integer in decimal.
#[inline]
fn push_u64(buf: &mut Vec<u8>, mut v: u64) {
    let mut tmp = [0u8; 20];
    let mut i = tmp.len();
    loop {
        i -= 1;
        tmp[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    buf.extend_from_slice(&tmp[i..]);
}

#[inline]
pub(super) fn push_i64(buf: &mut Vec<u8>, v: i64) {
    if v < 0 {
        buf.push(b'-');
    }
    push_u64(buf, v.unsigned_abs());
}

/// Appends `v` with exactly three decimals (NGSIM's style), without a `-0.000`.
#[inline]
pub(super) fn push_fixed3(buf: &mut Vec<u8>, v: f64) {
    let scaled = if v.is_finite() { (v * 1000.0).round() } else { 0.0 };
    let m = scaled as i64;
    if m < 0 {
        buf.push(b'-');
    }
    let m = m.unsigned_abs();
    push_u64(buf, m / 1000);
    let frac = m % 1000;
    buf.extend_from_slice(&[
        b'.',
        b'0' + (frac / 100) as u8,
        b'0' + (frac / 10 % 10) as u8,
        b'0' + (frac % 10) as u8,
    ]);
}

/// Writes `rows` in one of the NGSIM layouts. Rows are formatted into a reused buffer and
/// handed to `out` in large blocks, so `out` need not be buffered.
pub fn write(
    rows: &[SynthRow],
    location: Location,
    format: SynthFormat,
    out: &mut impl Write,
) -> std::io::Result<()> {
    const BLOCK: usize = 1 << 16;
    let mut buf: Vec<u8> = Vec::with_capacity(BLOCK + 512);
    let (sep, tail): (&[u8], &[u8]) = match format {
        SynthFormat::Export => {
            buf.extend_from_slice(EXPORT_COLUMNS.join(",").as_bytes());
            buf.push(b'\n');
            (b",", location.name().as_bytes())
        }
        SynthFormat::Research => (b"  ", b""),
    };
    for r in rows {
        push_u64(&mut buf, u64::from(r.vehicle));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.frame));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.total_frames));
        buf.extend_from_slice(sep);
        push_i64(&mut buf, r.global_time);
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, r.local_x);
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, r.local_y);
        buf.extend_from_slice(sep);
        match format {
            // No state-plane geometry: empty, as in the shipped excerpt.
            SynthFormat::Export => buf.extend_from_slice(b",,"),
            // Runs of spaces cannot carry an empty field.
            SynthFormat::Research => buf.extend_from_slice(b"0.000  0.000  "),
        }
        push_fixed3(&mut buf, f64::from(r.v_length));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.v_width));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.v_class));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.v_vel));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.v_acc));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.lane_id));
        buf.extend_from_slice(sep);
        if format == SynthFormat::Export {
            // O_Zone, D_Zone, Int_ID, Section_ID, Direction, Movement: empty.
            buf.extend_from_slice(b",,,,,,");
        }
        push_u64(&mut buf, u64::from(r.preceding));
        buf.extend_from_slice(sep);
        push_u64(&mut buf, u64::from(r.following));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.space_headway));
        buf.extend_from_slice(sep);
        push_fixed3(&mut buf, f64::from(r.time_headway));
        if format == SynthFormat::Export {
            buf.extend_from_slice(sep);
            buf.extend_from_slice(tail);
        }
        buf.push(b'\n');
        if buf.len() >= BLOCK {
            out.write_all(&buf)?;
            buf.clear();
        }
    }
    out.write_all(&buf)?;
    out.flush()
}

/// Simulates `cfg` and writes the rows to `path` in `format`, gzip-compressed when the name
/// ends in `.gz`.
pub fn write_file(cfg: &SynthConfig, format: SynthFormat, path: &Path) -> Result<SynthSummary> {
    let rows = simulate(cfg)?;
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let file = std::io::BufWriter::with_capacity(1 << 20, file);
    let gz = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("gz"));
    let io = |e| Error::io(path, e);
    if gz {
        // Fast compression: the files are regenerated at will, so speed beats size.
        let mut enc = flate2::write::GzEncoder::new(file, flate2::Compression::fast());
        write(&rows, cfg.location, format, &mut enc).map_err(io)?;
        enc.finish().map_err(io)?.flush().map_err(io)?;
    } else {
        let mut file = file;
        write(&rows, cfg.location, format, &mut file).map_err(io)?;
        file.flush().map_err(io)?;
    }
    Ok(summarize(&rows))
}
