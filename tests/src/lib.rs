//! Helpers shared by the integration tests in `tests/`.

use std::io::Read;

/// A reader that decompresses gzip.
pub fn gunzip(r: impl Read) -> impl Read {
    flate2::read::MultiGzDecoder::new(r)
}
