//! `pmp_gym._pmp_gym`: the project's driving environment for Python.
//!
//! The same simulator the actors run (`pmp_common::env`): a unicycle ego among vehicles that
//! replay their NGSIM logs, the 60×13×3 context grid and the ego state as its observation, the
//! 20 meta-actions, Algorithm 2's reward and the paper's metrics per step. The Python package
//! (`python/py/pmp_gym`) wraps [`Env`] in a `gymnasium.Env`; this module only moves data.
//!
//! Episodes: one per recorded vehicle of the window, in the held-out split's sense of the
//! project (`test`: track indices that are multiples of 5, `train`: the others; README,
//! "Data"). Observations come back as little-endian `f32` bytes (the grid, then the ego
//! state), which numpy views without a copy.

use std::path::PathBuf;
use std::sync::Arc;

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use rand::{Rng, SeedableRng};

use pmp_common::action::{Action, ActionConfig};
use pmp_common::env::{Env as RustEnv, EnvConfig, Scenario, Step, TEST_EVERY};
use pmp_common::grid::{ContextGrid, EGO_FEATURES, GridMode, LEN};
use pmp_common::labels::LabelConfig;
use pmp_common::ngsim::{self, ParseOptions, WindowSpec};
use pmp_common::predict::mnn::NativeMnn;
use pmp_common::predict::{ConstantVelocity, PredictionCache};

/// The action of index `action`, or a `ValueError` saying the range.
fn action_of(action: usize) -> PyResult<Action> {
    Action::from_index(action).ok_or_else(|| {
        PyValueError::new_err(format!("action {action} is not in 0..{}", Action::COUNT))
    })
}

fn value_error(what: &str, e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(format!("{what}: {e}"))
}

/// The environment over one NGSIM window.
#[pyclass(module = "pmp_gym._pmp_gym", unsendable)]
struct Env {
    env: RustEnv,
    scenario: Arc<Scenario>,
    episodes: Vec<u32>,
    obs: ContextGrid,
    rng: rand::rngs::StdRng,
    off_road_terminal: bool,
    /// The current episode (track index) and its steps so far.
    current: Option<(u32, u32)>,
}

fn observation<'py>(
    py: Python<'py>,
    obs: &ContextGrid,
) -> (Bound<'py, PyBytes>, Bound<'py, PyBytes>) {
    let grid: Vec<u8> = obs.values().iter().flat_map(|v| v.to_le_bytes()).collect();
    let ego: Vec<u8> = obs.ego().iter().flat_map(|v| v.to_le_bytes()).collect();
    (PyBytes::new(py, &grid), PyBytes::new(py, &ego))
}

impl Env {
    fn info<'py>(&self, py: Python<'py>, step: Option<&Step>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        if let Some((episode, steps)) = self.current {
            d.set_item("episode", episode)?;
            d.set_item("vehicle", self.scenario.ds.tracks[episode as usize].vehicle)?;
            d.set_item("steps", steps)?;
        }
        if let Some(frame) = self.env.frame() {
            d.set_item("frame", frame)?;
        }
        if let Some((x, y)) = self.env.ego_position() {
            d.set_item("ego_position_m", (x, y))?;
        }
        if let Some((v, yaw)) = self.env.ego_kinematics() {
            d.set_item("ego_speed_m_s", v)?;
            d.set_item("ego_yaw_rad", yaw)?;
        }
        if let Some(s) = step {
            d.set_item("r_dis", s.reward.r_dis)?;
            d.set_item("r_imit", s.reward.r_imit)?;
            d.set_item("r_off_road", s.reward.r_off_road)?;
            d.set_item("consensus", s.outcome.consensus)?;
            d.set_item("conflict", !s.outcome.consensus)?;
            d.set_item("accel_m_s2", s.outcome.accel)?;
            d.set_item("uncomfortable", s.outcome.jerk)?;
            d.set_item("near_collision", s.outcome.near_collision)?;
            d.set_item("off_road", s.outcome.off_road)?;
            d.set_item("rule_action", s.rule.index())?;
            d.set_item("human_action", s.human.index())?;
        }
        Ok(d)
    }
}

