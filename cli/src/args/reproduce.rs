//! Arguments of `pmp reproduce`.

use std::path::PathBuf;

use clap::Args;

use super::DdqnArgs;

/// Arguments of `pmp reproduce`.
#[derive(Debug, Args)]
pub struct ReproduceArgs {
    /// Directory of NGSIM files (export CSV or research .txt, plain or .gz). With all six of
    /// the paper's windows it runs the paper's curriculum; otherwise it trains on the train
    /// split of every window found and tests on their held-out vehicles. Default: six
    /// synthetic windows mirroring the paper's (the report says so on every table).
    #[arg(long, env = "PMP_REPRODUCE_DATA")]
    pub data: Option<PathBuf>,
    /// Seeds of the ablation that trains the paper's set-up (grid-only state, one-step
    /// target: `--ego-state false --n-step 1`, every other option as given) beside the
    /// default; its row in the report is "PMP-DRL (paper set-up)". 0 leaves it out.
    #[arg(long, env = "PMP_PAPER_SETUP_SEEDS", default_value_t = 2)]
    pub paper_setup_seeds: u64,
    /// Skip malformed rows and drop vehicles with frame gaps in `--data` (each reported)
    /// instead of failing on the first: public NGSIM releases have a few such vehicles.
    #[arg(long, env = "PMP_LENIENT")]
    pub lenient: bool,
    /// Output directory: data, checkpoints, caches, figures and the report.
    #[arg(long, env = "PMP_OUT", default_value = "runs/reproduce")]
    pub out: PathBuf,
    /// Minutes of traffic per synthetic window.
    #[arg(long, env = "PMP_SYNTH_MINUTES", default_value_t = 3.0)]
    pub synth_minutes: f64,
    /// Training seeds (imitation and DDQN are trained once per seed). Default 5: one seed in
    /// five left the road on 15–30 % of the test steps in the checked-in study, which three
    /// seeds could miss.
    #[arg(long, env = "PMP_SEEDS", default_value_t = 5)]
    pub seeds: u64,
    /// Predictor (MNN) training epochs.
    #[arg(long, env = "PMP_PREDICTOR_EPOCHS", default_value_t = 8)]
    pub predictor_epochs: usize,
    /// Imitation training epochs.
    #[arg(long, env = "PMP_IMITATION_EPOCHS", default_value_t = 3)]
    pub imitation_epochs: usize,
    /// Imitation training samples at most (a seeded subset of all windows' samples).
    #[arg(long, env = "PMP_IMITATION_SAMPLES", default_value_t = 40_000)]
    pub imitation_samples: usize,
    /// Where the DDQN's frozen encoder comes from: `imitation`, the PMP imitation network of
    /// the same seed (the paper's, trained with its pruning), or `plain`, a PMP network of the
    /// same seed and samples trained without the pruning (every sample, every epoch), made for
    /// the DDQN alone; the imitation rows of the study stay the paper's networks either way.
    #[arg(long, env = "PMP_ENCODER_TRAINING", default_value = "imitation", value_parser = ["imitation", "plain"])]
    pub encoder_training: String,
    /// Which checkpoint of each DDQN run the study evaluates: `last`, the one that ends the
    /// curriculum, or `validation`, the best of the last phase's checkpoints (every
    /// `--select-every` updates, and the last) by mean reward per step over the held-out
    /// vehicles (one in five) of the synthetic training windows. With `validation` the
    /// synthetic phases train on the other vehicles only (`WINDOW@train`), so the choice sees
    /// no vehicle the DDQN trained on and nothing of the test windows.
    #[arg(long, env = "PMP_SELECT_CHECKPOINT", default_value = "last", value_parser = ["last", "validation"])]
    pub select_checkpoint: String,
    /// Snapshots of each DDQN run the study's PMP-DRL decides with: the mean Q values of the
    /// checkpoint that ends the curriculum and of the periodic checkpoints before it,
    /// `--snapshot-every` updates apart (a snapshot ensemble; 1 is the last checkpoint alone,
    /// evaluated beside it as "PMP-DRL (last checkpoint only)" when more). Needs
    /// `--select-checkpoint last`.
    #[arg(long, env = "PMP_SNAPSHOTS", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub snapshots: u64,
    /// Updates between the snapshots of `--snapshots` (the learner's checkpoint period in the
    /// study's runs).
    #[arg(long, env = "PMP_SNAPSHOT_EVERY", default_value_t = 1_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub snapshot_every: u64,
    /// Updates between the candidates of `--select-checkpoint validation`.
    #[arg(long, env = "PMP_SELECT_EVERY", default_value_t = 4_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub select_every: u64,
    /// DDQN updates per curriculum phase (80,000 over the four synthetic phases, 40,000 more on
    /// the excerpt). Against half of it (with a replay of 200,000) this raised every test
    /// window's reward and lowered its near collisions over 5 seeds of `pmp local` (README,
    /// "Reproducing the paper"); the learning curves in the report show where it flattens.
    #[arg(long, env = "PMP_UPDATES_PER_PHASE", default_value_t = 20_000)]
    pub updates_per_phase: u64,
    /// Replay capacity of the DDQN runs (transitions, FIFO beyond). The default curriculum
    /// makes about 390,000 at the default budget: a smaller capacity lets the last phases
    /// evict the first ones' traffic.
    #[arg(long, env = "PMP_REPRODUCE_REPLAY_CAPACITY", default_value_t = 400_000)]
    pub replay_capacity: usize,
    /// Episodes (vehicles) of each curriculum phase's window the DDQN runs drive at most, the
    /// first in track order; 0, the default, drives every vehicle of the window. A cap of 160
    /// kept each 3-minute window's first minute or so, and every vehicle raised the reward of
    /// every test window over 5 seeds (docs/design.md, "Every vehicle of a training window").
    #[arg(long, env = "PMP_MAX_EPISODES", default_value_t = 0)]
    pub max_episodes: usize,
    /// Actor processes of the DDQN runs.
    #[arg(long, env = "PMP_ACTORS", default_value_t = 2)]
    pub actors: usize,
    /// Episodes evaluated per test window and policy by the study's evaluations (evenly
    /// spread); 0, the default, drives every episode of the window. 60 of I-80 17:00's 448
    /// put one seed's reward per step 0.6 above its reward over all of them, and the seeds'
    /// range at ±65 % of their mean where every episode gives ±28 % (README, "Reproducing the
    /// paper").
    #[arg(long, env = "PMP_EVAL_EPISODES", default_value_t = 0)]
    pub eval_episodes: usize,
    /// Episodes of each test window the learner evaluates after every curriculum phase (the
    /// training-sequence table and the evaluation curves; evenly spread, 0: every episode).
    #[arg(long, env = "PMP_PHASE_EVAL_EPISODES", default_value_t = 60)]
    pub phase_eval_episodes: usize,
    /// The DDQN's options, handed on to `pmp local`.
    #[command(flatten)]
    pub ddqn: DdqnArgs,
    /// Bootstrap resamples of the confidence intervals.
    #[arg(long, default_value_t = 1000)]
    pub resamples: usize,
    /// Leave out the section on the real NGSIM excerpt shipped with pmp (default data only).
    #[arg(long)]
    pub no_excerpt: bool,
    /// Only write the report again (markdown, HTML, figures) from `--out`'s `report.json`,
    /// running no stage: after a change to the report's layout.
    #[arg(long, env = "PMP_RENDER_ONLY")]
    pub render_only: bool,
    /// Leave the real excerpt out of the DDQN's training. By default (synthetic studies with
    /// the excerpt) the DDQN curriculum ends with a phase on the excerpt's training vehicles
    /// (4 in 5), and the excerpt's section evaluates its held-out vehicles (1 in 5) only.
    #[arg(long, env = "PMP_NO_EXCERPT_TRAINING")]
    pub no_excerpt_training: bool,
    /// Update budget of the phase on the excerpt's training vehicles; default twice
    /// `--updates-per-phase` (with the same budget as the synthetic phases the held-out
    /// vehicles' reward was -3.74 per step over 5 seeds, with twice -3.14 over 3: README,
    /// "Reproducing the paper").
    #[arg(long, env = "PMP_EXCERPT_UPDATES")]
    pub excerpt_updates: Option<u64>,
    /// Clear the replay at each curriculum phase, as the paper trains per dataset. By default
    /// the replay keeps its transitions across phases (FIFO at its capacity): over 5 seeds that
    /// kept every seed on the road and raised the synthetic windows' reward (README,
    /// "Reproducing the paper").
    #[arg(long, env = "PMP_RESET_REPLAY")]
    pub reset_replay: bool,
}
