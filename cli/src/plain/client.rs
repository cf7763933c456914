//! Clients of the services: `pmp health`, `pmp status`, `pmp checkpoints list|show|download|act`.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use pmp_common::action::ActionConfig;
use pmp_common::env::{EnvConfig, Scenario, logged_observations};
use pmp_common::labels::LabelConfig;
use pmp_common::ngsim::{self, ParseOptions};
use pmp_common::predict::{ConstantVelocity, PredictionCache};
use pmp_proto::v1::learner_client::LearnerClient;
use pmp_proto::v1::{
    ActRequest, DownloadRequest, GetCheckpointRequest, ListCheckpointsRequest, StatusRequest,
};

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_current_thread().enable_all().build()?)
}

async fn learner(addr: &str) -> anyhow::Result<LearnerClient<pmp_proto::auth::Transport>> {
    let ch = pmp_proto::client::endpoint(addr)?
        .connect()
        .await
        .with_context(|| format!("connecting to the learner at {addr}"))?;
    Ok(LearnerClient::new(pmp_proto::auth::transport(ch))
        .max_decoding_message_size(pmp_proto::MAX_MESSAGE_BYTES))
}

fn status_err(rpc: &str, s: tonic::Status) -> anyhow::Error {
    anyhow::anyhow!("{rpc}: {:?}: {}", s.code(), s.message())
}

/// Arguments of `pmp health`.
#[derive(Debug, Args)]
pub struct HealthArgs {
    /// Server address (`host:port` or `http://host:port`).
    #[arg(env = "PMP_HEALTH_ADDR", default_value = "127.0.0.1:50051")]
    pub addr: String,
    /// Service to check (empty: the server as a whole).
    #[arg(long, default_value = "")]
    pub service: String,
}

/// Exits 0 when the server answers SERVING (a container health check).
pub fn health(args: HealthArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let ch = tokio::time::timeout(
            std::time::Duration::from_secs(5),
            pmp_proto::client::endpoint(&args.addr)?.connect(),
        )
        .await
        .map_err(|_| anyhow::anyhow!("{}: no connection within 5 s", args.addr))?
        .with_context(|| format!("connecting to {}", args.addr))?;
        let mut c = tonic_health::pb::health_client::HealthClient::new(ch);
        let r = c
            .check(tonic_health::pb::HealthCheckRequest { service: args.service.clone() })
            .await
            .map_err(|s| status_err("Health/Check", s))?
            .into_inner();
        let serving =
            r.status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
        println!("{}: {}", args.addr, if serving { "SERVING" } else { "NOT SERVING" });
        if !serving {
            bail!("{} is not serving", args.addr);
        }
        Ok(())
    })
}

