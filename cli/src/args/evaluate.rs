//! Arguments of `pmp evaluate`.

use std::path::PathBuf;

use clap::Args;

use super::SourceArgs;

/// Arguments of `pmp evaluate`.
#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// Policy: rule, reactive, human, follower (the car-follower on the ego state), imitation or ddqn.
    #[arg(long, env = "PMP_POLICY")]
    pub policy: String,
    /// Checkpoint directory of a learned policy.
    #[arg(long, env = "PMP_CHECKPOINT")]
    pub checkpoint: Option<PathBuf>,
    /// More DDQN checkpoint directories (repeat the flag, or commas in the variable) whose Q
    /// values are averaged with `--checkpoint`'s at each decision: an ensemble of runs.
    #[arg(long, env = "PMP_ENSEMBLE", value_delimiter = ',')]
    pub ensemble: Vec<PathBuf>,
    /// The data, predictor and prediction cache.
    #[command(flatten)]
    pub source: SourceArgs,
    /// Grid mode of the environment: p, pp or pmp (default: the imitation checkpoint's, else
    /// pmp).
    #[arg(long, env = "PMP_GRID")]
    pub grid: Option<String>,
    /// Episodes: all, or the train or test split (one vehicle in five held out).
    #[arg(long, env = "PMP_SPLIT", default_value = "all")]
    pub split: String,
    /// Evaluate at most this many episodes, evenly spread (0: all).
    #[arg(long, env = "PMP_EVAL_EPISODES", default_value_t = 0)]
    pub episodes: usize,
    /// Bootstrap resamples of the confidence intervals.
    #[arg(long, default_value_t = 1000)]
    pub resamples: usize,
    /// Seed of the bootstrap.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Also write one JSON line per episode to this file (vehicle id, steps, off-road, jerk and
    /// near-collision steps, reward and its terms), worst reward first: the episodes to look
    /// at with `pmp render --vehicle`.
    #[arg(long, env = "PMP_EPISODES_OUT")]
    pub episodes_out: Option<PathBuf>,
    /// A DDQN policy's comfort margin instead of its checkpoint's (`DdqnConfig::comfort_margin`:
    /// near ties broken toward a decision that is not a jerk; 0 is the plain argmax).
    #[arg(long, env = "PMP_COMFORT_MARGIN", value_parser = parse_margin)]
    pub comfort_margin: Option<f32>,
    /// Switch a DDQN policy's road guard on or off instead of taking its checkpoint's
    /// (`DdqnConfig::road_guard`: decisions that would leave the road are replaced by the
    /// nearest lateral decision that stays on; `true` or `false`).
    #[arg(long, env = "PMP_ROAD_GUARD", action = clap::ArgAction::Set)]
    pub road_guard: Option<bool>,
}

fn parse_margin(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("expected a finite number at least 0, got `{s}`")),
    }
}
