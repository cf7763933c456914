//! Arguments of `pmp train …` and `pmp eval …`.

use std::path::PathBuf;

use clap::{Args, Subcommand};

use super::{DataArgs, SourceArgs};

/// Default ε decay of `pmp train ddqn` (and the pipeline), environment steps.
pub const EPSILON_DECAY_STEPS: u64 = 15_000;
/// Default replay warm-up of `pmp train ddqn` (and the pipeline), transitions.
pub const MIN_REPLAY: usize = 2_000;

/// `pmp train …`.
#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// Train the Memory Neuron Network trajectory predictor.
    Predictor(PredictorArgs),
    /// Train the imitation network (its encoder becomes the DDQN's state encoder).
    Imitation(ImitationArgs),
    /// Train a DDQN in one process: actor, replay and learner threads joined by in-memory
    /// channels (`pmp local` runs the same as separate services).
    Ddqn(LocalArgs),
}

/// Arguments of `pmp train predictor`.
#[derive(Debug, Args, Clone)]
pub struct PredictorArgs {
    /// The NGSIM data to read.
    #[command(flatten)]
    pub data: DataArgs,
    /// Checkpoint directory to write.
    #[arg(long, env = "PMP_PREDICTOR_OUT", default_value = "runs/default/predictor")]
    pub out: PathBuf,
    /// Training epochs (default: MnnConfig's).
    #[arg(long, env = "PMP_PREDICTOR_EPOCHS")]
    pub epochs: Option<usize>,
    /// Random seed.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
}

/// Arguments of `pmp train imitation`.
#[derive(Debug, Args)]
pub struct ImitationArgs {
    /// The NGSIM data to read.
    #[command(flatten)]
    pub data: DataArgs,
    /// Predictor checkpoint for the future channels; constant velocity when absent.
    #[arg(long, env = "PMP_PREDICTOR")]
    pub predictor: Option<PathBuf>,
    /// Grid mode: p (present), pp (past + present) or pmp (past + predicted future).
    #[arg(long, env = "PMP_GRID", default_value = "pmp")]
    pub grid: String,
    /// Labels to imitate: rule (the paper's) or human.
    #[arg(long, env = "PMP_LABELS", default_value = "rule")]
    pub labels: String,
    /// Checkpoint directory to write.
    #[arg(long, env = "PMP_IMITATION_OUT", default_value = "runs/default/imitation")]
    pub out: PathBuf,
    /// Training epochs (default: ImitationConfig's).
    #[arg(long, env = "PMP_IMITATION_EPOCHS")]
    pub epochs: Option<usize>,
    /// Random seed.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
    /// Directory of the prediction cache.
    #[arg(long, env = "PMP_CACHE", default_value = "runs/default/cache")]
    pub cache: PathBuf,
}

/// Arguments of `pmp eval predictor`.
#[derive(Debug, Args)]
pub struct EvalPredictorArgs {
    /// Predictor checkpoint.
    #[arg(long, env = "PMP_PREDICTOR")]
    pub model: PathBuf,
    /// The NGSIM data to read.
    #[command(flatten)]
    pub data: DataArgs,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `pmp eval encoder`.
#[derive(Debug, Args)]
pub struct EvalEncoderArgs {
    /// Imitation checkpoint whose encoder is probed.
    #[arg(long, env = "PMP_IMITATION")]
    pub model: PathBuf,
    /// Where scenarios come from.
    #[command(flatten)]
    pub source: SourceArgs,
    /// Samples drawn from the window (split 80 / 20 by vehicle).
    #[arg(long, env = "PMP_PROBE_SAMPLES", default_value_t = 20_000)]
    pub samples: usize,
    /// Seed of the draw and the split.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `pmp train ddqn`.
#[derive(Debug, Args)]
pub struct LocalArgs {
    /// The NGSIM data to read.
    #[command(flatten)]
    pub data: DataArgs,
    /// Imitation checkpoint whose encoder is frozen into the DDQN; a random encoder if absent.
    #[arg(long, env = "PMP_IMITATION")]
    pub imitation: Option<PathBuf>,
    /// Predictor checkpoint for the future channels; constant velocity when absent.
    #[arg(long, env = "PMP_PREDICTOR")]
    pub predictor: Option<PathBuf>,
    /// Actor threads.
    #[arg(long, env = "PMP_ACTORS", default_value_t = 2)]
    pub actors: usize,
    /// Environment steps to collect (all actors).
    #[arg(long, env = "PMP_ENV_STEPS", default_value_t = 120_000)]
    pub env_steps: u64,
    /// Environment steps of the ε decay (an eighth of the default budget: the rest learns
    /// from mostly greedy data, as the learning measurements did, README "Learning").
    #[arg(long, env = "PMP_EPSILON_DECAY_STEPS", default_value_t = EPSILON_DECAY_STEPS)]
    pub epsilon_decay_steps: u64,
    /// Transitions before the first update.
    #[arg(long, env = "PMP_MIN_REPLAY", default_value_t = MIN_REPLAY)]
    pub min_replay: usize,
    /// Checkpoint directory to write.
    #[arg(long, env = "PMP_DDQN_OUT", default_value = "runs/default/ddqn")]
    pub out: PathBuf,
    /// Directory of the TensorBoard event files of the run (loss, mean Q, mean return, ε,
    /// throughput and policy lag at the update count); default `tensorboard` beside `--out`.
    /// `tensorboard --logdir` it.
    #[arg(long, env = "PMP_TENSORBOARD")]
    pub tensorboard: Option<PathBuf>,
    /// Directory of the prediction cache.
    #[arg(long, env = "PMP_CACHE", default_value = "runs/default/cache")]
    pub cache: PathBuf,
    /// Random seed.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
}