/// Arguments of `pmp status`.
#[derive(Debug, Args)]
pub struct StatusArgs {
    /// Learner address.
    #[arg(long, env = "PMP_LEARNER_ADDR", default_value = "http://127.0.0.1:50052")]
    pub learner: String,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Prints the learner's training status.
pub fn status(args: StatusArgs) -> anyhow::Result<()> {
    let s = runtime()?.block_on(async {
        let mut c = learner(&args.learner).await?;
        c.status(StatusRequest {})
            .await
            .map_err(|s| status_err("Status", s))
            .map(|r| r.into_inner())
    })?;
    if args.json {
        let phases: Vec<serde_json::Value> = s
            .phases
            .iter()
            .map(|p| {
                serde_json::json!({
                    "phase": p.phase, "dataset": p.dataset, "episodes": p.episodes,
                    "episodes_done": p.episodes_done, "updates": p.updates,
                    "update_budget": p.update_budget,
                    "evaluation": serde_json::from_str::<serde_json::Value>(&p.evaluation_json).unwrap_or(serde_json::Value::Null),
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::json!({
                "phase": s.phase, "finished": s.finished, "updates": s.updates,
                "weights_version": s.weights_version, "env_steps": s.env_steps,
                "transitions": s.transitions, "episodes": s.episodes, "actors": s.actors,
                "leases_outstanding": s.leases_outstanding, "leases_expired": s.leases_expired,
                "updates_per_s": s.updates_per_s, "mean_loss": s.mean_loss,
                "mean_return": s.mean_return, "policy_lag_mean": s.policy_lag_mean,
                "phases": phases,
            })
        );
    } else {
        println!(
            "phase {}{}: {} updates ({:.0}/s), weights v{}, {} env steps, {} episodes, {} actors, {} leases out ({} expired), loss {:.4}, return {:.2}, policy lag {:.1}",
            s.phase,
            if s.finished { " (finished)" } else { "" },
            s.updates,
            s.updates_per_s,
            s.weights_version,
            s.env_steps,
            s.episodes,
            s.actors,
            s.leases_outstanding,
            s.leases_expired,
            s.mean_loss,
            s.mean_return,
            s.policy_lag_mean
        );
        println!("{:>5} {:<24} {:>14} {:>16}", "phase", "dataset", "episodes", "updates");
        for p in &s.phases {
            println!(
                "{:>5} {:<24} {:>14} {:>16}",
                p.phase,
                p.dataset,
                format!("{}/{}", p.episodes_done, p.episodes),
                format!("{}/{}", p.updates, p.update_budget)
            );
        }
    }
    Ok(())
}

/// `pmp checkpoints …`.
#[derive(Debug, Subcommand)]
pub enum CheckpointsCommand {
    /// List the learner's checkpoints with their metrics.
    List {
        /// Learner address.
        #[arg(long, env = "PMP_LEARNER_ADDR", default_value = "http://127.0.0.1:50052")]
        learner: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// A checkpoint's manifest and files.
    Show {
        /// Checkpoint name (as listed).
        name: String,
        /// Learner address.
        #[arg(long, env = "PMP_LEARNER_ADDR", default_value = "http://127.0.0.1:50052")]
        learner: String,
    },
    /// Download a checkpoint directory.
    Download {
        /// Checkpoint name (as listed).
        name: String,
        /// Directory to write (default: the name).
        #[arg(long)]
        to: Option<PathBuf>,
        /// Learner address.
        #[arg(long, env = "PMP_LEARNER_ADDR", default_value = "http://127.0.0.1:50052")]
        learner: String,
    },
    /// Q values and actions of a checkpoint for the logged observations of one vehicle.
    Act(ActArgs),
}

/// Arguments of `pmp checkpoints act`.
#[derive(Debug, Args)]
pub struct ActArgs {
    /// Checkpoint name (`current` for the learner's live network).
    pub name: String,
    /// Learner address.
    #[arg(long, env = "PMP_LEARNER_ADDR", default_value = "http://127.0.0.1:50052")]
    pub learner: String,
    /// NGSIM data (one window); defaults to the embedded excerpt.
    #[arg(long, env = "PMP_DATA", value_delimiter = ',')]
    pub data: Vec<PathBuf>,
    /// Episode (track index) whose logged observations are sent.
    #[arg(long, default_value_t = 0)]
    pub episode: u32,
    /// Send every k-th step.
    #[arg(long, default_value_t = 10)]
    pub every: u32,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs a checkpoints command.
pub fn checkpoints(cmd: CheckpointsCommand) -> anyhow::Result<()> {
    let rt = runtime()?;
    match cmd {
        CheckpointsCommand::List { learner: addr, json } => rt.block_on(async {
            let mut c = learner(&addr).await?;
            let l = c
                .list_checkpoints(ListCheckpointsRequest {})
                .await
                .map_err(|s| status_err("ListCheckpoints", s))?
                .into_inner();
            if json {
                let v: Vec<serde_json::Value> = l
                    .checkpoints
                    .iter()
                    .map(|c| serde_json::json!({
                        "name": c.name, "kind": c.kind, "step": c.step, "phase": c.phase,
                        "created_unix_ms": c.created_unix_ms, "bytes": c.bytes,
                        "metrics": serde_json::from_str::<serde_json::Value>(&c.metrics_json).unwrap_or(serde_json::Value::Null),
                    }))
                    .collect();
                println!("{}", serde_json::Value::Array(v));
            } else {
                println!("{:<28} {:<10} {:>10} {:>6} {:>10}  evaluated", "name", "kind", "step", "phase", "bytes");
                for c in &l.checkpoints {
                    let evaluated = c.metrics_json.contains("\"evaluation\"");
                    println!(
                        "{:<28} {:<10} {:>10} {:>6} {:>10}  {}",
                        c.name, c.kind, c.step, c.phase, c.bytes, if evaluated { "yes" } else { "" }
                    );
                }
            }
            Ok(())
        }),
        CheckpointsCommand::Show { name, learner: addr } => rt.block_on(async {
            let mut c = learner(&addr).await?;
            let m = c
                .get_checkpoint(GetCheckpointRequest { name })
                .await
                .map_err(|s| status_err("GetCheckpoint", s))?
                .into_inner();
            for f in &m.files {
                println!("{:>12}  {}", f.size, f.path);
            }
            println!("{}", m.manifest_json);
            Ok(())
        }),
        CheckpointsCommand::Download { name, to, learner: addr } => rt.block_on(async {
            let mut c = learner(&addr).await?;
            let dir = to.unwrap_or_else(|| PathBuf::from(&name));
            let mut s = c
                .download_checkpoint(DownloadRequest { name: name.clone() })
                .await
                .map_err(|s| status_err("DownloadCheckpoint", s))?
                .into_inner();
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let mut files = 0;
            let mut bytes = 0u64;
            let mut cur: Option<(String, std::fs::File)> = None;
            while let Some(chunk) = s.message().await.map_err(|s| status_err("DownloadCheckpoint", s))? {
                if chunk.path.contains(['/', '\\']) || chunk.path.starts_with('.') {
                    bail!("DownloadCheckpoint: the server sent a bad file name `{}`", chunk.path);
                }
                if cur.as_ref().is_none_or(|(p, _)| *p != chunk.path) {
                    let f = std::fs::File::create(dir.join(&chunk.path))
                        .with_context(|| format!("creating {}", dir.join(&chunk.path).display()))?;
                    cur = Some((chunk.path.clone(), f));
                    files += 1;
                }
                if let Some((_, f)) = cur.as_mut() {
                    f.write_all(&chunk.data)?;
                }
                bytes += chunk.data.len() as u64;
            }
            println!("downloaded {name}: {files} files, {bytes} bytes into {}", dir.display());
            Ok(())
        }),
        CheckpointsCommand::Act(a) => act(&rt, a),
    }
}

fn act(rt: &tokio::runtime::Runtime, a: ActArgs) -> anyhow::Result<()> {
    let files = if a.data.is_empty() { vec![crate::embedded_data()] } else { a.data.clone() };
    let (ds, _) = ngsim::load_one(&files, &ParseOptions::default())?;
    let preds = PredictionCache::build(&ds, &ConstantVelocity::default())?;
    let sc = Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())?;
    let env = EnvConfig::default();
    let mut grids = Vec::new();
    let mut ego = Vec::new();
    let mut frames = Vec::new();
    let every = a.every.max(1);
    logged_observations(&sc, a.episode, env.mode, &env.grid, |k, _, g| {
        if k % every == 0 {
            frames.push(k);
            grids.push(g.values().iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>());
            ego.extend(g.ego());
        }
    })?;
    if grids.is_empty() {
        bail!("episode {} of {} has no steps to send", a.episode, sc.ds.name);
    }
    let name = if a.name == "current" { String::new() } else { a.name.clone() };
    let r = rt.block_on(async {
        let mut c = learner(&a.learner).await?;
        c.act(ActRequest { checkpoint: name, grids, ego })
            .await
            .map_err(|s| status_err("Act", s))
            .map(|r| r.into_inner())
    })?;
    if a.json {
        let v: Vec<serde_json::Value> = r
            .results
            .iter()
            .zip(&frames)
            .map(|(x, k)| serde_json::json!({"step": k, "action": x.action, "lateral": x.lateral, "longitudinal": x.longitudinal, "q_values": x.q_values}))
            .collect();
        println!("{}", serde_json::json!({"version": r.version, "results": v}));
    } else {
        println!(
            "checkpoint {} (version {}), episode {} of {}",
            a.name, r.version, a.episode, sc.ds.name
        );
        println!(
            "{:>6} {:>7} {:<22} {:<12} {:>8}",
            "step", "action", "lateral", "longitudinal", "max Q"
        );
        for (x, k) in r.results.iter().zip(&frames) {
            let q = x.q_values.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            println!(
                "{:>6} {:>7} {:<22} {:<12} {:>8.3}",
                k, x.action, x.lateral, x.longitudinal, q
            );
        }
    }
    Ok(())
}
