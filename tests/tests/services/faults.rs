//! Faults: a replay restarted (SIGTERM) or killed (SIGKILL), an actor killed, a replay
//! unreachable for 30 s, a learner killed and resumed, poisoned batches, and a checkpoint
//! directory that cannot be written.

use super::*;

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
    use pmp_proto::v1::InsertBatch;
    let mut c = ReplayClient::connect(format!("http://{addr}")).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let Ok(acks) = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await else {
        return;
    };
    let mut acks = acks.into_inner();
    let sender = tokio::spawn(async move {
        for sequence in 1u64.. {
            let transitions = numbered_transitions(sequence, n, 8);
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
    // Every stream has batches acknowledged (a sum over the streams could be reached by
    // three while the fourth, slow to connect on a loaded machine, has none: then there is
    // nothing of it to recover and the test would not test four streams).
    while acked.iter().any(|a| a.load(Ordering::Acquire) < 50) {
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
            embedding: b.clone().into(),
            action: 1,
            reward: 3e38,
            next_embedding: b.into(),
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
