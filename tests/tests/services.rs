//! The distributed system as real processes on 127.0.0.1: replay, learner and two actors,
//! a short training, the checkpoint API, and faults (a replay restart, an actor killed).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use pmp_common::grid::EGO_FEATURES;
use pmp_proto::v1::learner_client::LearnerClient;
use pmp_proto::v1::replay_client::ReplayClient;
use pmp_proto::v1::{ReplayStats, StatsRequest, StatusRequest};

use crate::cli::{excerpt, pmp};

/// A child process killed when dropped, with its output collected.
struct Proc {
    name: String,
    child: Child,
    addr: Option<String>,
    lines: mpsc::Receiver<String>,
    log: Vec<String>,
}

impl Proc {
    fn start(name: &str, mut cmd: Command) -> Proc {
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).env("NO_COLOR", "1");
        let mut child = cmd.spawn().unwrap_or_else(|e| panic!("starting {name}: {e}"));
        let (tx, rx) = mpsc::channel();
        for pipe in [
            child.stdout.take().map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
            child.stderr.take().map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
        ]
        .into_iter()
        .flatten()
        {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for l in BufReader::new(pipe).lines().map_while(|l| l.ok()) {
                    let _ = tx.send(l);
                }
            });
        }
        Proc { name: name.into(), child, addr: None, lines: rx, log: Vec::new() }
    }

    fn drain(&mut self) {
        while let Ok(l) = self.lines.try_recv() {
            if self.addr.is_none()
                && let Some(rest) = l.split(" listening on ").nth(1)
            {
                self.addr = rest.split_whitespace().next().map(str::to_string);
            }
            self.log.push(l);
        }
    }

    fn wait_addr(&mut self, within: Duration) -> String {
        let t0 = Instant::now();
        loop {
            self.drain();
            if let Some(a) = &self.addr {
                return a.clone();
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                self.drain();
                panic!("{} exited ({st}) before listening:\n{}", self.name, self.log.join("\n"));
            }
            assert!(
                t0.elapsed() < within,
                "{} did not listen in time:\n{}",
                self.name,
                self.log.join("\n")
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn term(&mut self) {
        // SIGTERM through the standard `kill` tool: the graceful path the services implement.
        let _ = Command::new("kill").arg("-TERM").arg(self.child.id().to_string()).status();
    }

    /// SIGTERM, then the exit within 30 s, which must be a clean one (the log says why not).
    fn stop(&mut self) {
        self.term();
        let st = self.wait_exit(Duration::from_secs(30));
        if !st.success() {
            let log = self.text();
            panic!("{} exited with {st}:\n{log}", self.name);
        }
    }

    fn wait_exit(&mut self, within: Duration) -> std::process::ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Ok(Some(st)) = self.child.try_wait() {
                std::thread::sleep(Duration::from_millis(100));
                self.drain();
                return st;
            }
            if t0.elapsed() > within {
                self.drain();
                panic!("{} did not exit in {within:?}:\n{}", self.name, self.log.join("\n"));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn text(&mut self) -> String {
        self.drain();
        self.log.join("\n")
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn replay_cmd(listen: &str, snapshot: &Path) -> Command {
    let mut c = pmp();
    c.args([
        "replay",
        "--listen",
        listen,
        "--metrics-listen",
        "127.0.0.1:0",
        "--capacity",
        "100000",
    ])
    .args(["--samples-per-insert", "8", "--min-size", "300", "--error-buffer", "20000"])
    .arg("--snapshot")
    .arg(snapshot)
    .env("PMP_LOG", "info");
    c
}

fn learner_cmd(
    replay: &str,
    out: &Path,
    cache: &Path,
    updates: u64,
    lease_timeout_s: f64,
) -> Command {
    learner_cmd_on("127.0.0.1:0", replay, out, cache, updates, lease_timeout_s)
}

fn learner_cmd_on(
    listen: &str,
    replay: &str,
    out: &Path,
    cache: &Path,
    updates: u64,
    lease_timeout_s: f64,
) -> Command {
    let mut c = pmp();
    c.args(["learner", "--listen", listen, "--metrics-listen", "127.0.0.1:0"])
        .arg("--replay")
        .arg(format!("http://{replay}"))
        .arg("--out")
        .arg(out)
        .arg("--data")
        .arg(excerpt())
        .arg("--cache")
        .arg(cache)
        .args([
            "--updates-per-phase",
            &updates.to_string(),
            "--max-episodes",
            "24",
            "--eval-episodes",
            "6",
        ])
        .args([
            "--min-replay",
            "300",
            "--publish-every",
            "20",
            "--checkpoint-every",
            "100",
            "--batch-size",
            "64",
        ])
        .args(["--expected-actors", "2", "--epsilon-decay-steps", "2000"])
        .args(["--lease-timeout-s", &lease_timeout_s.to_string()])
        .env("PMP_LOG", "info");
    c
}

fn actor_cmd(id: &str, replay: &str, learner: &str, cache: &Path) -> Command {
    let mut c = pmp();
    c.args(["actor", "--id", id, "--envs", "4", "--json"])
        .arg("--replay")
        .arg(format!("http://{replay}"))
        .arg("--learner")
        .arg(format!("http://{learner}"))
        .arg("--data")
        .arg(excerpt())
        .arg("--cache")
        .arg(cache)
        .env("PMP_LOG", "info");
    c
}

/// A replay (snapshot in `dir`), a learner (output `dir/out`, `updates` per phase) and actor
/// `a0`, as processes on loopback, sharing the prediction cache `dir/cache`.
struct Service {
    replay: Proc,
    raddr: String,
    learner: Proc,
    laddr: String,
    actor: Proc,
}

fn start_service(dir: &Path, out: &str, updates: u64, lease_timeout_s: f64) -> Service {
    let cache = dir.join("cache");
    let mut replay = Proc::start("replay", replay_cmd("127.0.0.1:0", &dir.join("replay.snap")));
    let raddr = replay.wait_addr(Duration::from_secs(30));
    let mut learner = Proc::start(
        "learner",
        learner_cmd(&raddr, &dir.join(out), &cache, updates, lease_timeout_s),
    );
    let laddr = learner.wait_addr(Duration::from_secs(120));
    let actor = Proc::start("actor-0", actor_cmd("a0", &raddr, &laddr, &cache));
    Service { replay, raddr, learner, laddr, actor }
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

fn replay_stats(rt: &tokio::runtime::Runtime, addr: &str) -> ReplayStats {
    rt.block_on(async {
        let mut c = ReplayClient::connect(format!("http://{addr}")).await.unwrap();
        c.stats(StatsRequest {}).await.unwrap().into_inner()
    })
}

/// The embedding size of the learner's model, from the settings Register answers with.
async fn model_dim(l: &mut LearnerClient<tonic::transport::Channel>) -> usize {
    let r = l
        .register(pmp_proto::v1::RegisterRequest { actor_id: "probe".into(), envs: 1 })
        .await
        .unwrap()
        .into_inner();
    let s = r.settings.expect("RegisterResponse.settings");
    let ego = if s.ego_state { EGO_FEATURES } else { 0 };
    s.encoder.expect("settings.encoder").embedding as usize + ego
}

async fn replay_stats_async(c: &mut ReplayClient<tonic::transport::Channel>) -> ReplayStats {
    c.stats(StatsRequest {}).await.unwrap().into_inner()
}

fn learner_status(
    rt: &tokio::runtime::Runtime,
    addr: &str,
) -> Option<pmp_proto::v1::LearnerStatus> {
    rt.block_on(async {
        let mut c = LearnerClient::connect(format!("http://{addr}")).await.ok()?;
        Some(c.status(StatusRequest {}).await.ok()?.into_inner())
    })
}

/// Waits until the learner's curriculum is finished and every phase evaluated.
fn wait_done(
    rt: &tokio::runtime::Runtime,
    addr: &str,
    procs: &mut [&mut Proc],
    within: Duration,
) -> pmp_proto::v1::LearnerStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = learner_status(rt, addr)
            && s.finished
            && s.phases.iter().all(|p| !p.evaluation_json.is_empty())
        {
            return s;
        }
        if t0.elapsed() > within {
            let logs: Vec<String> = procs
                .iter_mut()
                .map(|p| {
                    let text = p.text();
                    format!("--- {}\n{text}", p.name)
                })
                .collect();
            panic!("training did not finish in {within:?}:\n{}", logs.join("\n"));
        }
        std::thread::sleep(Duration::from_millis(300));
    }
}

fn http_get(addr: &str, path: &str) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

fn metrics_addr(p: &mut Proc) -> String {
    let text = p.text();
    let line = text.lines().find(|l| l.contains(" listening on ")).unwrap().to_string();
    line.split("(metrics ").nth(1).unwrap().trim_end_matches(')').to_string()
}

fn actor_report(p: &mut Proc) -> serde_json::Value {
    let text = p.text();
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("{} printed no report:\n{text}", p.name));
    serde_json::from_str(line).unwrap()
}

#[test]
fn replay_learner_and_two_actors_train_and_serve_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let rt = rt();
    let mut replay =
        Proc::start("replay", replay_cmd("127.0.0.1:0", &dir.path().join("replay.snap")));
    let raddr = replay.wait_addr(Duration::from_secs(30));
    let mut learner = Proc::start(
        "learner",
        learner_cmd(&raddr, &dir.path().join("learner"), &cache, 300, 300.0),
    );
    let laddr = learner.wait_addr(Duration::from_secs(120));
    let mut a0 = Proc::start("actor-0", actor_cmd("a0", &raddr, &laddr, &cache));
    let mut a1 = Proc::start("actor-1", actor_cmd("a1", &raddr, &laddr, &cache));
    let st = wait_done(
        &rt,
        &laddr,
        &mut [&mut replay, &mut learner, &mut a0, &mut a1],
        Duration::from_secs(400),
    );
    assert!(st.updates >= 300, "{st:?}");
    assert_eq!(st.actors, 2);
    assert!(st.weights_version >= 300 - 20, "published weights follow the updates: {st:?}");
    // The actors end by themselves once the curriculum is over.
    for a in [&mut a0, &mut a1] {
        a.stop();
    }
    let r0 = actor_report(&mut a0);
    let r1 = actor_report(&mut a1);
    for r in [&r0, &r1] {
        assert!(
            r["weights_applied"].as_u64().unwrap() >= 3,
            "weights versions advance at the actors: {r}"
        );
        assert!(r["final_version"].as_u64().unwrap() > 0, "{r}");
        assert!(r["env_steps"].as_u64().unwrap() > 0, "{r}");
    }
    // Exactly once: every acknowledged transition is in the replay's count, none twice.
    let stats = replay_stats(&rt, &raddr);
    let acked =
        r0["transitions_acked"].as_u64().unwrap() + r1["transitions_acked"].as_u64().unwrap();
    assert_eq!(stats.inserts + stats.stale_dropped, acked, "{stats:?}");
    assert_eq!(stats.duplicate_batches, 0);
    // Memory: each item is its two embeddings (f32) plus action, reward and done; the
    // store's arrays grow by at least 4,096 items and by half of what they hold beyond that,
    // so they never hold room for more than max(4,096, 1.5 × size) items.
    let item_bytes = 8.0 * f64::from(stats.embedding_dim) + 6.0;
    let room = stats.bytes as f64 / item_bytes;
    assert!(
        room <= (1.5 * stats.size as f64).max(4096.0) * 1.01,
        "{} bytes for {} items of {item_bytes} bytes ({} bytes per item)",
        stats.bytes,
        stats.size,
        stats.bytes_per_item
    );

    // The checkpoint API: list, then act on the phase checkpoint.
    let out = pmp()
        .args(["checkpoints", "list", "--json", "--learner"])
        .arg(format!("http://{laddr}"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let list: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let phase_ckpt = list
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"].as_str().unwrap().starts_with("ddqn-p0-"))
        .unwrap_or_else(|| panic!("no phase checkpoint in {list}"));
    assert!(
        phase_ckpt["metrics"]["evaluation"]["default@test"]["metrics"]["all"]["steps"]
            .as_u64()
            .unwrap()
            > 0,
        "{phase_ckpt}"
    );
    let name = phase_ckpt["name"].as_str().unwrap();
    let out = pmp()
        .args(["checkpoints", "act", name, "--json", "--episode", "3", "--learner"])
        .arg(format!("http://{laddr}"))
        .arg("--data")
        .arg(excerpt())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let act: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let results = act["results"].as_array().unwrap();
    assert!(!results.is_empty());
    for r in results {
        assert_eq!(r["q_values"].as_array().unwrap().len(), 20);
        assert!(r["action"].as_u64().unwrap() < 20);
    }
    // A bad name is a clear error.
    let out = pmp()
        .args(["checkpoints", "act", "../etc", "--learner"])
        .arg(format!("http://{laddr}"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("plain directory name"));
    // Download streams every file.
    let dl = dir.path().join("dl");
    let out = pmp()
        .args(["checkpoints", "download", name, "--learner"])
        .arg(format!("http://{laddr}"))
        .arg("--to")
        .arg(&dl)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let original = dir.path().join("learner/checkpoints").join(name).join("weights.safetensors");
    assert_eq!(
        std::fs::read(dl.join("weights.safetensors")).unwrap(),
        std::fs::read(original).unwrap()
    );

    // A stock Python grpcio client, its stubs generated from proto/ at start: health,
    // reflection, ListCheckpoints and Act.
    let py = std::process::Command::new(crate::learning::python())
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/pmp_client.py"))
        .args(["--json-only", "--learner", &laddr])
        .output()
        .expect("the project's Python (make test installs grpcio into it)");
    assert!(
        py.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&py.stdout),
        String::from_utf8_lossy(&py.stderr)
    );
    let pyv: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
    assert!(pyv.to_string().contains("ddqn-"), "{pyv}");

    // Health and metrics.
    let out = pmp().args(["health", &laddr, "--service", "pmp.v1.Learner"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    let m = http_get(&metrics_addr(&mut learner), "/metrics");
    let v: f64 = m
        .lines()
        .find_map(|l| l.strip_prefix("pmp_learner_weights_version "))
        .unwrap_or_else(|| panic!("{m}"))
        .parse()
        .unwrap();
    assert!(v > 0.0);
    let m = http_get(&metrics_addr(&mut replay), "/metrics");
    assert!(m.contains("pmp_replay_size "), "{m}");

    // Clean shutdown on SIGTERM; the replay leaves a snapshot.
    learner.stop();
    replay.stop();
    assert!(dir.path().join("replay.snap").exists());
}

#[test]
fn a_replay_restart_and_a_killed_actor_lose_nothing_and_count_nothing_twice() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let snap = dir.path().join("replay.snap");
    let rt = rt();
    let mut replay = Proc::start("replay", replay_cmd("127.0.0.1:0", &snap));
    let raddr = replay.wait_addr(Duration::from_secs(30));
    let mut learner =
        Proc::start("learner", learner_cmd(&raddr, &dir.path().join("learner"), &cache, 400, 3.0));
    let laddr = learner.wait_addr(Duration::from_secs(120));
    let mut a0 = Proc::start("actor-0", actor_cmd("a0", &raddr, &laddr, &cache));
    let mut victim = Proc::start("actor-1", actor_cmd("a1", &raddr, &laddr, &cache));
    // Let both stream for a while, then kill one actor outright: its lease must expire and
    // its episodes go to the other actor.
    let t0 = Instant::now();
    while replay_stats(&rt, &raddr).inserts < 400 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no inserts:\n{}\n{}",
            a0.text(),
            victim.text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    victim.child.kill().unwrap();
    let _ = victim.child.wait();
    // Restart the replay on the same port (graceful: its snapshot holds what it acknowledged).
    let before = replay_stats(&rt, &raddr);
    replay.stop();
    let mut replay2 = Proc::start("replay-2", replay_cmd(&raddr, &snap));
    assert_eq!(replay2.wait_addr(Duration::from_secs(30)), raddr);
    let after = replay_stats(&rt, &raddr);
    assert!(
        after.inserts >= before.inserts,
        "the snapshot restored the table: {before:?} {after:?}"
    );
    let st = wait_done(
        &rt,
        &laddr,
        &mut [&mut replay2, &mut learner, &mut a0],
        Duration::from_secs(400),
    );
    assert!(st.leases_expired >= 1, "the killed actor's lease expired: {st:?}");
    assert!(st.phases[0].episodes_done >= st.phases[0].episodes, "{st:?}");
    a0.stop();
    let r0 = actor_report(&mut a0);
    assert!(r0["insert_reconnects"].as_u64().unwrap() >= 1, "the actor reconnected: {r0}");
    let stats = replay_stats(&rt, &raddr);
    // Every sequence the replay acknowledged to a0 was stored once: a0's stream id appears
    // with a last sequence, and nothing it resent after the restart was stored twice.
    let a0_rec =
        stats.actors.iter().find(|a| a.actor_id.starts_with("a0#")).expect("a0 in the table");
    assert!(a0_rec.last_sequence > 0);
    assert_eq!(a0_rec.transitions, r0["transitions_acked"].as_u64().unwrap(), "{stats:?} {r0}");
    learner.term();
    replay2.term();
    assert!(learner.wait_exit(Duration::from_secs(30)).success());
    assert!(replay2.wait_exit(Duration::from_secs(30)).success());
}

/// Streams numbered batches of `n` transitions on stream `id` until the server goes away;
/// `acked` follows the last acknowledged sequence number, `sent` the last one sent.
async fn insert_until_gone(
    addr: String,
    id: String,
    n: usize,
    acked: std::sync::Arc<std::sync::atomic::AtomicU64>,
    sent: std::sync::Arc<std::sync::atomic::AtomicU64>,
) {
    use pmp_proto::v1::{InsertBatch, Transition};
    let mut c = ReplayClient::connect(format!("http://{addr}")).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let Ok(acks) = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await else {
        return;
    };
    let mut acks = acks.into_inner();
    let sender = tokio::spawn(async move {
        for sequence in 1u64.. {
            let transitions = (0..n)
                .map(|i| {
                    let v = (sequence * 1000 + i as u64) as f32;
                    let b: Vec<u8> = (0..8).flat_map(|_| v.to_le_bytes()).collect();
                    Transition {
                        embedding: b.clone(),
                        action: (i % 20) as u32,
                        reward: -1.0,
                        next_embedding: b,
                        done: false,
                        priority: 0.0,
                    }
                })
                .collect();
            let b = InsertBatch {
                actor_id: id.clone(),
                sequence,
                phase: 0,
                transitions,
                timeout_ms: 0,
            };
            if tx.send(b).await.is_err() {
                return;
            }
            sent.store(sequence, std::sync::atomic::Ordering::Release);
        }
    });
    while let Ok(Some(a)) = acks.message().await {
        assert!(!a.duplicate && a.stored as usize == n, "{a:?}");
        acked.store(a.sequence, std::sync::atomic::Ordering::Release);
    }
    sender.abort();
}

/// SIGKILL, not SIGTERM: no final snapshot, nothing flushed at exit. Everything the replay
/// acknowledged to four concurrent streams must come back from its log after a restart, once.
#[test]
fn a_replay_killed_with_sigkill_keeps_every_transition_it_acknowledged() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    let dir = tempfile::tempdir().unwrap();
    let snap = dir.path().join("replay.snap");
    let cmd = |listen: &str| {
        let mut c = pmp();
        c.args(["replay", "--listen", listen, "--metrics-listen", "off"])
            .args(["--capacity", "1000000", "--snapshot-every-s", "3600"])
            .arg("--snapshot")
            .arg(&snap)
            .env("PMP_LOG", "info");
        c
    };
    let mut replay = Proc::start("replay", cmd("127.0.0.1:0"));
    let addr = replay.wait_addr(Duration::from_secs(30));
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let n = 64;
    let acked: Vec<Arc<AtomicU64>> = (0..4).map(|_| Arc::new(AtomicU64::new(0))).collect();
    let sent: Vec<Arc<AtomicU64>> = (0..4).map(|_| Arc::new(AtomicU64::new(0))).collect();
    let tasks: Vec<_> = (0..4)
        .map(|i| {
            let (a, s) = (Arc::clone(&acked[i]), Arc::clone(&sent[i]));
            rt.spawn(insert_until_gone(addr.clone(), format!("s{i}#secret"), n, a, s))
        })
        .collect();
    let t0 = Instant::now();
    while acked.iter().map(|a| a.load(Ordering::Acquire)).sum::<u64>() < 400 {
        assert!(t0.elapsed() < Duration::from_secs(60), "inserts too slow:\n{}", replay.text());
        std::thread::sleep(Duration::from_millis(5));
    }
    // Killed while all four streams are inserting.
    replay.child.kill().unwrap();
    let _ = replay.child.wait();
    for t in tasks {
        let _ = rt.block_on(t);
    }
    let acked: Vec<u64> = acked.iter().map(|a| a.load(Ordering::Acquire)).collect();
    let sent: Vec<u64> = sent.iter().map(|a| a.load(Ordering::Acquire)).collect();
    let mut replay2 = Proc::start("replay-2", cmd(&addr));
    assert_eq!(replay2.wait_addr(Duration::from_secs(60)), addr);
    let stats = replay_stats(&rt, &addr);
    let mut stored = 0;
    for (i, &a) in acked.iter().enumerate() {
        let rec = stats
            .actors
            .iter()
            .find(|r| r.actor_id == format!("s{i}#secr…"))
            .unwrap_or_else(|| panic!("stream s{i} lost: {stats:?}\n{}", replay2.text()));
        // Acknowledged means stored; batches logged whose acknowledgements were still on
        // their way may be there too (a client resends them and hears "duplicate").
        assert!(rec.last_sequence >= a, "s{i}: acknowledged {a}, recovered {}", rec.last_sequence);
        assert!(
            rec.last_sequence <= sent[i],
            "s{i}: recovered {} of {} sent",
            rec.last_sequence,
            sent[i]
        );
        assert_eq!(rec.transitions, rec.last_sequence * n as u64, "s{i}");
        stored += rec.transitions;
    }
    assert_eq!((stats.size, stats.inserts), (stored, stored), "{stats:?}");
    assert!(replay2.text().contains("replay log replayed"), "{}", replay2.text());
    replay2.stop();
}

/// A learner whose updates cannot go on must say so and stop (a supervisor restarts it), not
/// keep answering SERVING with a dead update thread. Rewards of 3e38 are finite, so a replay
/// told to accept them (`--max-abs-value 3e38`; the default bound 1e6 refuses them) hands the
/// learner batches whose loss is infinite: each is skipped without touching the weights, and
/// a hundred in a row end the learner with an error.
#[test]
fn a_learner_fed_only_poisoned_batches_skips_them_then_exits_with_an_error() {
    use pmp_proto::v1::{InsertBatch, Transition};
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let rt = rt();
    let mut rc = pmp();
    rc.args(["replay", "--listen", "127.0.0.1:0", "--metrics-listen", "off"])
        .args(["--max-abs-value", "3e38"]);
    let mut replay = Proc::start("replay", rc);
    let raddr = replay.wait_addr(Duration::from_secs(30));
    let mut learner = Proc::start(
        "learner",
        learner_cmd(&raddr, &dir.path().join("learner"), &cache, 1000, 60.0),
    );
    let laddr = learner.wait_addr(Duration::from_secs(120));
    let dim = rt.block_on(async {
        let mut c = LearnerClient::connect(format!("http://{laddr}")).await.unwrap();
        model_dim(&mut c).await
    });
    rt.block_on(async {
        let mut c = ReplayClient::connect(format!("http://{raddr}")).await.unwrap();
        let b: Vec<u8> = (0..dim).flat_map(|_| 0.5f32.to_le_bytes()).collect();
        let t = Transition {
            embedding: b.clone(),
            action: 1,
            reward: 3e38,
            next_embedding: b,
            done: false,
            priority: 0.0,
        };
        let batch = InsertBatch {
            actor_id: "poison".into(),
            sequence: 1,
            phase: 0,
            transitions: vec![t; 400],
            timeout_ms: 0,
        };
        let mut acks = c.insert(tokio_stream::iter(vec![batch])).await.unwrap().into_inner();
        assert_eq!(acks.message().await.unwrap().unwrap().stored, 400);
    });
    let st = learner.wait_exit(Duration::from_secs(120));
    let log = learner.text();
    assert!(!st.success(), "the learner must fail:\n{log}");
    assert!(log.contains("update skipped"), "{log}");
    assert!(log.contains("100 batches in a row gave a non-finite loss"), "{log}");
    replay.term();
    let _ = replay.wait_exit(Duration::from_secs(30));
}

/// A learner killed with SIGKILL mid-phase and restarted with the same --out continues from
/// its newest checkpoint: the update count (so weights versions never roll back), the
/// curriculum's progress, and its checkpoints are kept rather than pruned as old; the actor
/// and the replay carry on without a restart and the curriculum finishes.
#[test]
fn a_learner_killed_with_sigkill_resumes_from_its_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let out = dir.path().join("learner");
    let rt = rt();
    let Service { mut replay, raddr, mut learner, laddr, mut actor } =
        start_service(dir.path(), "learner", 1000, 60.0);
    let t0 = Instant::now();
    let killed_at = loop {
        let u = learner_status(&rt, &laddr).map_or(0, |s| s.updates);
        if u >= 450 {
            break u;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "no updates:\n{}\n{}",
            learner.text(),
            actor.text()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    learner.child.kill().unwrap();
    let _ = learner.child.wait();
    let mut learner2 =
        Proc::start("learner-2", learner_cmd_on(&laddr, &raddr, &out, &cache, 1000, 60.0));
    assert_eq!(learner2.wait_addr(Duration::from_secs(120)), laddr);
    let resumed = learner_status(&rt, &laddr).expect("status after the restart");
    // Checkpoints every 100 updates: at most 100 updates (plus those in flight) are redone.
    assert!(
        resumed.updates >= killed_at.saturating_sub(150) / 100 * 100 && resumed.updates > 0,
        "resumed at {} after a kill at {killed_at}:\n{}",
        resumed.updates,
        learner2.text()
    );
    assert!(learner2.text().contains("learner resumed from its checkpoint"), "{}", learner2.text());
    let st = wait_done(
        &rt,
        &laddr,
        &mut [&mut replay, &mut learner2, &mut actor],
        Duration::from_secs(400),
    );
    assert!(st.updates >= 1000, "{st:?}");
    // The checkpoints written after the restart were kept (the old ones do not outrank them).
    let names: Vec<String> = std::fs::read_dir(out.join("checkpoints"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().to_string()))
        .collect();
    assert!(names.iter().any(|n| n.starts_with("ddqn-p0-")), "{names:?}");
    let newest = names
        .iter()
        .filter_map(|n| n.strip_prefix("ddqn-u").and_then(|v| v.parse::<u64>().ok()))
        .max()
        .unwrap_or(0);
    assert!(
        newest > killed_at,
        "newest periodic checkpoint {newest}, killed at {killed_at}: {names:?}"
    );
    // The actor rode through the restart.
    assert!(actor.child.try_wait().unwrap().is_none_or(|s| s.success()), "{}", actor.text());
    actor.term();
    let _ = actor.wait_exit(Duration::from_secs(30));
    learner2.stop();
    replay.term();
    let _ = replay.wait_exit(Duration::from_secs(30));
}

/// Resident memory of a process, bytes (Linux `/proc/PID/status`).
fn rss_bytes(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

/// 32 concurrent insert streams (the scale of 32 actors) and 2 samplers against one `pmp
/// replay` process on loopback, for a few seconds: every acknowledged transition is stored
/// exactly once, latencies stay bounded, and memory grows by the items, not by the streams.
/// Prints the figures the README quotes.
#[test]
fn thirty_two_streams_against_one_replay_store_exactly_what_was_acknowledged() {
    use pmp_proto::v1::{InsertBatch, SampleRequest, Transition};
    use std::sync::{Arc, Mutex};
    const STREAMS: usize = 32;
    const BATCH: usize = 64;
    const DIM: usize = 72;
    // Per stream: about 80 MB of log and 130 MB of table in all.
    const MAX_BATCHES: u64 = 100;
    let dir = tempfile::tempdir().unwrap();
    let mut c = pmp();
    c.args(["replay", "--listen", "127.0.0.1:0", "--metrics-listen", "off"])
        .args(["--capacity", "2000000", "--snapshot-every-s", "3600"])
        .arg("--snapshot")
        .arg(dir.path().join("replay.snap"));
    let mut replay = Proc::start("replay", c);
    let addr = replay.wait_addr(Duration::from_secs(30));
    let pid = replay.child.id();
    let rss0 = rss_bytes(pid);
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let run_for = Duration::from_secs(2);
    let latencies = Arc::new(Mutex::new(Vec::<f64>::new()));
    let sample_latencies = Arc::new(Mutex::new(Vec::<f64>::new()));
    let t0 = Instant::now();
    let (acked, sampled, insert_secs): (Vec<u64>, u64, f64) = rt.block_on(async {
        let mut tasks = Vec::new();
        for k in 0..STREAMS {
            let (addr, lat) = (addr.clone(), Arc::clone(&latencies));
            tasks.push(tokio::spawn(async move {
                let mut c = ReplayClient::connect(format!("http://{addr}")).await.unwrap();
                let id = format!("load-{k}#{k:032x}");
                let (tx, rx) = tokio::sync::mpsc::channel::<InsertBatch>(8);
                let mut acks = c
                    .insert(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await
                    .unwrap()
                    .into_inner();
                let sent_at = Arc::new(Mutex::new(std::collections::VecDeque::<Instant>::new()));
                let s2 = Arc::clone(&sent_at);
                let sender = tokio::spawn(async move {
                    let v: Vec<u8> = (0..DIM).flat_map(|i| (i as f32).to_le_bytes()).collect();
                    let t = Transition {
                        embedding: v.clone(),
                        action: 2,
                        reward: -1.0,
                        next_embedding: v,
                        done: false,
                        priority: 0.0,
                    };
                    let mut seq = 0u64;
                    while t0.elapsed() < run_for && seq < MAX_BATCHES {
                        seq += 1;
                        let b = InsertBatch {
                            actor_id: id.clone(),
                            sequence: seq,
                            phase: 0,
                            transitions: vec![t.clone(); BATCH],
                            timeout_ms: 0,
                        };
                        s2.lock().unwrap().push_back(Instant::now());
                        if tx.send(b).await.is_err() {
                            break;
                        }
                    }
                });
                let mut n = 0u64;
                while let Ok(Some(a)) = acks.message().await {
                    assert!(!a.duplicate);
                    n += u64::from(a.stored);
                    if let Some(t) = sent_at.lock().unwrap().pop_front() {
                        lat.lock().unwrap().push(t.elapsed().as_secs_f64() * 1e3);
                    }
                }
                sender.await.unwrap();
                n
            }));
        }
        let mut samplers = Vec::new();
        for _ in 0..2 {
            let (addr, lat) = (addr.clone(), Arc::clone(&sample_latencies));
            samplers.push(tokio::spawn(async move {
                let mut c = ReplayClient::connect(format!("http://{addr}")).await.unwrap();
                let mut n = 0u64;
                while t0.elapsed() < run_for {
                    let t = Instant::now();
                    if let Ok(r) =
                        c.sample(SampleRequest { batch_size: 256, timeout_ms: 1000 }).await
                    {
                        n += r.into_inner().transitions.len() as u64;
                        lat.lock().unwrap().push(t.elapsed().as_secs_f64() * 1e3);
                    }
                }
                n
            }));
        }
        let mut acked = Vec::new();
        for t in tasks {
            acked.push(t.await.unwrap());
        }
        let insert_secs = t0.elapsed().as_secs_f64();
        let mut sampled = 0;
        for s in samplers {
            sampled += s.await.unwrap();
        }
        (acked, sampled, insert_secs)
    });
    let secs = t0.elapsed().as_secs_f64();
    let stats = replay_stats(&rt, &addr);
    let total: u64 = acked.iter().sum();
    assert_eq!(stats.size, total, "stored = acknowledged, exactly");
    assert_eq!(stats.inserts, total);
    assert_eq!(stats.duplicate_batches, 0);
    assert_eq!(stats.actors.len(), STREAMS);
    for (k, a) in acked.iter().enumerate() {
        let rec =
            stats.actors.iter().find(|r| r.actor_id.starts_with(&format!("load-{k}#"))).unwrap();
        assert_eq!(rec.transitions, *a, "stream {k}");
        assert!(*a > 0, "stream {k} starved");
    }
    let pct = |v: &Mutex<Vec<f64>>, q: f64| {
        let mut v = v.lock().unwrap().clone();
        v.sort_by(f64::total_cmp);
        v.get(((v.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(f64::NAN)
    };
    let (p50, p99) = (pct(&latencies, 0.5), pct(&latencies, 0.99));
    let (s50, s99) = (pct(&sample_latencies, 0.5), pct(&sample_latencies, 0.99));
    let rss1 = rss_bytes(pid);
    let grown = rss1.saturating_sub(rss0) as f64;
    let item_bytes = stats.bytes as f64;
    eprintln!(
        "load: {STREAMS} streams x {MAX_BATCHES} batches of {BATCH} (dim {DIM}) in {insert_secs:.1} s, \
         2 samplers x 256 for {secs:.1} s: {:.0} inserts/s, {:.0} sampled/s; insert ack p50 {p50:.1} ms p99 {p99:.1} ms; sample p50 \
         {s50:.1} ms p99 {s99:.1} ms; {} stored = {} acknowledged; RSS {:.0} -> {:.0} MB ({:.0} B per \
         stored item, the table counts {:.0})",
        total as f64 / insert_secs,
        sampled as f64 / secs,
        stats.size,
        total,
        rss0 as f64 / 1e6,
        rss1 as f64 / 1e6,
        grown / total.max(1) as f64,
        stats.bytes_per_item,
    );
    assert!(p99 < 5_000.0, "insert p99 {p99} ms");
    // The server holds the items plus bounded per-stream buffers (64 acks, 8 batches in flight).
    assert!(
        grown < item_bytes * 2.0 + STREAMS as f64 * 4e6,
        "RSS grew by {grown} bytes for {item_bytes} bytes of items"
    );
    replay.stop();
}

/// With --auth-tokens every call but health needs a bearer token of a role that may make it:
/// no token or an unknown one is UNAUTHENTICATED, a reader may not insert and an actor may
/// not reset (PERMISSION_DENIED). A learner holding the admin token and an actor holding an
/// actor token train through both servers, and a reader token queries the checkpoints.
#[test]
fn tokens_let_in_only_the_roles_that_may_make_each_call() {
    use pmp_proto::v1::{InsertBatch, ResetRequest};
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let tokens = dir.path().join("tokens");
    std::fs::write(
        &tokens,
        "admin admin-0123456789abcdef\nactor actor-0123456789abcdef\nreader reader-0123456789abcdef\n",
    )
    .unwrap();
    let tok = |name: &str| {
        let p = dir.path().join(format!("{name}.token"));
        std::fs::write(&p, format!("{name}-0123456789abcdef\n")).unwrap();
        p
    };
    let (admin, actor, reader) = (tok("admin"), tok("actor"), tok("reader"));
    let mut rc = replay_cmd("127.0.0.1:0", &dir.path().join("replay.snap"));
    rc.arg("--auth-tokens").arg(&tokens);
    let mut replay = Proc::start("replay", rc);
    let raddr = replay.wait_addr(Duration::from_secs(30));
    let rt = rt();
    let call = |token: Option<&str>, what: &str| -> tonic::Code {
        rt.block_on(async {
            let ch = pmp_proto::client::endpoint(&raddr).unwrap().connect().await.unwrap();
            let mut c = ReplayClient::with_interceptor(ch, move |mut r: tonic::Request<()>| {
                if let Some(t) = token {
                    r.metadata_mut()
                        .insert("authorization", format!("Bearer {t}").parse().unwrap());
                }
                Ok(r)
            });
            let r = match what {
                "stats" => c.stats(StatsRequest {}).await.map(drop),
                "reset" => c
                    .reset(ResetRequest { phase: 0, keep_items: false, embedding_dim: 0 })
                    .await
                    .map(drop),
                _ => {
                    let b = InsertBatch {
                        actor_id: "x#0123456789".into(),
                        sequence: 1,
                        ..Default::default()
                    };
                    match c.insert(tokio_stream::iter(vec![b])).await {
                        Ok(s) => s.into_inner().message().await.map(drop),
                        Err(e) => Err(e),
                    }
                }
            };
            r.err().map_or(tonic::Code::Ok, |e| e.code())
        })
    };
    use tonic::Code::{Ok as Fine, PermissionDenied, Unauthenticated};
    assert_eq!(call(None, "stats"), Unauthenticated);
    assert_eq!(call(Some("not-a-token-at-all-000"), "stats"), Unauthenticated);
    assert_eq!(call(Some("reader-0123456789abcdef"), "stats"), Fine);
    assert_eq!(call(Some("reader-0123456789abcdef"), "insert"), PermissionDenied);
    assert_eq!(call(Some("actor-0123456789abcdef"), "insert"), Fine);
    assert_eq!(call(Some("actor-0123456789abcdef"), "reset"), PermissionDenied);
    assert_eq!(call(Some("admin-0123456789abcdef"), "reset"), Fine);
    // Health needs no token.
    let h = pmp().args(["health", &format!("http://{raddr}")]).output().unwrap();
    assert!(h.status.success(), "{}", String::from_utf8_lossy(&h.stderr));
    // The whole service with tokens.
    let mut lc = learner_cmd(&raddr, &dir.path().join("learner"), &cache, 200, 60.0);
    lc.arg("--auth-tokens").arg(&tokens).arg("--token-file").arg(&admin);
    let mut learner = Proc::start("learner", lc);
    let laddr = learner.wait_addr(Duration::from_secs(120));
    let mut ac = actor_cmd("a0", &raddr, &laddr, &cache);
    ac.env("PMP_TOKEN_FILE", &actor);
    let mut a0 = Proc::start("actor-0", ac);
    let without = pmp()
        .args(["checkpoints", "list", "--learner", &format!("http://{laddr}")])
        .output()
        .unwrap();
    assert!(!without.status.success());
    assert!(
        String::from_utf8_lossy(&without.stderr).contains("Bearer"),
        "{}",
        String::from_utf8_lossy(&without.stderr)
    );
    let t0 = Instant::now();
    loop {
        let out = pmp()
            .args(["status", "--learner", &format!("http://{laddr}"), "--json"])
            .arg("--token-file")
            .arg(&reader)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        if v["updates"].as_u64().unwrap_or(0) >= 100 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(180),
            "no training with tokens: {v}\n{}\n{}",
            learner.text(),
            a0.text()
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    a0.term();
    let _ = a0.wait_exit(Duration::from_secs(30));
    learner.stop();
    replay.term();
    let _ = replay.wait_exit(Duration::from_secs(30));
}

/// A replay that stops answering for 30 s (SIGSTOP: its port stays open, nothing replies,
/// as behind a dead link) and then comes back costs no acknowledged transition and no actor
/// process: the actor waits, keeps its lease, and goes on; the curriculum finishes and what
/// the actor was told is stored is stored, once.
#[test]
fn a_replay_unreachable_for_thirty_seconds_costs_nothing_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let rt = rt();
    let Service { mut replay, raddr, mut learner, laddr, actor: mut a0 } =
        start_service(dir.path(), "learner", 600, 120.0);
    let t0 = Instant::now();
    while replay_stats(&rt, &raddr).inserts < 300 {
        assert!(t0.elapsed() < Duration::from_secs(120), "no inserts:\n{}", a0.text());
        std::thread::sleep(Duration::from_millis(100));
    }
    let pid = replay.child.id().to_string();
    assert!(Command::new("kill").args(["-STOP", &pid]).status().unwrap().success());
    std::thread::sleep(Duration::from_secs(30));
    assert!(
        a0.child.try_wait().unwrap().is_none(),
        "the actor died while the replay was away:\n{}",
        a0.text()
    );
    assert!(Command::new("kill").args(["-CONT", &pid]).status().unwrap().success());
    let before = replay_stats(&rt, &raddr).inserts;
    let st =
        wait_done(&rt, &laddr, &mut [&mut replay, &mut learner, &mut a0], Duration::from_secs(400));
    assert!(st.finished);
    let after = replay_stats(&rt, &raddr);
    assert!(after.inserts > before, "inserts resumed: {before} -> {}", after.inserts);
    a0.stop();
    let r0 = actor_report(&mut a0);
    let stats = replay_stats(&rt, &raddr);
    let rec = stats.actors.iter().find(|a| a.actor_id.starts_with("a0#")).expect("a0 in the table");
    assert_eq!(rec.transitions, r0["transitions_acked"].as_u64().unwrap(), "{stats:?} {r0}");
    learner.stop();
    replay.stop();
}

/// A catalogue of bad messages, one or more per RPC of both servers, from a real client:
/// each gets the status code that says what kind of mistake it is, with a message naming the
/// field, and neither server panics or stops serving.
#[test]
fn bad_messages_to_every_rpc_get_the_code_that_names_the_mistake() {
    use pmp_proto::v1::{
        ActRequest, CompleteLeaseRequest, DownloadRequest, EpisodeResult, GetCheckpointRequest,
        InsertBatch, LeaseRequest, RegisterRequest, ResetRequest, SampleRequest, Transition,
        UpdatePrioritiesRequest,
    };
    use tonic::Code::{self, FailedPrecondition, InvalidArgument, NotFound, PermissionDenied};
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let rt = rt();
    let mut replay =
        Proc::start("replay", replay_cmd("127.0.0.1:0", &dir.path().join("replay.snap")));
    let raddr = replay.wait_addr(Duration::from_secs(30));
    let mut learner = Proc::start(
        "learner",
        learner_cmd(&raddr, &dir.path().join("learner"), &cache, 100_000, 60.0),
    );
    let laddr = learner.wait_addr(Duration::from_secs(120));
    let t = |emb: usize, action: u32, reward: f32, v: f32| Transition {
        embedding: (0..emb).flat_map(|_| v.to_le_bytes()).collect(),
        action,
        reward,
        next_embedding: (0..emb).flat_map(|_| v.to_le_bytes()).collect(),
        done: false,
        priority: 0.0,
    };
    let batch = |id: &str, seq: u64, phase: u32, ts: Vec<Transition>| InsertBatch {
        actor_id: id.into(),
        sequence: seq,
        phase,
        transitions: ts,
        timeout_ms: 500,
    };
    let mut failures = Vec::new();
    let mut check = |what: &str, got: Result<(), tonic::Status>, want: Code, needle: &str| match got
    {
        Err(e) if e.code() == want && e.message().contains(needle) => {}
        other => failures.push(format!("{what}: wanted {want:?} with `{needle}`, got {other:?}")),
    };
    rt.block_on(async {
        let mut r = ReplayClient::connect(format!("http://{raddr}")).await.unwrap();
        let mut l = LearnerClient::connect(format!("http://{laddr}")).await.unwrap();
        // The model's embedding size (the learner sets the replay's at start).
        let dim = model_dim(&mut l).await;
        let t0 = Instant::now();
        while replay_stats_async(&mut r).await.embedding_dim as usize != dim {
            assert!(t0.elapsed() < Duration::from_secs(30), "the learner did not set the size");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        // A good stream first, so that the table has a size and a stream to break.
        let insert = |b: InsertBatch| {
            let mut r = r.clone();
            async move {
                let mut acks = r.insert(tokio_stream::iter(vec![b])).await?.into_inner();
                acks.message().await.map(drop)
            }
        };
        insert(batch("good#0000000000", 1, 0, vec![t(dim, 1, -1.0, 0.5)])).await.unwrap();
        check(
            "Insert empty id",
            insert(batch("", 1, 0, vec![])).await,
            InvalidArgument,
            "actor_id",
        );
        check(
            "Insert long id",
            insert(batch(&"x".repeat(200), 1, 0, vec![])).await,
            InvalidArgument,
            "actor_id",
        );
        check(
            "Insert short embedding",
            insert(batch("b1", 1, 0, vec![t(dim - 1, 1, 0.0, 0.5)])).await,
            InvalidArgument,
            "transitions[0].embedding",
        );
        check(
            "Insert NaN",
            insert(batch("b2", 1, 0, vec![t(dim, 1, 0.0, f32::NAN)])).await,
            InvalidArgument,
            "NaN",
        );
        check(
            "Insert action 25",
            insert(batch("b3", 1, 0, vec![t(dim, 25, 0.0, 0.5)])).await,
            InvalidArgument,
            "action 25",
        );
        check(
            "Insert reward 3e38",
            insert(batch("b4", 1, 0, vec![t(dim, 1, 3e38, 0.5)])).await,
            InvalidArgument,
            "reward",
        );
        check(
            "Insert too many",
            insert(batch("b5", 1, 0, vec![t(dim, 1, 0.0, 0.5); 9000])).await,
            InvalidArgument,
            "limit is 8192",
        );
        check(
            "Insert phase ahead",
            insert(batch("b6", 1, 1000, vec![t(dim, 1, 0.0, 0.5)])).await,
            FailedPrecondition,
            "ahead",
        );
        check(
            "Insert gap",
            insert(batch("good#0000000000", 5, 0, vec![])).await,
            FailedPrecondition,
            "expected 2",
        );
        check(
            "Insert new stream at 7",
            insert(batch("b7", 7, 0, vec![])).await,
            FailedPrecondition,
            "expected 1",
        );
        check(
            "Sample 0",
            r.sample(SampleRequest { batch_size: 0, timeout_ms: 100 }).await.map(drop),
            InvalidArgument,
            "batch_size",
        );
        check(
            "Sample 10^6",
            r.sample(SampleRequest { batch_size: 1_000_000, timeout_ms: 100 }).await.map(drop),
            InvalidArgument,
            "batch_size",
        );
        let up =
            |keys: Vec<u64>, priorities: Vec<f32>| UpdatePrioritiesRequest { keys, priorities };
        check(
            "UpdatePriorities lengths",
            r.update_priorities(up(vec![0, 1], vec![1.0])).await.map(drop),
            InvalidArgument,
            "priorities",
        );
        check(
            "UpdatePriorities negative",
            r.update_priorities(up(vec![0], vec![-1.0])).await.map(drop),
            InvalidArgument,
            "priorities[0]",
        );
        check(
            "Reset 2^32-1",
            r.reset(ResetRequest { phase: u32::MAX, keep_items: false, embedding_dim: 0 })
                .await
                .map(drop),
            FailedPrecondition,
            "limit",
        );
        check(
            "Register empty id",
            l.register(RegisterRequest { actor_id: String::new(), envs: 1 }).await.map(drop),
            InvalidArgument,
            "actor_id",
        );
        check(
            "Register 10^9 envs",
            l.register(RegisterRequest { actor_id: "a".into(), envs: 1_000_000_000 })
                .await
                .map(drop),
            InvalidArgument,
            "envs",
        );
        let lease = |max: u32| LeaseRequest {
            actor_id: "a".into(),
            request_id: 1,
            max_episodes: max,
            renew: vec![],
        };
        check(
            "LeaseEpisodes 0",
            l.lease_episodes(lease(0)).await.map(drop),
            InvalidArgument,
            "max_episodes",
        );
        check(
            "LeaseEpisodes unregistered",
            l.lease_episodes(lease(1)).await.map(drop),
            FailedPrecondition,
            "not registered",
        );
        let done = |lease_id: u64, ret: f64, env_steps: u64| CompleteLeaseRequest {
            actor_id: "a".into(),
            lease_id,
            results: vec![EpisodeResult {
                episode: 0,
                episode_return: ret,
                steps: 1,
                demonstration: false,
                ..Default::default()
            }],
            env_steps,
            ..Default::default()
        };
        check(
            "CompleteLease unknown",
            l.complete_lease(done(987_654, 0.0, 1)).await.map(drop),
            NotFound,
            "never granted",
        );
        check(
            "CompleteLease NaN",
            l.complete_lease(done(1, f64::NAN, 1)).await.map(drop),
            InvalidArgument,
            "episode_return",
        );
        let mut poisoned = done(1, 0.0, 1);
        poisoned.results[0].r_imit = f64::INFINITY;
        check(
            "CompleteLease infinite r_imit",
            l.complete_lease(poisoned).await.map(drop),
            InvalidArgument,
            "results[0].r_imit",
        );
        check(
            "CompleteLease 10^18 steps",
            l.complete_lease(done(1, 0.0, 1_000_000_000_000_000_000)).await.map(drop),
            InvalidArgument,
            "env_steps",
        );
        l.register(RegisterRequest { actor_id: "owner".into(), envs: 1 }).await.unwrap();
        let granted = l
            .lease_episodes(LeaseRequest {
                actor_id: "owner".into(),
                request_id: 1,
                max_episodes: 1,
                renew: vec![],
            })
            .await
            .unwrap()
            .into_inner();
        assert!(granted.lease_id > 0, "{granted:?}");
        check(
            "CompleteLease not yours",
            l.complete_lease(done(granted.lease_id, 0.0, 1)).await.map(drop),
            PermissionDenied,
            "another actor",
        );
        for name in ["../../etc/passwd", "/etc", ".hidden", ""] {
            check(
                &format!("GetCheckpoint {name:?}"),
                l.get_checkpoint(GetCheckpointRequest { name: name.into() }).await.map(drop),
                InvalidArgument,
                "plain directory name",
            );
            let dl = match l.download_checkpoint(DownloadRequest { name: name.into() }).await {
                Ok(s) => s.into_inner().message().await.map(drop),
                Err(e) => Err(e),
            };
            check(
                &format!("DownloadCheckpoint {name:?}"),
                dl,
                InvalidArgument,
                "plain directory name",
            );
        }
        check(
            "GetCheckpoint missing",
            l.get_checkpoint(GetCheckpointRequest { name: "nope".into() }).await.map(drop),
            NotFound,
            "no checkpoint named",
        );
        let grid = vec![0u8; 60 * 13 * 3 * 4];
        let act = |grids: Vec<Vec<u8>>, ego: Vec<f32>| ActRequest {
            checkpoint: String::new(),
            grids,
            ego,
        };
        check(
            "Act bad grid",
            l.act(act(vec![vec![1, 2, 3]], vec![])).await.map(drop),
            InvalidArgument,
            "Act",
        );
        check(
            "Act ego 1e38",
            l.act(act(vec![grid.clone()], vec![1e38; EGO_FEATURES])).await.map(drop),
            InvalidArgument,
            "ego[0]",
        );
        check(
            "Act ego count",
            l.act(act(vec![grid.clone()], vec![0.0; 3])).await.map(drop),
            InvalidArgument,
            "ego",
        );
        check(
            "Act 5000 grids",
            l.act(act(vec![grid.clone(); 5000], vec![])).await.map(drop),
            InvalidArgument,
            "grids",
        );
        check(
            "Act unknown checkpoint",
            l.act(ActRequest {
                checkpoint: "nope".into(),
                grids: vec![grid],
                ego: vec![0.0; EGO_FEATURES],
            })
            .await
            .map(drop),
            NotFound,
            "nope",
        );
        // Both still serve.
        r.stats(StatsRequest {}).await.unwrap();
        l.status(StatusRequest {}).await.unwrap();
    });
    assert!(
        failures.is_empty(),
        "{}\n--- replay\n{}\n--- learner\n{}",
        failures.join("\n"),
        replay.text(),
        learner.text()
    );
    assert!(
        replay.child.try_wait().unwrap().is_none() && learner.child.try_wait().unwrap().is_none()
    );
    let logs = format!("{}\n{}", replay.text(), learner.text());
    assert!(!logs.contains("panicked"), "{logs}");
    learner.stop();
    replay.stop();
}

/// An actor whose learner comes back without it (a learner started afresh, or from a
/// checkpoint older than the actor's registration) is told it is not registered when it asks
/// for episodes; it registers again and goes on, without a restart of its own.
#[test]
fn an_actor_registers_again_with_a_learner_that_forgot_it() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let rt = rt();
    let Service { mut replay, raddr, mut learner, laddr, actor: mut a0 } =
        start_service(dir.path(), "l1", 100_000, 60.0);
    let t0 = Instant::now();
    while learner_status(&rt, &laddr).map_or(0, |s| s.updates) < 50 {
        assert!(t0.elapsed() < Duration::from_secs(180), "no updates:\n{}", a0.text());
        std::thread::sleep(Duration::from_millis(100));
    }
    learner.child.kill().unwrap();
    let _ = learner.child.wait();
    // Another output directory: a learner that knows nothing of the actor.
    let mut learner2 = Proc::start(
        "learner-2",
        learner_cmd_on(&laddr, &raddr, &dir.path().join("l2"), &cache, 100_000, 60.0),
    );
    assert_eq!(learner2.wait_addr(Duration::from_secs(120)), laddr);
    let t1 = Instant::now();
    loop {
        if let Some(s) = learner_status(&rt, &laddr)
            && s.actors >= 1
            && s.env_steps > 0
        {
            break;
        }
        assert!(a0.child.try_wait().unwrap().is_none(), "the actor exited:\n{}", a0.text());
        assert!(
            t1.elapsed() < Duration::from_secs(120),
            "the actor did not come back:\n{}\n{}",
            a0.text(),
            learner2.text()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(a0.text().contains("registering again"), "{}", a0.text());
    a0.stop();
    learner2.term();
    let _ = learner2.wait_exit(Duration::from_secs(30));
    replay.term();
    let _ = replay.wait_exit(Duration::from_secs(30));
}

/// A learner whose checkpoint directory cannot be written (a full disk, a lost mount) says
/// so and keeps training and serving; the checkpoints written before stay, and once the
/// directory is back the next checkpoint is written.
#[test]
fn a_learner_that_cannot_write_checkpoints_keeps_training_and_serving() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("learner");
    let rt = rt();
    let Service { mut replay, raddr: _, mut learner, laddr, actor: mut a0 } =
        start_service(dir.path(), "learner", 100_000, 60.0);
    let updates =
        |rt: &tokio::runtime::Runtime| learner_status(rt, &laddr).map_or(0, |s| s.updates);
    let t0 = Instant::now();
    while updates(&rt) < 150 {
        assert!(t0.elapsed() < Duration::from_secs(180), "no updates:\n{}", a0.text());
        std::thread::sleep(Duration::from_millis(100));
    }
    // The checkpoint directory turns into a file: every write there fails.
    let ck = out.join("checkpoints");
    let aside = out.join("checkpoints.aside");
    std::fs::rename(&ck, &aside).unwrap();
    std::fs::write(&ck, b"not a directory").unwrap();
    let broken_at = updates(&rt);
    let t1 = Instant::now();
    while updates(&rt) < broken_at + 250 {
        assert!(
            learner.child.try_wait().unwrap().is_none(),
            "the learner died:\n{}",
            learner.text()
        );
        assert!(t1.elapsed() < Duration::from_secs(180), "training stopped:\n{}", learner.text());
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(learner.text().contains("checkpoint failed; training goes on"), "{}", learner.text());
    // Back: the old checkpoints are there and a new one is written.
    std::fs::remove_file(&ck).unwrap();
    std::fs::rename(&aside, &ck).unwrap();
    let back_at = updates(&rt);
    let t2 = Instant::now();
    loop {
        let newest = std::fs::read_dir(&ck)
            .unwrap()
            .filter_map(|e| {
                e.ok()?.file_name().to_string_lossy().strip_prefix("ddqn-u")?.parse::<u64>().ok()
            })
            .max()
            .unwrap_or(0);
        if newest > back_at {
            break;
        }
        assert!(
            t2.elapsed() < Duration::from_secs(180),
            "no checkpoint after the directory came back"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    a0.term();
    let _ = a0.wait_exit(Duration::from_secs(30));
    learner.stop();
    replay.term();
    let _ = replay.wait_exit(Duration::from_secs(30));
}

#[test]
fn pmp_local_runs_every_role_as_a_process_and_stops_them_all_on_ctrl_c() {
    let dir = tempfile::tempdir().unwrap();
    let mut cmd = pmp();
    cmd.args([
        "local",
        "--envs",
        "4",
        "--updates-per-phase",
        "1000000",
        "--progress-every",
        "1",
        "--min-replay",
        "300",
    ])
    .arg("--out")
    .arg(dir.path())
    .arg("--data")
    .arg(excerpt());
    let mut local = Proc::start("local", cmd);
    let t0 = Instant::now();
    loop {
        let text = local.text();
        let stepping = text
            .lines()
            .filter(|l| l.starts_with("[local]") && l.contains("env steps"))
            .any(|l| !l.contains("env steps 0 "));
        let prefixed = ["[replay] ", "[learner] ", "[actor-0] ", "[actor-1] "]
            .iter()
            .all(|p| text.contains(p));
        if stepping && prefixed {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "pmp local did not get going:\n{text}");
        std::thread::sleep(Duration::from_millis(200));
    }
    let children: Vec<u32> = String::from_utf8(
        Command::new("pgrep").arg("-P").arg(local.child.id().to_string()).output().unwrap().stdout,
    )
    .unwrap()
    .split_whitespace()
    .map(|p| p.parse().unwrap())
    .collect();
    assert_eq!(children.len(), 4, "replay, learner and two actors: {children:?}");
    let _ = Command::new("kill").arg("-INT").arg(local.child.id().to_string()).status();
    let stopping = Instant::now();
    let st = local.wait_exit(Duration::from_secs(60));
    // Actors stop first while the learner still publishes weights; none may need its
    // shutdown watchdog (15 s).
    assert!(
        stopping.elapsed() < Duration::from_secs(12),
        "stopping took {:?}:\n{}",
        stopping.elapsed(),
        local.text()
    );
    assert!(!local.text().contains("shutdown did not finish"), "{}", local.text());
    let text = local.text();
    assert!(!st.success() && text.contains("interrupted"), "{st}\n{text}");
    for pid in children {
        assert!(
            !Path::new(&format!("/proc/{pid}")).exists(),
            "process {pid} outlived pmp local:\n{text}"
        );
    }
    assert!(text.contains("[replay]") && text.contains("replay server stopped"), "{text}");
}
