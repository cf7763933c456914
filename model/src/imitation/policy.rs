//! The model as a [`Policy`] for evaluation: [`ImitationPolicy`].

use std::sync::Arc;

use pmp_common::action::Action;
use pmp_common::env::{Env, EnvConfig};
use pmp_common::grid::{ContextGrid, GridGeometry};
use pmp_common::policy::Policy;

use super::ImitationModel;
use crate::{Error, Result};

/// An [`ImitationModel`] as a [`Policy`] for evaluation: at each step it rebuilds the
/// environment's current observation (`env.observe`) and plays the network's argmax action.
/// The environment must build grids in the model's grid mode and geometry
/// ([`ImitationPolicy::check_env`]; `act` warns once when they differ).
#[derive(Debug)]
pub struct ImitationPolicy {
    model: Arc<ImitationModel>,
    grid: ContextGrid,
    name: String,
    warned: bool,
}

impl ImitationPolicy {
    /// A policy playing `model`, named `imitation-<mode>` (e.g. `imitation-pmp`).
    pub fn new(model: Arc<ImitationModel>) -> ImitationPolicy {
        let name = format!("imitation-{}", model.config().grid_mode);
        ImitationPolicy { model, grid: ContextGrid::new(), name, warned: false }
    }

    /// Renames the policy (for reports).
    pub fn with_name(mut self, name: impl Into<String>) -> ImitationPolicy {
        self.name = name.into();
        self
    }

    /// The model.
    pub fn model(&self) -> &Arc<ImitationModel> {
        &self.model
    }

    /// Checks that an environment configuration builds the grids the model was trained on.
    pub fn check_env(&self, cfg: &EnvConfig) -> Result<()> {
        let m = self.model.config();
        if cfg.mode != m.grid_mode || !same_geometry(&cfg.grid, &m.grid) {
            return Err(Error::invalid(
                "imitation policy",
                format!(
                    "the environment builds {} grids with {:?}; the model was trained on {} grids with {:?}",
                    cfg.mode, cfg.grid, m.grid_mode, m.grid
                ),
            ));
        }
        Ok(())
    }
}

/// Whether two geometries agree to 1e-9 relative (a geometry read back from JSON may differ
/// from the one written in the last bit).
pub(super) fn same_geometry(a: &GridGeometry, b: &GridGeometry) -> bool {
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * x.abs().max(y.abs());
    close(a.row_length_m, b.row_length_m) && close(a.lane_width_m, b.lane_width_m)
}

impl Policy for ImitationPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn act(&mut self, env: &Env) -> Action {
        if !self.warned
            && let Err(e) = self.check_env(env.config())
        {
            tracing::warn!(error = %e, "imitation policy");
            self.warned = true;
        }
        env.observe(&mut self.grid);
        self.model.act(&self.grid)
    }
}
