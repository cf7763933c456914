//! Training through the services: replay, learner and two actors as processes with the
//! checkpoint API, an actor re-registering with a learner that forgot it, and `pmp local`
//! starting and stopping every role.

use super::*;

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
    let mut a1_cmd = actor_cmd("a1", &raddr, &laddr, &cache);
    a1_cmd.args(["--metrics-listen", "127.0.0.1:0"]);
    let mut a1 = Proc::start("actor-1", a1_cmd);
    // The actor's metrics while it drives (the dashboard reads them; checked below).
    let actor_metrics = {
        let t0 = Instant::now();
        loop {
            let text = a1.text();
            if let Some(addr) = text.lines().find_map(|l| l.strip_prefix("pmp actor metrics on ")) {
                let m = http_get(addr.trim(), "/metrics");
                if sample(&m, "pmp_actor_env_steps_total").is_some_and(|v| v > 0.0) {
                    break m;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(120), "no actor metrics:\n{text}");
            std::thread::sleep(Duration::from_millis(200));
        }
    };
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
    let rm = http_get(&metrics_addr(&mut replay), "/metrics");
    assert!(rm.contains("pmp_replay_size "), "{rm}");
    // The learner's last phase evaluation is on its endpoint.
    let reward = sample(&m, "pmp_learner_eval_mean_reward").expect("evaluation gauge");
    assert!(reward.is_finite() && reward != 0.0, "{m}");
    let off = sample(&m, "pmp_learner_eval_off_road_pct").expect("evaluation gauge");
    assert!((0.0..=100.0).contains(&off), "{m}");
    // Every metric the compose monitoring profile's Grafana dashboard queries is one these
    // services export.
    let exported = format!("{m}{rm}{actor_metrics}");
    let dashboard = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../deploy/monitoring/grafana/dashboards/pmp-drl.json"
    ))
    .unwrap();
    let names = dashboard_metrics(&dashboard);
    assert!(names.len() >= 15, "{names:?}");
    for name in &names {
        assert!(
            exported.lines().any(|l| l.split([' ', '{']).next() == Some(name.as_str())),
            "the dashboard queries {name}, which no service exports"
        );
    }
    // And each query fits its metrics' types (a counter under a rate, a gauge plotted as it
    // is), as the services declare them.
    let misuses = dashboard_type_errors(&dashboard, &exported);
    assert!(misuses.is_empty(), "{}", misuses.join("\n"));

    // Clean shutdown on SIGTERM; the replay leaves a snapshot.
    learner.stop();
    replay.stop();
    assert!(dir.path().join("replay.snap").exists());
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

/// `pmp local` to the end of its curriculum with the actors ahead of the learner: the replay's
/// limiter holds their last batches once the learner stops sampling, so waiting for those
/// acknowledgements would keep every actor until its shutdown watchdog (15 s). The actors
/// learn that the curriculum is over (from their lease, or from the learner's status when
/// `pmp local` stops them) and end at once.
#[test]
fn pmp_local_ends_promptly_when_the_curriculum_is_over() {
    let dir = tempfile::tempdir().unwrap();
    let mut cmd = pmp();
    cmd.args(["local", "--updates-per-phase", "4000"])
        .arg("--out")
        .arg(dir.path())
        .arg("--data")
        .arg(excerpt());
    let mut local = Proc::start("local", cmd);
    local.wait_text("finished=true", Duration::from_secs(180));
    let done = Instant::now();
    let st = local.wait_exit(Duration::from_secs(60));
    let text = local.text();
    assert!(st.success(), "{st}\n{text}");
    assert!(!text.contains("shutdown did not finish"), "{text}");
    assert!(!text.contains("not acknowledged at shutdown"), "{text}");
    assert!(
        done.elapsed() < Duration::from_secs(5),
        "pmp local took {:?} from the curriculum's end to its exit:\n{text}",
        done.elapsed()
    );
}
