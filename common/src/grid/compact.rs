//! The lossless compact encoding: [`CompactGrid`], a grid in [`COMPACT_LEN`] (441) bytes.

use std::fmt;

use super::{ALPHABET, CELLS, COLS, ContextGrid, FUTURE, PAST};
use crate::{Error, Result};

/// Format version of [`CompactGrid`] (its first byte).
const COMPACT_VERSION: u8 = 1;
/// Values of the past channels.
const PAST_VALUES: usize = PAST * CELLS;
/// Values of the future channels.
const FUTURE_VALUES: usize = FUTURE * CELLS;
/// Bytes of the past bit plane (1 bit per value).
const PAST_BYTES: usize = PAST_VALUES.div_ceil(8);
/// Bytes of the future codes (2 bits per value).
const FUTURE_BYTES: usize = (2 * FUTURE_VALUES).div_ceil(8);
/// Offset of the future codes.
pub(super) const FUTURE_AT: usize = 1 + PAST_BYTES;
/// Bytes of a [`CompactGrid`]: a version byte, 1 bit per past value, 2 bits per future value.
pub const COMPACT_LEN: usize = 1 + PAST_BYTES + FUTURE_BYTES;

/// A [`ContextGrid`] in [`COMPACT_LEN`] (441) bytes, losslessly.
///
/// Byte 0 is the format version (1). Then the past values, value `i` (`[channel][row][col]`
/// order) at bit `i % 8` of byte `1 + i / 8`: 0 for 0.0, 1 for 1.0. Then the future values,
/// value `j` of the future channels as a 2-bit code at bits `2 (j % 4)` of byte
/// `148 + j / 4`: 0 for 0.0, 1 for [`pom_neighbour`]`(τ)`, 2 for [`pom`]`(τ)` (3 is
/// invalid). Unused bits are zero.
///
/// [`pom`]: super::pom
/// [`pom_neighbour`]: super::pom_neighbour
#[derive(Clone, PartialEq, Eq, Hash)]
pub struct CompactGrid {
    bytes: [u8; COMPACT_LEN],
}

impl fmt::Debug for CompactGrid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CompactGrid").field("bytes", &COMPACT_LEN).finish_non_exhaustive()
    }
}

/// Where value `i` of a grid is, for messages.
pub(super) fn describe(i: usize) -> String {
    let (ch, cell) = (i / CELLS, i % CELLS);
    format!("channel {ch}, row {}, col {}", cell / COLS, cell % COLS)
}

impl CompactGrid {
    /// Encodes `grid`. Fails ([`Error::Invalid`]) on a value outside its channel's alphabet
    /// (past: 0.0 or 1.0; future channel of `τ`: 0.0, [`pom_neighbour`]`(τ)` or [`pom`]`(τ)`,
    /// compared bit for bit; `−0.0` and NaN are outside), never rounding.
    ///
    /// [`pom`]: super::pom
    /// [`pom_neighbour`]: super::pom_neighbour
    pub fn encode(grid: &ContextGrid) -> Result<CompactGrid> {
        let v = grid.values();
        let mut bytes = [0u8; COMPACT_LEN];
        bytes[0] = COMPACT_VERSION;
        let one = 1.0f32.to_bits();
        for (i, x) in v[..PAST_VALUES].iter().enumerate() {
            match x.to_bits() {
                0 => {}
                b if b == one => bytes[1 + i / 8] |= 1 << (i % 8),
                _ => {
                    return Err(Error::invalid(
                        "context grid",
                        format!("{}: value {x:?} is neither 0 nor 1 (a past channel)", describe(i)),
                    ));
                }
            }
        }
        let a = &*ALPHABET;
        for (j, x) in v[PAST_VALUES..].iter().enumerate() {
            let k = j / CELLS;
            let code = match x.to_bits() {
                0 => 0u8,
                b if b == a.neighbour[k].to_bits() => 1,
                b if b == a.centre[k].to_bits() => 2,
                _ => {
                    return Err(Error::invalid(
                        "context grid",
                        format!(
                            "{}: value {x:?} is not 0, (1 − P(τ))/8 = {:?} or P(τ) = {:?} \
                             (future channel, τ = {})",
                            describe(PAST_VALUES + j),
                            a.neighbour[k],
                            a.centre[k],
                            k + 1
                        ),
                    ));
                }
            };
            bytes[FUTURE_AT + j / 4] |= code << (2 * (j % 4));
        }
        Ok(CompactGrid { bytes })
    }

    /// Decodes into `out`, bit-exact (the values are rebuilt with [`pom`] and
    /// [`pom_neighbour`]). On an error `out` is partly written.
    ///
    /// [`pom`]: super::pom
    /// [`pom_neighbour`]: super::pom_neighbour
    pub fn decode(&self, out: &mut ContextGrid) -> Result<()> {
        let v = out.values_mut();
        let b = &self.bytes;
        for (i, x) in v[..PAST_VALUES].iter_mut().enumerate() {
            *x = if (b[1 + i / 8] >> (i % 8)) & 1 == 1 { 1.0 } else { 0.0 };
        }
        let a = &*ALPHABET;
        for (j, x) in v[PAST_VALUES..].iter_mut().enumerate() {
            let k = j / CELLS;
            *x = match (b[FUTURE_AT + j / 4] >> (2 * (j % 4))) & 3 {
                0 => 0.0,
                1 => a.neighbour[k],
                2 => a.centre[k],
                _ => {
                    return Err(Error::invalid(
                        "compact grid",
                        format!("{}: invalid code 3", describe(PAST_VALUES + j)),
                    ));
                }
            };
        }
        Ok(())
    }

    /// The encoded bytes ([`COMPACT_LEN`] of them).
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// Reads bytes written by [`CompactGrid::as_bytes`], checking the length, the version, the
    /// codes and that unused bits are zero.
    pub fn from_bytes(bytes: &[u8]) -> Result<CompactGrid> {
        let bad = |m: String| Error::invalid("compact grid", m);
        let bytes: [u8; COMPACT_LEN] = bytes
            .try_into()
            .map_err(|_| bad(format!("{} bytes, expected {COMPACT_LEN}", bytes.len())))?;
        if bytes[0] != COMPACT_VERSION {
            return Err(bad(format!("format version {}, expected {COMPACT_VERSION}", bytes[0])));
        }
        let past_pad = bytes[FUTURE_AT - 1] >> (PAST_VALUES % 8);
        let future_pad = bytes[COMPACT_LEN - 1] >> (2 * (FUTURE_VALUES % 4));
        if (!PAST_VALUES.is_multiple_of(8) && past_pad != 0)
            || (!FUTURE_VALUES.is_multiple_of(4) && future_pad != 0)
        {
            return Err(bad("unused padding bits are not zero".into()));
        }
        for (n, &byte) in bytes[FUTURE_AT..].iter().enumerate() {
            // A code of 3 has both bits set: (byte & (byte >> 1)) has a bit at an even place.
            let both = byte & (byte >> 1) & 0b0101_0101;
            if both != 0 {
                let j = n * 4 + both.trailing_zeros() as usize / 2;
                return Err(bad(format!("{}: invalid code 3", describe(PAST_VALUES + j))));
            }
        }
        Ok(CompactGrid { bytes })
    }
}
