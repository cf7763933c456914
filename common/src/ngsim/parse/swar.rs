//! Word-at-a-time (SWAR) export-line parser.
//!
//! NGSIM's export rows are short fields of plain digits: integers of at most 8 digits (16 for
//! `Global_Time`) and decimals `-?d*.d*` with a few digits each side. [`swar_export_line`]
//! reads each field as one or two little-endian 8-byte words: a field's digit count is the
//! position of its first non-digit byte, its value comes from three multiplications, and the
//! delimiter after it is a byte of the same word. It finds the end of the line itself, so a
//! line is read once. Anything it does not expect returns `None` and the line goes through
//! the checked parser, so it never changes what is accepted or the value produced.

use super::RawRow;
use super::row::POW10;
use crate::ngsim::Location;
use crate::units;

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
pub(super) fn digit_values(w: u64) -> u64 {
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
pub(super) fn digits_value(d: u64, n: usize) -> u64 {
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
pub(super) fn swar_uint(s: &[u8], p: usize) -> Option<(u64, usize)> {
    let w = load_digits(s, p)?;
    let n = leading_digits(w);
    if n == 0 || n == 8 || byte_of(w, n) != b',' {
        return None;
    }
    Some((digits_value(w, n), p + n + 1))
}

/// An unsigned integer field of 1 to 15 digits at `p` (`Global_Time`), followed by a comma.
#[inline(always)]
pub(super) fn swar_long_uint(s: &[u8], p: usize) -> Option<(u64, usize)> {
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
///
/// [`parse_f64`]: super::parse_f64
#[inline(always)]
pub(super) fn swar_dec(s: &[u8], p: usize) -> Option<(f64, usize)> {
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
pub(super) fn swar_skip_one(s: &[u8], p: usize) -> Option<usize> {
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
pub(super) fn swar_export_line(s: &[u8]) -> Option<(Location, RawRow, usize)> {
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
