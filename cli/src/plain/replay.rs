//! `pmp replay`: runs the replay server until SIGTERM or Ctrl-C.

use std::path::PathBuf;

use clap::Args;
use pmp_replay::limiter::RateLimiterConfig;
use pmp_replay::server::{self, ReplayConfig};
use pmp_replay::store::SamplerKind;
use pmp_replay::wal::WalSync;

/// Arguments of `pmp replay` (defaults: [`ReplayConfig`]'s).
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// gRPC listen address (port 0 picks a free port, printed at start). Loopback by
    /// default: `0.0.0.0:50051` serves other machines.
    #[arg(long, env = "PMP_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// Prometheus endpoint address (`/metrics`); `off` disables it.
    #[arg(long, env = "PMP_METRICS_LISTEN", default_value = "127.0.0.1:9101")]
    pub metrics_listen: String,
    /// Maximum live transitions (FIFO eviction beyond).
    #[arg(long, env = "PMP_REPLAY_CAPACITY", default_value_t = 1_000_000)]
    pub capacity: usize,
    /// Sampler: uniform or prioritized.
    #[arg(long, env = "PMP_REPLAY_SAMPLER", default_value = "uniform")]
    pub sampler: SamplerKind,
    /// α of prioritized sampling.
    #[arg(long, env = "PMP_REPLAY_PRIORITY_EXPONENT", default_value_t = 0.6)]
    pub priority_exponent: f64,
    /// Samples per inserted item the rate limiter holds (0: no ratio).
    #[arg(long, env = "PMP_REPLAY_SAMPLES_PER_INSERT", default_value_t = 0.0)]
    pub samples_per_insert: f64,
    /// Items needed before the first sample.
    #[arg(long, env = "PMP_REPLAY_MIN_SIZE", default_value_t = 1)]
    pub min_size: u64,
    /// Slack of the samples-per-insert ratio, in samples.
    #[arg(long, env = "PMP_REPLAY_ERROR_BUFFER", default_value_t = 1000.0)]
    pub error_buffer: f64,
    /// Timeout of a blocked call that sets none, milliseconds.
    #[arg(long, env = "PMP_REPLAY_TIMEOUT_MS", default_value_t = 30_000)]
    pub timeout_ms: u32,
    /// Snapshot file: loaded at start, written at shutdown and periodically.
    #[arg(long, env = "PMP_REPLAY_SNAPSHOT")]
    pub snapshot: Option<PathBuf>,
    /// Seconds between periodic snapshots (0: only at shutdown).
    #[arg(long, env = "PMP_REPLAY_SNAPSHOT_EVERY_S", default_value_t = 60)]
    pub snapshot_every_s: u64,
    /// When an acknowledged insert is durable (with --snapshot; the log lives beside it):
    /// `write` survives the process being killed, `fsync` also a power loss, `off` keeps only
    /// the last snapshot.
    #[arg(long, env = "PMP_REPLAY_WAL_SYNC", default_value = "write")]
    pub wal_sync: WalSync,
    /// Largest magnitude accepted for an embedding value, a reward or a priority.
    #[arg(long, env = "PMP_REPLAY_MAX_ABS_VALUE", default_value_t = 1e6)]
    pub max_abs_value: f32,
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
    pub tls: crate::args::TlsArgs,
    /// Embedding size of the table (0: the learner sets it when it starts, the size of its
    /// model; a table configured here refuses a learner with another).
    #[arg(long, env = "PMP_REPLAY_EMBEDDING_DIM", default_value_t = 0)]
    pub embedding_dim: usize,
    /// Insert streams whose sequence numbers are kept; beyond, the least recently active is
    /// forgotten.
    #[arg(long, env = "PMP_REPLAY_MAX_STREAMS", default_value_t = 10_000)]
    pub max_streams: usize,
    /// Seed of the sampler.
    #[arg(long, env = "PMP_SEED", default_value_t = 0)]
    pub seed: u64,
}

impl ReplayArgs {
    /// The server configuration.
    pub fn config(&self) -> ReplayConfig {
        ReplayConfig {
            listen: self.listen.clone(),
            metrics_listen: (self.metrics_listen != "off").then(|| self.metrics_listen.clone()),
            capacity: self.capacity,
            sampler: self.sampler,
            priority_exponent: self.priority_exponent,
            rate_limiter: RateLimiterConfig {
                samples_per_insert: self.samples_per_insert,
                min_size_to_sample: self.min_size,
                error_buffer: self.error_buffer,
            },
            default_timeout_ms: self.timeout_ms,
            snapshot: self.snapshot.clone(),
            snapshot_every_s: self.snapshot_every_s,
            wal_sync: self.wal_sync,
            max_abs_value: self.max_abs_value,
            auth_tokens: self.auth_tokens.clone(),
            tls_cert: self.tls.tls_cert.clone(),
            tls_key: self.tls.tls_key.clone(),
            tls_client_ca: self.tls.tls_client_ca.clone(),
            max_streams: self.max_streams,
            embedding_dim: self.embedding_dim,
            seed: self.seed,
            ..ReplayConfig::default()
        }
    }
}

/// Runs the server until a signal.
pub fn run(args: ReplayArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async move {
        let handle = server::spawn(args.config(), true).await?;
        // One line on stdout that launchers and tests read for the bound addresses.
        println!(
            "pmp replay listening on {} (metrics {})",
            handle.addr,
            handle.metrics_addr.map_or_else(|| "off".to_string(), |a| a.to_string())
        );
        handle.wait().await?;
        Ok(())
    })
}
