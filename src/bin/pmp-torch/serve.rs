//! `pmp learner` and `pmp actor`: the two services that run networks.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use pmp_actor::ActorConfig;
use pmp_learner::coordinator::CurriculumConfig;
use pmp_learner::local::EncoderSource;
use pmp_learner::service::{self, LearnerConfig};
use pmp_model::data::DataSource;

use crate::train::DataArgs;

/// Where scenarios come from (shared by the learner and the actors).
#[derive(Debug, Args, Clone)]
pub struct SourceArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Predictor (MNN) checkpoint for the future channels; constant velocity when absent.
    #[arg(long, env = "PMP_PREDICTOR")]
    pub predictor: Option<PathBuf>,
    /// Directory of the prediction cache.
    #[arg(long, env = "PMP_CACHE", default_value = "runs/cache")]
    pub cache: PathBuf,
}

impl SourceArgs {
    fn source(&self) -> Arc<DataSource> {
        Arc::new(self.data.source(self.predictor.clone(), self.cache.clone()))
    }
}

/// Arguments of `pmp learner` (defaults: [`LearnerConfig`]'s).
#[derive(Debug, Args)]
pub struct LearnerArgs {
    /// gRPC listen address (port 0 picks one; the bound address is printed). Loopback by
    /// default: `0.0.0.0:50052` serves other machines.
    #[arg(long, env = "PMP_LISTEN", default_value = "127.0.0.1:50052")]
    pub listen: String,
    /// Prometheus endpoint address; `off` disables it.
    #[arg(long, env = "PMP_METRICS_LISTEN", default_value = "127.0.0.1:9102")]
    pub metrics_listen: String,
    /// Replay server.
    #[arg(long, env = "PMP_REPLAY_ADDR", default_value = "http://127.0.0.1:50051")]
    pub replay: String,
    /// Output directory (checkpoints under `checkpoints/`).
    #[arg(long, env = "PMP_OUT", default_value = "runs/learner")]
    pub out: PathBuf,
    #[command(flatten)]
    pub source: SourceArgs,
    /// Imitation checkpoint whose encoder is frozen into the DDQN; random when absent.
    #[arg(long, env = "PMP_IMITATION")]
    pub imitation: Option<PathBuf>,
    /// Curriculum: `default` (train split of the data's window, test split held out),
    /// `paper` (the four NGSIM windows of docs/design.md), or a JSON file of CurriculumConfig.
    #[arg(long, env = "PMP_CURRICULUM", default_value = "default")]
    pub curriculum: String,
    /// Update budget of each phase (overrides the curriculum's).
    #[arg(long, env = "PMP_UPDATES_PER_PHASE")]
    pub updates_per_phase: Option<u64>,
    /// Passes over each phase's episodes (overrides the curriculum's).
    #[arg(long, env = "PMP_PASSES")]
    pub passes: Option<u32>,
    /// Episodes per phase at most (overrides the curriculum's).
    #[arg(long, env = "PMP_MAX_EPISODES")]
    pub max_episodes: Option<usize>,
    /// Episodes evaluated per test dataset after each phase.
    #[arg(long, env = "PMP_EVAL_EPISODES", default_value_t = 40)]
    pub eval_episodes: usize,
    /// Seconds before an uncompleted lease returns to the pool.
    #[arg(long, env = "PMP_LEASE_TIMEOUT_S", default_value_t = 300.0)]
    pub lease_timeout_s: f64,
    /// Actors expected (Ape-X ε spread).
    #[arg(long, env = "PMP_EXPECTED_ACTORS", default_value_t = 4)]
    pub expected_actors: usize,
    /// Transitions per update.
    #[arg(long, env = "PMP_BATCH_SIZE", default_value_t = 256)]
    pub batch_size: usize,
    /// Replay size before the first update.
    #[arg(long, env = "PMP_MIN_REPLAY", default_value_t = 2_000)]
    pub min_replay: usize,
    #[command(flatten)]
    pub ddqn: crate::ddqn_args::DdqnArgs,
    /// Environment steps of the ε decay (per actor).
    #[arg(long, env = "PMP_EPSILON_DECAY_STEPS", default_value_t = 50_000)]
    pub epsilon_decay_steps: u64,
    /// Updates between weight publications.
    #[arg(long, env = "PMP_PUBLISH_EVERY", default_value_t = 50)]
    pub publish_every: u64,
    /// Updates between periodic checkpoints.
    #[arg(long, env = "PMP_CHECKPOINT_EVERY", default_value_t = 1000)]
    pub checkpoint_every: u64,
    /// Exit once the curriculum is done and evaluated (default: keep serving checkpoints).
    #[arg(long, env = "PMP_EXIT_WHEN_DONE")]
    pub exit_when_done: bool,
    /// Token table: `ROLE TOKEN` lines (roles reader, actor, admin; SECURITY.md). When set,
    /// every call but health and reflection needs a token of a role that may make it.
    #[arg(long, env = "PMP_AUTH_TOKENS")]
    pub auth_tokens: Option<PathBuf>,
    /// Start afresh even when --out holds a training checkpoint (by default the learner
    /// resumes from the newest one: weights, optimizer, update count, curriculum, leases).
    #[arg(long, env = "PMP_FRESH")]
    pub fresh: bool,
    /// Seed of the head, the encoder (when random) and exploration.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
}

