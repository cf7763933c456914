//! The RPC surface: bearer tokens per role, and bad messages to every RPC answered with the
//! status code that names the mistake.

use super::*;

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
