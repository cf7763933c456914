//! The data options every command that reads NGSIM files takes.

use std::path::PathBuf;

use clap::Args;
use pmp_common::ngsim::{self, Dataset, ParseOptions, WindowSpec};

/// Which data to read.
#[derive(Debug, Args, Clone)]
pub struct DataArgs {
    /// NGSIM files (export CSV or research .txt, plain or .gz); one window is used per file
    /// set. Defaults to the embedded real US-101 excerpt.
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

    /// Loads the one selected window.
    pub fn load(&self) -> anyhow::Result<Dataset> {
        let window = self.window.as_deref().map(WindowSpec::parse).transpose()?;
        let opts = ParseOptions { window, lenient: self.lenient, ..ParseOptions::default() };
        let (ds, report) = ngsim::load_one(&self.files(), &opts)?;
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