fn curriculum(args: &LearnerArgs) -> anyhow::Result<CurriculumConfig> {
    let mut c = match args.curriculum.as_str() {
        "default" => CurriculumConfig::default(),
        "paper" => CurriculumConfig::paper(20_000),
        file => {
            let text = std::fs::read_to_string(file)
                .with_context(|| format!("reading curriculum {file}"))?;
            serde_json::from_str(&text).with_context(|| format!("curriculum {file}"))?
        }
    };
    for p in &mut c.phases {
        if let Some(u) = args.updates_per_phase {
            p.updates = u;
        }
        if let Some(n) = args.passes {
            p.passes = n;
        }
        if args.max_episodes.is_some() {
            p.max_episodes = args.max_episodes;
        }
    }
    c.eval_episodes = args.eval_episodes;
    c.lease_timeout_s = args.lease_timeout_s;
    Ok(c)
}

/// Runs the learner until a signal (or the end of the curriculum with `--exit-when-done`).
pub fn learner(args: LearnerArgs) -> anyhow::Result<()> {
    let mut cfg = LearnerConfig {
        listen: args.listen.clone(),
        metrics_listen: (args.metrics_listen != "off").then(|| args.metrics_listen.clone()),
        replay: args.replay.clone(),
        out: args.out.clone(),
        curriculum: curriculum(&args)?,
        expected_actors: args.expected_actors,
        publish_every: args.publish_every,
        checkpoint_every: args.checkpoint_every,
        exit_when_done: args.exit_when_done,
        resume: !args.fresh,
        auth_tokens: args.auth_tokens.clone(),
        ..LearnerConfig::default()
    };
    cfg.ddqn.batch_size = args.batch_size;
    cfg.ddqn.lr = args.ddqn.lr;
    cfg.ddqn.target_update_period = args.ddqn.target_update_period;
    cfg.ddqn.min_replay = args.min_replay;
    cfg.ddqn.n_step = args.ddqn.n_step;
    cfg.ddqn.gamma = args.ddqn.gamma;
    cfg.ddqn.decision_period = args.ddqn.decision_period;
    cfg.ddqn.ego_state = args.ddqn.ego_state;
    cfg.ddqn.epsilon.demonstrations = args.ddqn.demonstrations;
    cfg.ddqn.off_road_terminal = args.ddqn.off_road_terminal;
    cfg.ddqn.jerk_price = args.ddqn.jerk_price;
    cfg.ddqn.off_road_recover = args.ddqn.off_road_recover;
    cfg.ddqn.comfort_margin = args.ddqn.comfort_margin;
    cfg.ddqn.backend = match args.ddqn.head_backend.as_str() {
        "libtorch" => pmp_model::ddqn::HeadBackend::Libtorch,
        _ => pmp_model::ddqn::HeadBackend::Native,
    };
    anyhow::ensure!(args.ddqn.learner_threads >= 1, "--learner-threads must be at least 1");
    cfg.threads = args.ddqn.learner_threads;
    cfg.ddqn.seed = args.seed;
    cfg.ddqn.epsilon.decay_steps = args.epsilon_decay_steps;
    let encoder = match &args.imitation {
        Some(p) => EncoderSource::Checkpoint(p.clone()),
        None => EncoderSource::Random { seed: args.seed },
    };
    let data = args.source.source();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async move {
        let h = service::spawn(cfg, data, encoder, true).await?;
        println!(
            "pmp learner listening on {} (metrics {})",
            h.addr,
            h.metrics_addr.map_or_else(|| "off".to_string(), |a| a.to_string())
        );
        h.wait().await?;
        anyhow::Ok(())
    })
}

/// Arguments of `pmp actor`.
#[derive(Debug, Args)]
pub struct ActorArgs {
    /// Actor id (default: HOSTNAME-PID).
    #[arg(long, env = "PMP_ACTOR_ID")]
    pub id: Option<String>,
    /// Replay server.
    #[arg(long, env = "PMP_REPLAY_ADDR", default_value = "http://127.0.0.1:50051")]
    pub replay: String,
    /// Learner.
    #[arg(long, env = "PMP_LEARNER_ADDR", default_value = "http://127.0.0.1:50052")]
    pub learner: String,
    /// Environments stepped together (one batched forward pass per step).
    #[arg(long, env = "PMP_ENVS", default_value_t = 16)]
    pub envs: usize,
    /// Prometheus endpoint address; `off` disables it.
    #[arg(long, env = "PMP_METRICS_LISTEN", default_value = "off")]
    pub metrics_listen: String,
    #[command(flatten)]
    pub source: SourceArgs,
    /// Stop after this many environment steps.
    #[arg(long, env = "PMP_MAX_ENV_STEPS")]
    pub max_env_steps: Option<u64>,
    /// Seed of exploration.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
    /// Print the final report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs an actor until the curriculum ends, its budget is spent, or a signal.
pub fn actor(args: ActorArgs) -> anyhow::Result<()> {
    let cfg = ActorConfig {
        id: args.id.clone().unwrap_or_else(pmp_actor::default_id),
        replay: args.replay.clone(),
        learner: args.learner.clone(),
        envs: args.envs,
        metrics_listen: (args.metrics_listen != "off").then(|| args.metrics_listen.clone()),
        max_env_steps: args.max_env_steps,
        seed: args.seed,
        ..ActorConfig::default()
    };
    let data = args.source.source();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let report = rt.block_on(async move {
        let h = pmp_actor::spawn(cfg, data, true).await?;
        if let Some(a) = h.metrics_addr {
            println!("pmp actor metrics on {a}");
        }
        anyhow::Ok(h.wait().await?)
    })?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "actor {}: {} env steps, {} episodes, {} transitions acknowledged, {} weights versions applied (last {}), mean policy lag {:.1}, stopped by {}",
            report.index,
            report.env_steps,
            report.episodes,
            report.transitions_acked,
            report.weights_applied,
            report.final_version,
            report.mean_policy_lag,
            report.stopped_by
        );
    }
    Ok(())
}
