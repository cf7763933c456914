//! `pmp local`: the distributed system on one machine. Starts the replay server, the learner
//! and N actors as separate processes on 127.0.0.1, prefixes their logs, reports progress,
//! and when the curriculum is done and evaluated prints the results and stops everything.
//! Ctrl-C or SIGTERM stops every process cleanly (SIGTERM to each, SIGKILL after a grace
//! period).

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

/// The update budget of each phase of the built-in curricula (the held-out returns flatten
/// after 30,000–40,000 updates in all; with 20,000 two of four seeds left the road on
/// 1.4–1.8 % of the held-out steps, with 40,000 none above 0.7 %: README "Learning").
pub const DEFAULT_UPDATES_PER_PHASE: u64 = 40_000;
use clap::Args;
use pmp_proto::v1::learner_client::LearnerClient;
use pmp_proto::v1::replay_client::ReplayClient;
use pmp_proto::v1::{ListCheckpointsRequest, StatsRequest, StatusRequest};

/// Arguments of `pmp local`.
#[derive(Debug, Args)]
pub struct LocalArgs {
    /// Actor processes.
    #[arg(long, env = "PMP_ACTORS", default_value_t = 2)]
    pub actors: usize,
    /// Environments per actor.
    #[arg(long, env = "PMP_ENVS", default_value_t = 16)]
    pub envs: usize,
    /// Output directory (learner checkpoints, caches, summary).
    #[arg(long, env = "PMP_OUT", default_value = "runs/local")]
    pub out: PathBuf,
    /// Continue the learner from its newest training checkpoint in --out (a run that was
    /// killed); by default every run trains afresh.
    #[arg(long, env = "PMP_RESUME")]
    pub resume: bool,
    /// NGSIM data; defaults to the embedded excerpt.
    #[arg(long, env = "PMP_DATA", value_delimiter = ',')]
    pub data: Vec<PathBuf>,
    /// Skip malformed rows and drop vehicles with frame gaps (each reported) instead of
    /// failing on the first; passed to the learner and the actors.
    #[arg(long, env = "PMP_LENIENT")]
    pub lenient: bool,
    /// Predictor checkpoint for the future channels (constant velocity when absent).
    #[arg(long, env = "PMP_PREDICTOR")]
    pub predictor: Option<PathBuf>,
    /// Imitation checkpoint whose encoder the DDQN freezes (random when absent).
    #[arg(long, env = "PMP_IMITATION")]
    pub imitation: Option<PathBuf>,
    /// Curriculum of the learner (`default`, `paper` or a JSON file).
    #[arg(long, env = "PMP_CURRICULUM", default_value = "default")]
    pub curriculum: String,
    /// Update budget of each phase; default [`DEFAULT_UPDATES_PER_PHASE`] for the `default`
    /// and `paper` curricula, and a curriculum file's own budgets per phase unless given.
    #[arg(long, env = "PMP_UPDATES_PER_PHASE")]
    pub updates_per_phase: Option<u64>,
    /// Passes over each phase's episodes.
    #[arg(long, env = "PMP_PASSES", default_value_t = 1)]
    pub passes: u32,
    /// Episodes per phase at most, the first in track order (overrides the curriculum's; 0:
    /// every episode).
    #[arg(long, env = "PMP_MAX_EPISODES")]
    pub max_episodes: Option<usize>,
    /// Episodes evaluated per test dataset after each phase (0: every episode).
    #[arg(long, env = "PMP_EVAL_EPISODES", default_value_t = 40)]
    pub eval_episodes: usize,
    /// Replay capacity.
    #[arg(long, env = "PMP_REPLAY_CAPACITY", default_value_t = 200_000)]
    pub replay_capacity: usize,
    /// Samples per inserted transition the replay holds the two sides to (0: free running).
    /// 80 at the default decision period of 5 steps (16 per step's worth of data).
    #[arg(long, env = "PMP_REPLAY_SAMPLES_PER_INSERT", default_value_t = 80.0)]
    pub samples_per_insert: f64,
    /// Transitions before the first update.
    #[arg(long, env = "PMP_MIN_REPLAY", default_value_t = 2000)]
    pub min_replay: usize,
    /// Sampler of the replay (uniform or prioritized).
    #[arg(long, env = "PMP_REPLAY_SAMPLER", default_value = "uniform")]
    pub sampler: String,
    /// Environment steps of the ε decay.
    #[arg(long, env = "PMP_EPSILON_DECAY_STEPS", default_value_t = 30_000)]
    pub epsilon_decay_steps: u64,
    #[command(flatten)]
    pub ddqn: crate::args::DdqnArgs,
    /// Seconds between progress lines.
    #[arg(long, default_value_t = 5.0)]
    pub progress_every: f64,
    /// Give up after this many seconds.
    #[arg(long, env = "PMP_TIMEOUT_S", default_value_t = 3600.0)]
    pub timeout_s: f64,
    /// Seed.
    #[arg(long, env = "PMP_SEED", default_value_t = 1)]
    pub seed: u64,
}