#[pymethods]
impl Env {
    /// An environment over the NGSIM `files` (either layout, `.gz` read as is): `window` picks
    /// one window (`us-101:0750-0805` style; `None` when the files hold one), `split` the
    /// episodes (`"train"`, `"test"` or `None` for all), `grid` the observation's channels
    /// (`"pmp"`, `"pp"` or `"p"`), `lenient` skips malformed rows instead of failing. Future
    /// channels are predicted at constant velocity unless `predictor` names an MNN checkpoint
    /// directory (`pmp train predictor`, `pmp pipeline`'s `predictor/`; run here without
    /// libtorch) or `prediction_cache` names a cache file written by `pmp` for the same window,
    /// with `predictor_id` the model id that file was written for.
    #[new]
    #[pyo3(signature = (files, window=None, split=None, grid="pmp", lenient=false, off_road_terminal=false, prediction_cache=None, predictor_id=None, seed=0, predictor=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        files: Vec<PathBuf>,
        window: Option<String>,
        split: Option<String>,
        grid: &str,
        lenient: bool,
        off_road_terminal: bool,
        prediction_cache: Option<PathBuf>,
        predictor_id: Option<String>,
        seed: u64,
        predictor: Option<PathBuf>,
    ) -> PyResult<Self> {
        if files.is_empty() {
            return Err(PyValueError::new_err("files: give at least one NGSIM file"));
        }
        let mode: GridMode = grid.parse().map_err(|e| value_error("grid", e))?;
        let window = window
            .as_deref()
            .map(WindowSpec::parse)
            .transpose()
            .map_err(|e| value_error("window", e))?;
        let opts = ParseOptions { window, lenient, ..ParseOptions::default() };
        let (ds, _report) = ngsim::load_one(&files, &opts).map_err(|e| value_error("data", e))?;
        let preds = match (&prediction_cache, &predictor) {
            (Some(_), Some(_)) => {
                return Err(PyValueError::new_err(
                    "predictor and prediction_cache: give one of them, not both",
                ));
            }
            (None, Some(dir)) => {
                let mnn = NativeMnn::load(dir).map_err(|e| value_error("predictor", e))?;
                PredictionCache::build(&ds, &mnn)
                    .map_err(|e| PyRuntimeError::new_err(format!("predictions: {e}")))?
            }
            (Some(path), None) => {
                let id = predictor_id.as_deref().unwrap_or("cv");
                PredictionCache::load(path, &ds, id)
                    .map_err(|e| value_error("prediction_cache", e))?
            }
            (None, None) => PredictionCache::build(&ds, &ConstantVelocity::default())
                .map_err(|e| PyRuntimeError::new_err(format!("predictions: {e}")))?,
        };
        let scenario = Arc::new(
            Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())
                .map_err(|e| value_error("scenario", e))?,
        );
        let test = match split.as_deref() {
            None | Some("all") => None,
            Some("train") => Some(false),
            Some("test") => Some(true),
            Some(other) => {
                return Err(PyValueError::new_err(format!(
                    "split: `{other}` is none of train, test, all"
                )));
            }
        };
        let episodes: Vec<u32> = scenario
            .episodes()
            .into_iter()
            .filter(|e| test.is_none_or(|t| (e % TEST_EVERY == 0) == t))
            .collect();
        if episodes.is_empty() {
            return Err(PyValueError::new_err("the window has no episode in this split"));
        }
        let cfg = EnvConfig { mode, ..EnvConfig::default() };
        Ok(Env {
            env: RustEnv::new(Arc::clone(&scenario), cfg),
            scenario,
            episodes,
            obs: ContextGrid::new(),
            rng: rand::rngs::StdRng::seed_from_u64(seed),
            off_road_terminal,
            current: None,
        })
    }

    /// Starts an episode: `episode` (an index into [`episodes`](Self::episodes)) or one drawn
    /// from the generator (re-seeded by `seed`). Returns `(grid bytes, ego bytes, info)`.
    #[pyo3(signature = (seed=None, episode=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
        episode: Option<usize>,
    ) -> PyResult<(Bound<'py, PyBytes>, Bound<'py, PyBytes>, Bound<'py, PyDict>)> {
        if let Some(s) = seed {
            self.rng = rand::rngs::StdRng::seed_from_u64(s);
        }
        let i = match episode {
            Some(i) if i < self.episodes.len() => i,
            Some(i) => {
                return Err(PyValueError::new_err(format!(
                    "episode {i} is not in 0..{}",
                    self.episodes.len()
                )));
            }
            None => self.rng.random_range(0..self.episodes.len()),
        };
        let track = self.episodes[i];
        self.env.reset(track, &mut self.obs).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        self.current = Some((track, 0));
        let (g, e) = observation(py, &self.obs);
        Ok((g, e, self.info(py, None)?))
    }

    /// Applies action `action` (0..20) for one 0.1 s step. Returns `(grid bytes, ego bytes,
    /// reward, terminated, truncated, info)`: `truncated` when the recorded track ended (a
    /// time limit), `terminated` only with `off_road_terminal` at the first step off the road.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: usize,
    ) -> PyResult<(Bound<'py, PyBytes>, Bound<'py, PyBytes>, f64, bool, bool, Bound<'py, PyDict>)>
    {
        let a = action_of(action)?;
        if !self.env.running() {
            return Err(PyRuntimeError::new_err("no running episode: call reset first"));
        }
        let s =
            self.env.step(a, &mut self.obs).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        if let Some((_, steps)) = &mut self.current {
            *steps += 1;
        }
        let terminated = self.off_road_terminal && s.outcome.off_road;
        let truncated = s.truncated && !terminated;
        let info = self.info(py, Some(&s))?;
        if terminated {
            // The episode ends here: a fresh environment, so that the next call must reset.
            self.env = RustEnv::new(Arc::clone(&self.scenario), self.env.config().clone());
        }
        let (g, e) = observation(py, &self.obs);
        Ok((g, e, s.reward.total, terminated, truncated, info))
    }

    /// The road guard over a decision (pmp's `Env::road_guard`, what a DDQN checkpoint trained
    /// with `road_guard` drives): `action` (0..20) itself when holding it for `hold` steps and
    /// then keeping the lane keeps the ego on the road, else the same longitudinal action with
    /// the nearest lateral one that does.
    fn road_guard(&self, action: usize, hold: u32) -> PyResult<usize> {
        let a = action_of(action)?;
        if !self.env.running() {
            return Err(PyRuntimeError::new_err("no running episode: call reset first"));
        }
        Ok(self.env.road_guard(a, hold).index())
    }

    /// The id of the model whose predictions fill the future channels (`cv-h5` style for
    /// constant velocity, `mnn-…` for an MNN): what a `pmp`-written cache is keyed on.
    #[getter]
    fn predictor_id(&self) -> String {
        self.scenario.preds.model_id().to_string()
    }

    /// Episodes of the split.
    #[getter]
    fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// The window's name (`us-101:0750-0805`).
    #[getter]
    fn window(&self) -> String {
        self.scenario.ds.name.to_string()
    }

    /// Values of the grid (60 × 13 × 3) and of the ego state.
    #[getter]
    fn shapes(&self) -> ((usize, usize, usize), usize) {
        debug_assert_eq!(LEN, 60 * 13 * 3);
        ((60, 13, 3), EGO_FEATURES)
    }
}

/// The module.
#[pymodule]
fn _pmp_gym(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add("ACTIONS", Action::COUNT)?;
    m.add("CRUISE", Action::CRUISE.index())?;
    let labels: Vec<String> = (0..Action::COUNT)
        .filter_map(Action::from_index)
        .map(|a| format!("{} / {}", a.lateral.label(), a.longitudinal.label()))
        .collect();
    m.add("ACTION_LABELS", labels)?;
    m.add("EGO_FEATURES", EGO_FEATURES)?;
    Ok(())
}
