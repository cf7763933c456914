//! The distributed system as real processes on 127.0.0.1: replay, learner and two actors,
//! a short training, the checkpoint API, and faults (a replay restart, an actor killed, a full
//! disk, a stalled learner, an actor cut off). This file holds the helpers (processes, commands, clients); the
//! tests are in `training`, `faults`, `full_disk`, `partition`, `stalls`, `tls`, `load` and `rpc`.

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

mod faults;
mod full_disk;
mod latency;
mod load;
mod partition;
mod rpc;
mod stalls;
mod tls;
mod training;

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

    /// Waits until the process's output holds `needle`, at most `within` (a line logged as an
    /// RPC is answered can reach the pipe after the answer reaches the test); panics with the
    /// output otherwise.
    fn wait_text(&mut self, needle: &str, within: Duration) {
        let t0 = Instant::now();
        while !self.text().contains(needle) {
            assert!(
                t0.elapsed() < within,
                "{} did not print `{needle}` in {within:?}:\n{}",
                self.name,
                self.log.join("\n")
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `n` transitions whose embeddings hold `dim` values numbered by the batch's `sequence`
/// (reward −1, actions cycling through the 20), for clients that insert on their own.
fn numbered_transitions(sequence: u64, n: usize, dim: usize) -> Vec<pmp_proto::v1::Transition> {
    (0..n)
        .map(|i| {
            let v = (sequence * 1000 + i as u64) as f32;
            let b: Vec<u8> = (0..dim).flat_map(|_| v.to_le_bytes()).collect();
            pmp_proto::v1::Transition {
                embedding: b.clone().into(),
                action: (i % 20) as u32,
                reward: -1.0,
                next_embedding: b.into(),
                done: false,
                priority: 0.0,
            }
        })
        .collect()
}

/// `addr` as a client address: `host:port` is plain text (`http://`), a URL stays as it is.
fn url(addr: &str) -> String {
    if addr.contains("://") { addr.to_string() } else { format!("http://{addr}") }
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
        .arg(url(replay))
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
    actor_cmd_with(id, replay, learner, cache, 4)
}

/// [`actor_cmd`] with `envs` environments.
fn actor_cmd_with(id: &str, replay: &str, learner: &str, cache: &Path, envs: u32) -> Command {
    let mut c = pmp();
    c.args(["actor", "--id", id, "--envs", &envs.to_string(), "--json"])
        .arg("--replay")
        .arg(url(replay))
        .arg("--learner")
        .arg(url(learner))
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

/// The value of an unlabelled sample `name` in a Prometheus text exposition.
fn sample(text: &str, name: &str) -> Option<f64> {
    text.lines().find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
}

/// The metric names (`pmp_…`) in the expressions of a Grafana dashboard's panels.
fn dashboard_metrics(json: &str) -> std::collections::BTreeSet<String> {
    let mut names = std::collections::BTreeSet::new();
    for (_, expr) in dashboard_queries(json) {
        names.extend(query_metrics(&expr).map(|(start, len)| expr[start..start + len].to_string()));
    }
    names
}

/// Every query of the dashboard `json`: (panel title, expression).
fn dashboard_queries(json: &str) -> Vec<(String, String)> {
    let v: serde_json::Value = serde_json::from_str(json).expect("the dashboard is JSON");
    let mut out = Vec::new();
    for panel in v["panels"].as_array().expect("panels") {
        for t in panel["targets"].as_array().expect("targets") {
            let expr = t["expr"].as_str().expect("expr");
            out.push((panel["title"].to_string(), expr.to_string()));
        }
    }
    out
}

/// Where the project's metric names stand in the query `expr`: (byte offset, length) of each.
fn query_metrics(expr: &str) -> impl Iterator<Item = (usize, usize)> + '_ {
    let mut at = 0;
    std::iter::from_fn(move || {
        let start = at + expr[at..].find("pmp_")?;
        let len = expr[start..]
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .unwrap_or(expr.len() - start);
        at = start + len;
        Some((start, len))
    })
}

/// The ways the dashboard's queries misuse a metric's type, as the services export it
/// (`# TYPE` lines of `exported`): a counter plotted raw (it only ever grows), a gauge or an
/// unknown metric under `rate`, `irate` or `increase` (meaningless on a value that goes down),
/// or any of these without a range selector. Empty when every query fits.
fn dashboard_type_errors(json: &str, exported: &str) -> Vec<String> {
    let types: std::collections::HashMap<&str, &str> = exported
        .lines()
        .filter_map(|l| l.strip_prefix("# TYPE "))
        .filter_map(|l| l.split_once(' '))
        .collect();
    let mut errors = Vec::new();
    for (title, expr) in dashboard_queries(json) {
        for (start, len) in query_metrics(&expr) {
            let name = &expr[start..start + len];
            let before = &expr[..start];
            let per_second = ["rate(", "irate(", "increase("].iter().any(|f| {
                before
                    .strip_suffix(f)
                    .is_some_and(|b| !b.ends_with(|c: char| c.is_ascii_alphanumeric() || c == '_'))
            });
            let ranged = expr[start + len..].starts_with('[');
            let kind = types.get(name).copied().unwrap_or("unknown");
            let problem = match (per_second, kind) {
                (true, "counter") if !ranged => Some("a rate without a range selector"),
                (true, "counter") => None,
                (true, _) => Some("a rate of a metric that is not a counter"),
                (false, "counter") => Some("a counter plotted raw"),
                (false, _) => None,
            };
            if let Some(problem) = problem {
                errors.push(format!("`{expr}` ({title}): {problem}: {name} is {kind}"));
            }
        }
    }
    errors
}

#[test]
fn the_dashboard_type_check_finds_each_misuse() {
    let exported = "# TYPE pmp_a_total counter\npmp_a_total 3\n# TYPE pmp_g gauge\npmp_g 1\n";
    let dashboard = |exprs: &[&str]| {
        let targets: Vec<_> = exprs.iter().map(|e| serde_json::json!({ "expr": e })).collect();
        serde_json::json!({ "panels": [{ "title": "p", "targets": targets }] }).to_string()
    };
    let good = dashboard(&["rate(pmp_a_total[1m])", "sum(irate(pmp_a_total[30s]))", "avg(pmp_g)"]);
    assert_eq!(dashboard_type_errors(&good, exported), Vec::<String>::new());
    for (bad, says) in [
        ("pmp_a_total", "a counter plotted raw"),
        ("rate(pmp_g[1m])", "not a counter"),
        ("increase(pmp_missing[5m])", "pmp_missing is unknown"),
        ("rate(pmp_a_total)", "without a range selector"),
    ] {
        let errors = dashboard_type_errors(&dashboard(&[bad]), exported);
        assert_eq!(errors.len(), 1, "{bad}: {errors:?}");
        assert!(errors[0].contains(says), "{bad}: {errors:?}");
    }
}

fn metrics_addr(p: &mut Proc) -> String {
    let text = p.text();
    let line = text.lines().find(|l| l.contains(" listening on ")).unwrap().to_string();
    line.split("(metrics ").nth(1).unwrap().trim_end_matches(')').to_string()
}

/// The transitions the replay holds of the stream of actor `id` (its stream ids are `id#…`).
fn stream(st: &ReplayStats, id: &str) -> u64 {
    st.actors
        .iter()
        .find(|a| a.actor_id.starts_with(&format!("{id}#")))
        .map_or(0, |a| a.transitions)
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
