//! NGSIM vehicle trajectories: parsing, window selection and the indexed [`Dataset`].
//!
//! ```text
//! files ──► parse (streaming, both layouts, gzip) ──► rows grouped by (site, window origin)
//!       ──► Dataset::from_rows (validate, SI, tracks, frame index) ──► one Dataset per window
//! ```

mod dataset;
mod parse;
pub mod stats;
mod window;

pub use dataset::{BIN_M, Dataset, Occupant, Track};
pub use parse::{
    EXPORT_COLUMNS, Layout, MAX_SKIP_DETAILS, ParseOptions, ParseReport, RESEARCH_COLUMNS, RawRow,
    Rows, Skipped, fast_export_lines, parse_f64, parse_int, read_rows,
};
pub use window::{Location, WindowSelect, WindowSpec, nominal_start_ms, window_name};

use std::path::{Path, PathBuf};

use crate::Result;

/// Whether `s` names a data file (`NAME=FILE`) rather than a window: lower-case letters,
/// digits, `-` and `_`, starting with a letter (a window name has a `:`, a path a `/` or a
/// `.`).
pub fn is_source_name(s: &str) -> bool {
    s.starts_with(|c: char| c.is_ascii_lowercase())
        && s.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_')
}

/// Splits a data entry into its name and file: `NAME=FILE` gives `(Some(NAME), FILE)`, any
/// other entry is an unnamed file. A named file is reached only by its name, so a real
/// recording can sit beside a synthetic window of the same time and place.
pub fn split_entry(entry: &Path) -> (Option<&str>, &Path) {
    if let Some((name, file)) = entry.to_str().and_then(|s| s.split_once('='))
        && is_source_name(name)
        && name != "default"
        && !file.is_empty()
    {
        return (Some(name), Path::new(file));
    }
    (None, entry)
}

/// Reads `paths` and returns one indexed [`Dataset`] per (site, window) found, ordered by site
/// and time, with the report of what was read and skipped.
pub fn load(paths: &[PathBuf], opts: &ParseOptions) -> Result<(Vec<Dataset>, ParseReport)> {
    let started = std::time::Instant::now();
    let (groups, mut report) = read_rows(paths, opts)?;
    let parsed = started.elapsed();
    let mut keys: Vec<_> = groups.keys().copied().collect();
    keys.sort();
    let mut groups = groups;
    let mut out = Vec::with_capacity(keys.len());
    for key in keys {
        let rows = groups.remove(&key).unwrap_or_default();
        out.push(Dataset::from_rows(key.0, key.1, rows, &mut report, opts.lenient)?);
    }
    tracing::debug!(
        rows = report.rows_read,
        windows = out.len(),
        parse_ms = parsed.as_millis() as u64,
        index_ms = (started.elapsed() - parsed).as_millis() as u64,
        "loaded NGSIM data"
    );
    Ok((out, report))
}

/// Like [`load`], but requires exactly one window and returns it.
pub fn load_one(paths: &[PathBuf], opts: &ParseOptions) -> Result<(Dataset, ParseReport)> {
    let (mut sets, report) = load(paths, opts)?;
    match sets.len() {
        1 => Ok((sets.remove(0), report)),
        0 => Err(crate::Error::invalid(
            "data",
            format!(
                "no rows selected from {} (window {})",
                paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
                opts.window.as_ref().map(|w| w.to_string()).unwrap_or_else(|| "any".into())
            ),
        )),
        n => Err(crate::Error::invalid(
            "data",
            format!(
                "{n} windows found ({}); select one with --window",
                sets.iter().map(|d| d.name.as_str()).collect::<Vec<_>>().join(", ")
            ),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_split_into_names_and_files() {
        let e = PathBuf::from("excerpt=data/a.csv");
        assert_eq!(split_entry(&e), (Some("excerpt"), Path::new("data/a.csv")));
        for plain in ["data/a=b.csv", "a.csv", "default=a.csv", "Excerpt=a.csv", "x="] {
            let p = PathBuf::from(plain);
            assert_eq!(split_entry(&p), (None, p.as_path()), "{plain}");
        }
    }
}
