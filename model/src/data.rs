//! Where actors and the learner get their scenarios: NGSIM files, a window name, a predictor
//! for the future channels (MNN checkpoint or constant velocity) and the on-disk prediction
//! cache. A dataset name is `WINDOW[@SPLIT]`:
//!
//! - `WINDOW` is a window name (`us-101:0750-0805`, see `WindowSpec`), `default`: the one
//!   window of the files, or the name of a named file: a data entry `NAME=FILE` (e.g.
//!   `excerpt=data/ngsim/us101-0750-0805-subset.csv.gz`) is reached only by `NAME`, so a
//!   real recording can sit beside a synthetic window of the same time and place;
//! - `SPLIT` is `train` or `test`: the episodes whose track index is not, or is, a multiple
//!   of [`TEST_EVERY`] (held-out vehicles of one window); absent means all episodes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use pmp_common::action::ActionConfig;
use pmp_common::env::Scenario;
use pmp_common::labels::LabelConfig;
use pmp_common::ngsim::{self, ParseOptions, WindowSpec, is_source_name, split_entry};
use pmp_common::predict::{ConstantVelocity, PredictionCache, Predictor};

use crate::mnn::MnnModel;
use crate::{Error, Result};

/// One in this many tracks (by index) belongs to the `test` split.
pub use pmp_common::env::TEST_EVERY;

/// A parsed dataset name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DatasetName {
    /// Window name, or `None` for the files' only window (or a named file's).
    pub window: Option<String>,
    /// The named file (`NAME=FILE`) the window is in, or `None` for the unnamed files.
    pub source: Option<String>,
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
        let (window, source) = match w {
            "" | "default" => (None, None),
            w if is_source_name(w) => (None, Some(w.to_string())),
            w => {
                WindowSpec::parse(w)
                    .map_err(|e| Error::invalid("dataset", format!("`{s}`: {e}")))?;
                (Some(w.to_string()), None)
            }
        };
        Ok(DatasetName { window, source, test })
    }

    /// The name without its split: what one scenario is loaded for.
    fn key(&self) -> (Option<String>, Option<String>) {
        (self.source.clone(), self.window.clone())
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
    named: Vec<(String, PathBuf)>,
    predictor: Option<PathBuf>,
    cache: PathBuf,
    lenient: bool,
    loaded: Mutex<HashMap<(Option<String>, Option<String>), Arc<Scenario>>>,
}

impl DataSource {
    /// A source over `entries` (NGSIM files, any layout; `NAME=FILE` entries are reached
    /// only by `NAME`, see [`ngsim::split_entry`]), with predictions from the MNN checkpoint
    /// `predictor` (constant velocity when `None`) cached under `cache`.
    pub fn new(entries: Vec<PathBuf>, predictor: Option<PathBuf>, cache: PathBuf) -> DataSource {
        let (mut files, mut named) = (Vec::new(), Vec::new());
        for e in &entries {
            match split_entry(e) {
                (Some(n), f) => named.push((n.to_string(), f.to_path_buf())),
                (None, f) => files.push(f.to_path_buf()),
            }
        }
        DataSource {
            files,
            named,
            predictor,
            cache,
            lenient: false,
            loaded: Mutex::new(HashMap::new()),
        }
    }

    /// The same source, parsing leniently when `on`: malformed rows are skipped and vehicles
    /// with frame gaps dropped, each drop logged (a warning naming the first ones), instead
    /// of failing on the first.
    pub fn lenient(mut self, on: bool) -> DataSource {
        self.lenient = on;
        self
    }

    /// The unnamed files.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// The named files (`NAME=FILE`).
    pub fn named(&self) -> &[(String, PathBuf)] {
        &self.named
    }

    /// The scenario of a dataset name's window (loaded once).
    pub fn scenario(&self, name: &DatasetName) -> Result<Arc<Scenario>> {
        let key = name.key();
        if let Some(s) = self.loaded.lock().ok().and_then(|m| m.get(&key).cloned()) {
            return Ok(s);
        }
        let window = name.window.as_deref().map(WindowSpec::parse).transpose()?;
        let opts = ParseOptions { window, lenient: self.lenient, ..ParseOptions::default() };
        let files = match &name.source {
            None => self.files.clone(),
            Some(n) => match self.named.iter().find(|(m, _)| m == n) {
                Some((_, f)) => vec![f.clone()],
                None => {
                    let known: Vec<&str> = self.named.iter().map(|(m, _)| m.as_str()).collect();
                    return Err(Error::invalid(
                        "dataset",
                        format!(
                            "`{n}` names no data file: give it as `--data {n}=FILE` (named: {})",
                            if known.is_empty() { "none".to_string() } else { known.join(", ") }
                        ),
                    ));
                }
            },
        };
        let (ds, report) = ngsim::load_one(&files, &opts)?;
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
            m.insert(key, Arc::clone(&sc));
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
            DatasetName { window: None, source: None, test: None }
        );
        let n = DatasetName::parse("excerpt@train").unwrap();
        assert_eq!((n.window, n.source.as_deref(), n.test), (None, Some("excerpt"), Some(false)));
        let n = DatasetName::parse("us-101:0750-0805@test").unwrap();
        assert_eq!(n.window.as_deref(), Some("us-101:0750-0805"));
        assert_eq!(n.test, Some(true));
        assert!(DatasetName::parse("default@val").unwrap_err().to_string().contains("split `val`"));
        assert!(DatasetName::parse("nowhere:1").is_err());
    }

    #[test]
    fn a_named_file_is_reached_by_its_name_only() {
        let excerpt = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
        let dir = tempfile::tempdir().unwrap();
        let entry = PathBuf::from(format!("excerpt={}", excerpt.display()));
        let src = DataSource::new(vec![entry], None, dir.path().join("cache"));
        assert_eq!(src.named().len(), 1);
        assert!(src.files().is_empty());
        let name = DatasetName::parse("excerpt@test").unwrap();
        let sc = src.scenario(&name).unwrap();
        assert!(!name.episodes(&sc).is_empty());
        // The unnamed files hold nothing here, and an unknown name says how to give it.
        assert!(src.scenario(&DatasetName::parse("default").unwrap()).is_err());
        let err = src.scenario(&DatasetName::parse("real").unwrap()).unwrap_err().to_string();
        assert!(err.contains("`--data real=FILE`") && err.contains("named: excerpt"), "{err}");
    }
}