/// A child process with prefixed logs and its announced address.
struct Proc {
    name: String,
    child: Child,
    /// The latest reading of its peak resident memory and CPU time (Linux `/proc`).
    usage: Option<Usage>,
}

/// What a process has used so far.
#[derive(Debug, Clone, Copy, serde::Serialize)]
struct Usage {
    /// Peak resident set (`VmHWM`), MB.
    peak_rss_mb: f64,
    /// User + system CPU time, s.
    cpu_s: f64,
}

/// Reads `/proc/PID/status` (VmHWM) and `/proc/PID/stat` (utime, stime); `None` where there
/// is no such file (another OS, or the process is gone).
fn read_usage(pid: u32) -> Option<Usage> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command (which may hold spaces) end with ')'; utime and stime are the
    // 14th and 15th fields of the line, the 12th and 13th after it.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok());
    let hz = clock_ticks_per_s();
    Some(Usage { peak_rss_mb: kb / 1024.0, cpu_s: (ticks(11)? + ticks(12)?) / hz })
}

#[allow(unsafe_code)]
fn clock_ticks_per_s() -> f64 {
    // SAFETY: sysconf reads a configuration value; it has no memory effects.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if hz > 0 { hz as f64 } else { 100.0 }
}

#[allow(unsafe_code)]
fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) with a pid of our own child and a valid signal number has no memory
    // effects; a process that is already gone makes it fail with ESRCH, which is harmless.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

/// Starts `cmd` with its output prefixed by `[name]`; returns the child and a receiver of
/// the address from its "listening on ADDR" line.
fn start(name: &str, mut cmd: Command) -> anyhow::Result<(Proc, mpsc::Receiver<String>)> {
    cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).stdin(Stdio::null());
    cmd.env("NO_COLOR", "1");
    let mut child = cmd.spawn().with_context(|| format!("starting {name}: {cmd:?}"))?;
    let (tx, rx) = mpsc::channel();
    let out = child.stdout.take();
    let err = child.stderr.take();
    let prefix = format!("[{name}]");
    if let Some(out) = out {
        let (p, tx) = (prefix.clone(), tx.clone());
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(|l| l.ok()) {
                if let Some(rest) = line.split(" listening on ").nth(1)
                    && let Some(addr) = rest.split_whitespace().next()
                {
                    let _ = tx.send(addr.to_string());
                }
                println!("{p} {line}");
            }
        });
    }
    if let Some(err) = err {
        let p = prefix;
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(|l| l.ok()) {
                eprintln!("{p} {line}");
            }
        });
    }
    Ok((Proc { name: name.to_string(), child, usage: None }, rx))
}

fn wait_addr(
    p: &mut Proc,
    rx: &mpsc::Receiver<String>,
    within: Duration,
) -> anyhow::Result<String> {
    let t0 = Instant::now();
    loop {
        if let Ok(a) = rx.recv_timeout(Duration::from_millis(100)) {
            return Ok(a);
        }
        if let Some(status) = p.child.try_wait()? {
            bail!("{} exited ({status}) before it listened", p.name);
        }
        if t0.elapsed() > within {
            bail!("{} did not listen within {} s", p.name, within.as_secs());
        }
    }
}

/// Stops the processes newest first (actors flush to a replay that is still up, then the
/// learner, then the replay): SIGTERM, then SIGKILL after 20 s.
fn stop_all(procs: &mut [Proc]) {
    let actors = procs.iter().filter(|p| p.name.starts_with("actor")).count();
    let (servers, actors) = procs.split_at_mut(procs.len() - actors);
    stop_group(actors);
    for p in servers.iter_mut().rev() {
        stop_group(std::slice::from_mut(p));
    }
}

