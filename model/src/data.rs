//! Where actors and the learner get their scenarios: NGSIM files, a window name, a predictor
//! for the future channels (MNN checkpoint or constant velocity) and the on-disk prediction
//! cache. A dataset name is `WINDOW[@SPLIT]`:
//!
//! - `WINDOW` is a window name (`us-101:0750-0805`, see `WindowSpec`) or `default`: the one
//!   window of the files;
//! - `SPLIT` is `train` or `test`: the episodes whose track index is not, or is, a multiple
//!   of [`TEST_EVERY`] (held-out vehicles of one window); absent means all episodes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use pmp_common::action::ActionConfig;
use pmp_common::env::Scenario;
use pmp_common::labels::LabelConfig;
use pmp_common::ngsim::{self, ParseOptions, WindowSpec};
use pmp_common::predict::{ConstantVelocity, PredictionCache, Predictor};

use crate::mnn::MnnModel;
use crate::{Error, Result};

/// One in this many tracks (by index) belongs to the `test` split.
pub use pmp_common::env::TEST_EVERY;

/// A parsed dataset name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DatasetName {
    /// Window name, or `None` for the files' only window.
    pub window: Option<String>,
    /// `Some(false)`: train split, `Some(true)`: test split, `None`: all.
    pub test: Option<bool>,
}

impl DatasetName {
    /// Parses `WINDOW[@train|@test]`.
    pub fn parse(s: &str) -> Result<DatasetName> {
        let (w, split) = match s.split_once('@') {
            Some((w, sp)) => (w, Some(sp)),
            None => (s, None),
        };
        let test = match split {
            None => None,
            Some("train") => Some(false),
            Some("test") => Some(true),
            Some(other) => {
                return Err(Error::invalid(
                    "dataset",
                    format!("`{s}`: split `{other}` is neither train nor test"),
                ));
            }
        };
        let window = match w {
            "" | "default" => None,
            w => {
                WindowSpec::parse(w)
                    .map_err(|e| Error::invalid("dataset", format!("`{s}`: {e}")))?;
                Some(w.to_string())
            }
        };
        Ok(DatasetName { window, test })
    }

    /// The episodes of `sc` in this name's split.
    pub fn episodes(&self, sc: &Scenario) -> Vec<u32> {
        sc.episodes()
            .into_iter()
            .filter(|e| self.test.is_none_or(|t| (e % TEST_EVERY == 0) == t))
            .collect()
    }
}

/// Loads and caches scenarios by window.
#[derive(Debug)]
pub struct DataSource {
    files: Vec<PathBuf>,
    predictor: Option<PathBuf>,
    cache: PathBuf,
    lenient: bool,
    loaded: Mutex<HashMap<Option<String>, Arc<Scenario>>>,
}

impl DataSource {
    /// A source over `files` (NGSIM, any layout), with predictions from the MNN checkpoint
    /// `predictor` (constant velocity when `None`) cached under `cache`.
    pub fn new(files: Vec<PathBuf>, predictor: Option<PathBuf>, cache: PathBuf) -> DataSource {
        DataSource { files, predictor, cache, lenient: false, loaded: Mutex::new(HashMap::new()) }
    }

    /// The same source, parsing leniently when `on`: malformed rows are skipped and vehicles
    /// with frame gaps dropped, each drop logged (a warning naming the first ones), instead
    /// of failing on the first.
    pub fn lenient(mut self, on: bool) -> DataSource {
        self.lenient = on;
        self
    }

    /// The files.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// The scenario of a dataset name's window (loaded once).
    pub fn scenario(&self, name: &DatasetName) -> Result<Arc<Scenario>> {
        if let Some(s) = self.loaded.lock().ok().and_then(|m| m.get(&name.window).cloned()) {
            return Ok(s);
        }
        let window = name.window.as_deref().map(WindowSpec::parse).transpose()?;
        let opts = ParseOptions { window, lenient: self.lenient, ..ParseOptions::default() };
        let (ds, report) = ngsim::load_one(&self.files, &opts)?;
        if let Some(d) = report.drops() {
            tracing::warn!(window = %ds.name, "{d}");
        }
        let p: Box<dyn Predictor> = match &self.predictor {
            Some(p) => Box::new(MnnModel::load(p)?.predictor()?),
            None => Box::new(ConstantVelocity::default()),
        };
        std::fs::create_dir_all(&self.cache).map_err(|e| Error::io(&self.cache, e))?;
        let preds = PredictionCache::load_or_build(&self.cache, &ds, p.as_ref())?;
        let sc =
            Arc::new(Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())?);
        if let Ok(mut m) = self.loaded.lock() {
            m.insert(name.window.clone(), Arc::clone(&sc));
        }
        Ok(sc)
    }

    /// The predictor checkpoint, if any.
    pub fn predictor(&self) -> Option<&Path> {
        self.predictor.as_deref()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_with_splits() {
        assert_eq!(
            DatasetName::parse("default").unwrap(),
            DatasetName { window: None, test: None }
        );
        let n = DatasetName::parse("us-101:0750-0805@test").unwrap();
        assert_eq!(n.window.as_deref(), Some("us-101:0750-0805"));
        assert_eq!(n.test, Some(true));
        assert!(DatasetName::parse("default@val").unwrap_err().to_string().contains("split `val`"));
        assert!(DatasetName::parse("nowhere:1").is_err());
    }
}
