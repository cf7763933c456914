//! Arguments of `pmp pipeline`.

use std::path::PathBuf;

use clap::Args;

use super::DataArgs;

/// Arguments of `pmp pipeline`.
#[derive(Debug, Args)]
pub struct PipelineArgs {
    /// The NGSIM data to read.
    #[command(flatten)]
    pub data: DataArgs,
    /// Output directory: checkpoints, cache and reports.
    #[arg(long, env = "PMP_OUT", default_value = "runs/default")]
    pub out: PathBuf,
    /// Predictor training epochs.
    #[arg(long, env = "PMP_PREDICTOR_EPOCHS", default_value_t = 10)]
    pub predictor_epochs: usize,
    /// Imitation training epochs.
    #[arg(long, env = "PMP_IMITATION_EPOCHS", default_value_t = 3)]
    pub imitation_epochs: usize,
    /// DDQN environment steps.
    #[arg(long, env = "PMP_ENV_STEPS", default_value_t = 120_000)]
    pub env_steps: u64,
    /// Episodes the learned policies are evaluated on (every k-th episode of the window).
    #[arg(long, env = "PMP_EVAL_EPISODES", default_value_t = 40)]
    pub eval_episodes: usize,
    /// Random seed.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
}
