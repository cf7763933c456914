//! The data options every command that reads NGSIM files takes.

use std::path::PathBuf;

use clap::Args;
use pmp_common::ngsim::{self, Dataset, ParseOptions, WindowSpec};

/// Which data to read.
#[derive(Debug, Args, Clone)]
pub struct DataArgs {
    /// NGSIM files (export CSV or research .txt, plain or .gz); one window is used per file
    /// set. An entry `NAME=FILE` is a named file, reached by the dataset name `NAME` (e.g.
    /// `excerpt@train` in a curriculum) and by `--window NAME`, never by a window name.
    /// Defaults to the embedded real US-101 excerpt.
    #[arg(long, env = "PMP_DATA", value_delimiter = ',')]
    pub data: Vec<PathBuf>,
    /// Window to select, e.g. `us-101:0750-0805`.
    #[arg(long, env = "PMP_WINDOW")]
    pub window: Option<String>,
    /// Skip malformed rows and drop vehicles with frame gaps (each reported) instead of
    /// failing on the first: public NGSIM releases have a few such vehicles.
    #[arg(long, env = "PMP_LENIENT")]
    pub lenient: bool,
}

impl DataArgs {
    /// The files, or the embedded default.
    pub fn files(&self) -> Vec<PathBuf> {
        if self.data.is_empty() { vec![crate::embedded_data()] } else { self.data.clone() }
    }

    /// Loads the one selected window (`--window NAME` selects a named file's).
    pub fn load(&self) -> anyhow::Result<Dataset> {
        let entries = self.files();
        let split: Vec<(Option<&str>, &std::path::Path)> =
            entries.iter().map(|e| ngsim::split_entry(e)).collect();
        let named = self.window.as_deref().and_then(|w| split.iter().find(|(n, _)| *n == Some(w)));
        let (files, window) = match named {
            Some((_, f)) => (vec![f.to_path_buf()], None),
            None => {
                let unnamed: Vec<PathBuf> = split
                    .iter()
                    .filter(|(n, _)| n.is_none())
                    .map(|(_, f)| f.to_path_buf())
                    .collect();
                if unnamed.is_empty() {
                    let names: Vec<&str> = split.iter().filter_map(|(n, _)| *n).collect();
                    anyhow::bail!(
                        "--data holds only named files ({}): select one with --window NAME",
                        names.join(", ")
                    );
                }
                (unnamed, self.window.as_deref().map(WindowSpec::parse).transpose()?)
            }
        };
        let opts = ParseOptions { window, lenient: self.lenient, ..ParseOptions::default() };
        let (ds, report) = ngsim::load_one(&files, &opts)?;
        if let Some(d) = report.drops() {
            eprintln!("{}: {d}", ds.name);
        }
        Ok(ds)
    }
}

/// Where scenarios come from (shared by the learner and the actors).
#[derive(Debug, Args, Clone)]
pub struct SourceArgs {
    /// The NGSIM data to read.
    #[command(flatten)]
    pub data: DataArgs,
    /// Predictor (MNN) checkpoint for the future channels; constant velocity when absent.
    #[arg(long, env = "PMP_PREDICTOR")]
    pub predictor: Option<PathBuf>,
    /// Directory of the prediction cache.
    #[arg(long, env = "PMP_CACHE", default_value = "runs/cache")]
    pub cache: PathBuf,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_named_file_is_loaded_by_its_name_and_the_unnamed_by_window() {
        let named = PathBuf::from(format!("excerpt={}", crate::embedded_data().display()));
        let args = |window: Option<&str>| DataArgs {
            data: vec![named.clone()],
            window: window.map(String::from),
            lenient: false,
        };
        let ds = args(Some("excerpt")).load().expect("the named file");
        assert_eq!(ds.name, "us-101:0750-0805");
        // Without its name it is not among the files a window is chosen from.
        let err = args(Some("us-101:0750-0805")).load().unwrap_err().to_string();
        assert!(err.contains("only named files (excerpt)") && err.contains("--window"), "{err}");
    }
}
