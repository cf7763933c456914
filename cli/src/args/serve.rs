//! Arguments of `pmp learner` and `pmp actor`.

use std::path::{Path, PathBuf};

use clap::Args;

use super::{DdqnArgs, SourceArgs};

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
    /// Where scenarios come from.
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
    /// Episodes per phase at most, the first in track order (overrides the curriculum's; 0:
    /// every episode).
    #[arg(long, env = "PMP_MAX_EPISODES")]
    pub max_episodes: Option<usize>,
    /// Episodes evaluated per test dataset after each phase (0: every episode).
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
    /// The DDQN's options.
    #[command(flatten)]
    pub ddqn: DdqnArgs,
    /// Environment steps of the ε decay (per actor).
    #[arg(long, env = "PMP_EPSILON_DECAY_STEPS", default_value_t = 50_000)]
    pub epsilon_decay_steps: u64,
    /// Updates between weight publications.
    #[arg(long, env = "PMP_PUBLISH_EVERY", default_value_t = 50)]
    pub publish_every: u64,
    /// Updates between periodic checkpoints.
    #[arg(long, env = "PMP_CHECKPOINT_EVERY", default_value_t = 1000)]
    pub checkpoint_every: u64,
    /// Periodic checkpoints kept: older ones are deleted as new ones are written (the
    /// checkpoints that end a phase are always kept). Under `pmp local` set it by the
    /// environment variable, which the learner process inherits.
    #[arg(long, env = "PMP_KEEP_CHECKPOINTS", default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..))]
    pub keep_checkpoints: u64,
    /// Exit once the curriculum is done and evaluated (default: keep serving checkpoints).
    #[arg(long, env = "PMP_EXIT_WHEN_DONE")]
    pub exit_when_done: bool,
    /// Token table: `ROLE TOKEN` lines (roles reader, actor, admin; SECURITY.md). When set,
    /// every call but health and reflection needs a token of a role that may make it.
    #[arg(long, env = "PMP_AUTH_TOKENS")]
    pub auth_tokens: Option<PathBuf>,
    /// Create the --auth-tokens table when it does not exist: a random token for each role
    /// (admin, actor, reader), and beside it `admin.token`, `actor.token`, `reader.token` for
    /// clients' --token-file (owner-only files). An existing table is kept. Made for
    /// containers that share the table on a volume (compose.yaml).
    #[arg(long, env = "PMP_AUTH_INIT", requires = "auth_tokens")]
    pub auth_init: bool,
    /// TLS of the server.
    #[command(flatten)]
    pub tls: TlsArgs,
    /// Start afresh even when --out holds a training checkpoint (by default the learner
    /// resumes from the newest one: weights, optimizer, update count, curriculum, leases).
    #[arg(long, env = "PMP_FRESH")]
    pub fresh: bool,
    /// Seed of the head, the encoder (when random) and exploration.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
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
    /// Where scenarios come from.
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

/// A server's TLS certificate and key (`pmp replay`, `pmp learner`; SECURITY.md).
#[derive(Debug, Clone, Default, Args)]
pub struct TlsArgs {
    /// TLS certificate chain (PEM, leaf first): with --tls-key the server speaks TLS only and
    /// clients use `https://` addresses (with --tls-ca when the CA is not a system root).
    #[arg(long, env = "PMP_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM: PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "PMP_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: the CA (PEM) whose certificates clients must show (--tls-client-cert);
    /// a client without one is turned away at the handshake.
    #[arg(long, env = "PMP_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// Create a development CA and certificates (as `pmp certs`) in the directory of
    /// --tls-cert when it has none: --tls-cert and --tls-key must then be that directory's
    /// `server.pem` and `server.key`, and its `ca.pem` is the CA clients need (--tls-ca). An
    /// existing set is kept; servers that start together share one set. Made for containers
    /// that share the directory on a volume (compose.yaml).
    #[arg(long, env = "PMP_TLS_INIT", requires = "tls_cert")]
    pub tls_init: bool,
    /// With --tls-init: the host names and IP addresses of the server certificate,
    /// comma-separated.
    #[arg(
        long,
        env = "PMP_TLS_INIT_HOSTS",
        value_delimiter = ',',
        default_values_t = pmp_proto::certs::default_hosts()
    )]
    pub tls_init_hosts: Vec<String>,
}

impl TlsArgs {
    /// `--tls-init`: the development set in the directory of --tls-cert, unless it is there.
    pub fn init(&self) -> anyhow::Result<()> {
        use pmp_proto::certs::{SERVER_CERT, SERVER_KEY};
        let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) else {
            anyhow::bail!("--tls-init needs --tls-cert and --tls-key");
        };
        let dir = cert.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
        if cert.file_name() != Some(SERVER_CERT.as_ref()) || key != &dir.join(SERVER_KEY) {
            anyhow::bail!(
                "--tls-init writes DIR/{SERVER_CERT} and DIR/{SERVER_KEY}: --tls-cert {} and --tls-key {} are not such a pair",
                cert.display(),
                key.display()
            );
        }
        crate::plain::make_certificates(dir, &self.tls_init_hosts, pmp_proto::certs::DEFAULT_DAYS)
    }
}
