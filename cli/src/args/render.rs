//! Arguments of `pmp render`.

use std::path::PathBuf;

use clap::{Args, ValueEnum};

use super::DataArgs;

/// Which policy drives the ego.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PolicyKind {
    /// The paper's rule-based policy (plays the rule-based labels: an oracle).
    Rule,
    /// The reactive planner (present frame only).
    Reactive,
    /// The logged driver's human decisions.
    Human,
    /// The car-follower on the ego state.
    Follower,
    /// An imitation network checkpoint (`--checkpoint`).
    Imitation,
    /// A DDQN checkpoint (`--checkpoint`), greedy.
    Ddqn,
}

impl PolicyKind {
    /// The policy's name as `pmp evaluate --policy` takes it.
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Rule => "rule",
            PolicyKind::Reactive => "reactive",
            PolicyKind::Human => "human",
            PolicyKind::Follower => "follower",
            PolicyKind::Imitation => "imitation",
            PolicyKind::Ddqn => "ddqn",
        }
    }

    /// The policy in words, for titles.
    pub fn label(self) -> &'static str {
        match self {
            PolicyKind::Rule => "rule-based policy",
            PolicyKind::Reactive => "reactive planner",
            PolicyKind::Human => "human decisions",
            PolicyKind::Follower => "car-follower",
            PolicyKind::Imitation => "imitation network",
            PolicyKind::Ddqn => "DDQN (greedy)",
        }
    }
}

/// Arguments of `pmp render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// The NGSIM data to read.
    #[command(flatten)]
    pub data: DataArgs,
    /// NGSIM Vehicle_ID whose episode is played.
    #[arg(long)]
    pub vehicle: u32,
    /// Policy driving the ego.
    #[arg(long, value_enum, default_value = "rule")]
    pub policy: PolicyKind,
    /// Checkpoint directory of the imitation or DDQN policy.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// More DDQN checkpoint directories whose Q values are averaged with `--checkpoint`'s (an
    /// ensemble of runs, as `pmp evaluate --ensemble`).
    #[arg(long, env = "PMP_ENSEMBLE", value_delimiter = ',')]
    pub ensemble: Vec<PathBuf>,
    /// MNN predictor checkpoint for the future channels; constant velocity when absent.
    #[arg(long, env = "PMP_PREDICTOR")]
    pub predictor: Option<PathBuf>,
    /// Grid mode: p, pp or pmp. Default: the imitation checkpoint's mode, else pmp.
    #[arg(long)]
    pub grid: Option<String>,
    /// Output file: `.gif` for the episode, `.png` for one frame.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames per second of the GIF.
    #[arg(long, default_value_t = 10.0)]
    pub fps: f64,
    /// Keep every K-th step in the GIF.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Stop the GIF after N frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Step (0-based) drawn into a PNG; default the episode's middle step.
    #[arg(long)]
    pub frame: Option<usize>,
    /// Metres of road shown ahead of and behind the ego.
    #[arg(long, default_value_t = 60.0)]
    pub view: f64,
    /// Image width, pixels.
    #[arg(long, default_value_t = 1000)]
    pub width: u32,
    /// Directory of the prediction cache (MNN predictions). Default: `cache` next to `--out`;
    /// constant-velocity predictions are computed in memory unless this is given.
    #[arg(long, env = "PMP_CACHE")]
    pub cache: Option<PathBuf>,
}