fn stop_group(procs: &mut [Proc]) {
    for p in procs.iter_mut() {
        if p.child.try_wait().ok().flatten().is_none() {
            signal(p.child.id(), libc::SIGTERM);
        }
    }
    let t0 = Instant::now();
    for p in procs.iter_mut() {
        loop {
            match p.child.try_wait() {
                Ok(Some(_)) | Err(_) => break,
                Ok(None) if t0.elapsed() > Duration::from_secs(20) => {
                    eprintln!("[local] {} did not stop within 20 s; killing it", p.name);
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                    break;
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(50)),
            }
        }
    }
}

/// Runs the local deployment.
pub fn run(args: LocalArgs) -> anyhow::Result<()> {
    if args.actors == 0 {
        bail!("--actors must be at least 1");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let exe = std::env::current_exe()?;
    let cache = args.out.join("cache");
    let data: Vec<String> = args.data.iter().map(|p| p.display().to_string()).collect();
    let common = |cmd: &mut Command| {
        cmd.env("PMP_LOG", std::env::var("PMP_LOG").unwrap_or_else(|_| "info".into()));
        if !data.is_empty() {
            cmd.arg("--data").arg(data.join(","));
        }
        if args.lenient {
            cmd.arg("--lenient");
        }
        if let Some(p) = &args.predictor {
            cmd.arg("--predictor").arg(p);
        }
        cmd.arg("--cache").arg(&cache);
    };
    let t0 = Instant::now();
    let mut guard = Procs(Vec::new());
    let procs = &mut guard.0;
    (|| -> anyhow::Result<()> {
        let mut replay = Command::new(&exe);
        replay
            .args(["replay", "--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"])
            .arg("--capacity")
            .arg(args.replay_capacity.to_string())
            .arg("--samples-per-insert")
            .arg(args.samples_per_insert.to_string())
            .arg("--min-size")
            .arg(args.min_replay.to_string())
            .arg("--error-buffer")
            .arg((args.samples_per_insert * 2000.0).max(1000.0).to_string())
            .arg("--sampler")
            .arg(&args.sampler)
            .env("PMP_LOG", std::env::var("PMP_LOG").unwrap_or_else(|_| "info".into()));
        let (p, rx) = start("replay", replay)?;
        procs.push(p);
        let replay_addr =
            wait_addr(procs.last_mut().context("replay")?, &rx, Duration::from_secs(30))?;
        let mut learner = crate::torch_process(["learner"])?;
        learner
            .args(["--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"])
            .arg("--replay")
            .arg(format!("http://{replay_addr}"))
            .arg("--out")
            .arg(args.out.join("learner"))
            .arg("--curriculum")
            .arg(&args.curriculum)
            .arg("--passes")
            .arg(args.passes.to_string())
            .arg("--eval-episodes")
            .arg(args.eval_episodes.to_string())
            .arg("--expected-actors")
            .arg(args.actors.to_string())
            .arg("--min-replay")
            .arg(args.min_replay.to_string())
            .arg("--epsilon-decay-steps")
            .arg(args.epsilon_decay_steps.to_string())
            .args(args.ddqn.to_args())
            .arg("--seed")
            .arg(args.seed.to_string());
        let builtin = matches!(args.curriculum.as_str(), "default" | "paper");
        if let Some(u) = args.updates_per_phase.or(builtin.then_some(DEFAULT_UPDATES_PER_PHASE)) {
            learner.arg("--updates-per-phase").arg(u.to_string());
        }
        if let Some(m) = args.max_episodes {
            learner.arg("--max-episodes").arg(m.to_string());
        }
        if !args.resume {
            learner.arg("--fresh");
        }
        if let Some(i) = &args.imitation {
            learner.arg("--imitation").arg(i);
        }
        common(&mut learner);
        let (p, rx) = start("learner", learner)?;
        procs.push(p);
        let learner_addr =
            wait_addr(procs.last_mut().context("learner")?, &rx, Duration::from_secs(600))?;
        for i in 0..args.actors {
            let mut actor = crate::torch_process(["actor"])?;
            actor
                .arg("--id")
                .arg(format!("local-{i}"))
                .arg("--learner")
                .arg(format!("http://{learner_addr}"))
                .arg("--replay")
                .arg(format!("http://{replay_addr}"))
                .arg("--envs")
                .arg(args.envs.to_string())
                // The run's seed: each actor mixes in the index its learner gives it, as the
                // in-process trainer's actor threads do (pmp_model::core::actor_seed).
                .arg("--seed")
                .arg(args.seed.to_string());
            common(&mut actor);
            let (p, _) = start(&format!("actor-{i}"), actor)?;
            procs.push(p);
        }
        println!(
            "[local] replay {replay_addr}, learner {learner_addr}, {} actors × {} environments; output {}",
            args.actors,
            args.envs,
            args.out.display()
        );
        monitor(&args, procs, &replay_addr, &learner_addr, t0)
    })()
}

/// Every started process; stopped whichever way `run` is left.
struct Procs(Vec<Proc>);

impl Drop for Procs {
    fn drop(&mut self) {
        stop_all(&mut self.0);
    }
}

fn monitor(
    args: &LocalArgs,
    procs: &mut [Proc],
    replay_addr: &str,
    learner_addr: &str,
    t0: Instant,
) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let (sig_tx, sig_rx) = mpsc::channel::<()>();
    rt.spawn(async move {
        pmp_proto::serve::shutdown_signal().await;
        let _ = sig_tx.send(());
    });
    let _entered = rt.enter();
    let ch_l = pmp_proto::client::endpoint(learner_addr)?.connect_lazy();
    let ch_r = pmp_proto::client::endpoint(replay_addr)?.connect_lazy();
    let mut learner = LearnerClient::new(pmp_proto::auth::transport(ch_l));
    let mut replay = ReplayClient::new(pmp_proto::auth::transport(ch_r));
    let mut last_print = Instant::now() - Duration::from_secs(3600);
    // The training interval: from the first environment step to the end of the curriculum.
    let mut first_step: Option<(Instant, u64)> = None;
    let mut trained: Option<(Instant, u64, u64)> = None;
    let mut bytes_per_item = 0.0;
    loop {
        if sig_rx.try_recv().is_ok() {
            bail!("interrupted; stopping every process");
        }
        for p in procs.iter_mut() {
            if let Some(status) = p.child.try_wait()?
                && !status.success()
            {
                bail!("{} failed ({status}); stopping every process", p.name);
            }
            if let Some(u) = read_usage(p.child.id()) {
                p.usage = Some(u);
            }
        }
        if t0.elapsed().as_secs_f64() > args.timeout_s {
            bail!("no result within {} s", args.timeout_s);
        }
        let st = rt.block_on(async {
            tokio::time::timeout(Duration::from_secs(5), learner.status(StatusRequest {})).await
        });
        let Ok(Ok(st)) = st else {
            std::thread::sleep(Duration::from_millis(500));
            continue;
        };
        let st = st.into_inner();
        if first_step.is_none() && st.env_steps > 0 {
            first_step = Some((Instant::now(), st.env_steps));
        }
        if st.finished && trained.is_none() {
            trained = Some((Instant::now(), st.env_steps, st.updates));
        }
        if last_print.elapsed().as_secs_f64() >= args.progress_every {
            last_print = Instant::now();
            let rs = rt
                .block_on(async {
                    tokio::time::timeout(Duration::from_secs(5), replay.stats(StatsRequest {}))
                        .await
                })
                .ok()
                .and_then(|r| r.ok())
                .map(|r| r.into_inner());
            let (size, per_item) = rs.map_or((0, 0.0), |r| (r.size, r.bytes_per_item));
            bytes_per_item = per_item;
            let secs = t0.elapsed().as_secs_f64();
            println!(
                "[local] {:>6.0} s  phase {}/{}  updates {} ({:.0}/s)  env steps {} ({:.0}/s)  episodes {}  weights v{}  policy lag {:.1}  replay {} ({:.0} B/item)  loss {:.4}  return {:.1}",
                secs,
                st.phase + u32::from(st.finished),
                st.phases.len(),
                st.updates,
                st.updates_per_s,
                st.env_steps,
                st.env_steps as f64 / secs.max(1e-9),
                st.episodes,
                st.weights_version,
                st.policy_lag_mean,
                size,
                per_item,
                st.mean_loss,
                st.mean_return
            );
        }
        let evaluated = st.phases.iter().all(|p| !p.evaluation_json.is_empty());
        if st.finished && evaluated {
            let list = rt
                .block_on(async { learner.list_checkpoints(ListCheckpointsRequest {}).await })
                .map(|r| r.into_inner().checkpoints)
                .unwrap_or_default();
            let train = match (first_step, trained) {
                (Some((t1, s1)), Some((t2, s2, u2))) => {
                    let dt = t2.duration_since(t1).as_secs_f64().max(1e-9);
                    Some(((s2 - s1) as f64 / dt, u2 as f64 / dt, dt))
                }
                _ => None,
            };
            if let Ok(Ok(r)) = rt.block_on(async {
                tokio::time::timeout(Duration::from_secs(5), replay.stats(StatsRequest {})).await
            }) {
                bytes_per_item = r.into_inner().bytes_per_item;
            }
            let usage: Vec<(String, Usage)> =
                procs.iter().filter_map(|p| Some((p.name.clone(), p.usage?))).collect();
            report(args, &st, &list, t0, train, &usage, bytes_per_item)?;
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn report(
    args: &LocalArgs,
    st: &pmp_proto::v1::LearnerStatus,
    list: &[pmp_proto::v1::CheckpointInfo],
    t0: Instant,
    train: Option<(f64, f64, f64)>,
    usage: &[(String, Usage)],
    bytes_per_item: f64,
) -> anyhow::Result<()> {
    let secs = t0.elapsed().as_secs_f64();
    println!();
    println!(
        "[local] done in {secs:.0} s: {} updates, {} env steps, {} episodes, {} transitions",
        st.updates, st.env_steps, st.episodes, st.transitions
    );
    println!(
        "{:<6} {:<20} {:<22} {:>9} {:>12} {:>11} {:>13} {:>15} {:>16}",
        "phase",
        "trained on",
        "evaluated on",
        "episodes",
        "reward/step",
        "off road %",
        "avg acc m/s²",
        "uncomfortable %",
        "near collision %"
    );
    let mut phases = Vec::new();
    for p in &st.phases {
        let ev: serde_json::Value = serde_json::from_str(&p.evaluation_json).unwrap_or_default();
        if let Some(obj) = ev.as_object() {
            for (test, v) in obj {
                let m = &v["metrics"]["all"];
                println!(
                    "{:<6} {:<20} {:<22} {:>9} {:>12.2} {:>11.1} {:>13.3} {:>15.1} {:>16.1}",
                    p.phase,
                    p.dataset,
                    test,
                    v["episodes"].as_u64().unwrap_or(0),
                    m["mean_reward"].as_f64().unwrap_or(f64::NAN),
                    m["off_road_pct"].as_f64().unwrap_or(f64::NAN),
                    m["avg_accel"].as_f64().unwrap_or(f64::NAN),
                    m["uncomfortable_pct"].as_f64().unwrap_or(f64::NAN),
                    m["near_collision_pct"].as_f64().unwrap_or(f64::NAN),
                );
            }
        }
        phases.push(serde_json::json!({"phase": p.phase, "dataset": p.dataset, "updates": p.updates, "episodes_done": p.episodes_done, "evaluation": ev}));
    }
    if let Some((steps, updates, dt)) = train {
        println!(
            "training: {steps:.0} env steps/s and {updates:.0} updates/s together over {dt:.1} s"
        );
    }
    println!(
        "checkpoints: {}",
        list.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")
    );
    if !usage.is_empty() {
        let each: Vec<String> = usage
            .iter()
            .map(|(n, u)| format!("{n} {:.0} MB / {:.1} CPU-s", u.peak_rss_mb, u.cpu_s))
            .collect();
        println!("processes (peak resident memory / CPU time): {}", each.join(", "));
    }
    let summary = serde_json::json!({
        "seconds": secs,
        "train_seconds": train.map(|t| t.2),
        "train_env_steps_per_s": train.map(|t| t.0),
        "train_updates_per_s": train.map(|t| t.1),
        "actors": args.actors,
        "envs_per_actor": args.envs,
        "updates": st.updates,
        "env_steps": st.env_steps,
        "env_steps_per_s": st.env_steps as f64 / secs,
        "updates_per_s_last": st.updates_per_s,
        "episodes": st.episodes,
        "policy_lag_mean": st.policy_lag_mean,
        "phases": phases,
        "checkpoints": list.iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
        "replay_bytes_per_item": bytes_per_item,
        "processes": usage
            .iter()
            .map(|(n, u)| serde_json::json!({"name": n, "peak_rss_mb": u.peak_rss_mb, "cpu_s": u.cpu_s}))
            .collect::<Vec<_>>(),
    });
    let path = args.out.join("summary.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&summary)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!("summary: {}", path.display());
    Ok(())
}
