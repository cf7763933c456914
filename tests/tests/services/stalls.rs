//! A learner that stops answering (SIGSTOP: alive, its sockets open, nothing read): the
//! actors wait for leases, the replay's rate limiter holds every insert past its limit, nothing
//! piles up in the actor's or the replay's memory, and training goes on when the learner does
//! (SIGCONT).

use super::*;

/// Resident memory of a process now (`VmRSS`), MB.
fn rss_mb(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no VmRSS in /proc/{pid}/status"));
    kb / 1024.0
}

fn signal(p: &Proc, sig: &str) {
    let st = Command::new("kill").arg(format!("-{sig}")).arg(p.child.id().to_string()).status();
    assert!(st.is_ok_and(|s| s.success()), "kill -{sig} {}", p.name);
}

/// Inserts numbered batches of 64 transitions of `dim` values on stream `id` as fast as they
/// are acknowledged; `acked` follows the last acknowledged sequence number.
async fn insert_as_allowed(
    addr: String,
    id: &'static str,
    dim: usize,
    acked: std::sync::Arc<std::sync::atomic::AtomicU64>,
) {
    use pmp_proto::v1::InsertBatch;
    let mut c = ReplayClient::connect(format!("http://{addr}")).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut acks =
        c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    for sequence in 1u64.. {
        let transitions = numbered_transitions(sequence, 64, dim);
        let b = InsertBatch { actor_id: id.into(), sequence, phase: 0, transitions, timeout_ms: 0 };
        if tx.send(b).await.is_err() {
            return;
        }
        match acks.message().await {
            Ok(Some(a)) => {
                assert!(!a.duplicate && a.stored == 64, "{a:?}");
                acked.store(a.sequence, std::sync::atomic::Ordering::Release);
            }
            _ => return,
        }
    }
}

/// With the learner stopped (SIGSTOP) an actor waits for its next lease and a client that
/// inserts as fast as it is let in is held by the replay's rate limiter (`--samples-per-insert
/// 8`, `--error-buffer 20000`, `--min-size 300`: inserts run at most 2,800 transitions ahead of
/// an eighth of the samples),
/// so the replay's size stops where the limiter says and neither the replay's nor the actor's
/// resident memory grows by more than 32 MB in 20 s; after SIGCONT the learner updates again
/// and the held insert goes in.
#[test]
fn a_stalled_learner_holds_the_inserts_back_without_growing_anyones_memory() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    let dir = tempfile::tempdir().unwrap();
    // The inserting client runs on the runtime's threads while this one watches.
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let Service { mut replay, raddr, mut learner, laddr, actor: mut a0 } =
        start_service(dir.path(), "learner", 1_000_000, 600.0);
    let t0 = Instant::now();
    while learner_status(&rt, &laddr).map_or(0, |s| s.updates) < 200 {
        assert!(t0.elapsed() < Duration::from_secs(180), "no updates:\n{}", a0.text());
        std::thread::sleep(Duration::from_millis(100));
    }
    signal(&learner, "STOP");
    // The samples in flight land; from here the learner takes nothing.
    std::thread::sleep(Duration::from_secs(2));
    let before = replay_stats(&rt, &raddr);
    let limiter = before.rate_limiter.clone().expect("the replay runs a rate limiter");
    // Inserts may run ahead while inserts · spi − samples ≤ min_size · spi + error_buffer.
    let allowed = limiter.min_size_to_sample
        + ((before.samples as f64 + limiter.error_buffer) / limiter.samples_per_insert).ceil()
            as u64;
    let (actor_rss0, replay_rss0) = (rss_mb(a0.child.id()), rss_mb(replay.child.id()));
    let acked = Arc::new(AtomicU64::new(0));
    let client = rt.spawn(insert_as_allowed(
        raddr.clone(),
        "eager#secret",
        before.embedding_dim as usize,
        Arc::clone(&acked),
    ));
    let (mut actor_rss, mut replay_rss) = (actor_rss0, replay_rss0);
    let t1 = Instant::now();
    while t1.elapsed() < Duration::from_secs(20) {
        assert!(a0.child.try_wait().unwrap().is_none(), "the actor died:\n{}", a0.text());
        assert!(!client.is_finished(), "the inserting client stopped");
        actor_rss = actor_rss.max(rss_mb(a0.child.id()));
        replay_rss = replay_rss.max(rss_mb(replay.child.id()));
        std::thread::sleep(Duration::from_millis(250));
    }
    let during = replay_stats(&rt, &raddr);
    assert_eq!(during.samples, before.samples, "the stopped learner sampled: {during:?}");
    // Let in up to the limit (one batch may cross it), then held.
    assert!(
        during.inserts <= allowed + 64 && during.inserts + 64 > allowed.min(during.capacity),
        "{} inserts, the limiter allows {allowed}: {during:?}",
        during.inserts
    );
    let held_at = acked.load(Ordering::Acquire);
    assert!(held_at > 0, "the client was never let in: {during:?}");
    assert!(
        actor_rss - actor_rss0 <= 32.0,
        "actor memory {actor_rss0:.0} -> {actor_rss:.0} MB while the learner was stopped"
    );
    assert!(
        replay_rss - replay_rss0 <= 32.0,
        "replay memory {replay_rss0:.0} -> {replay_rss:.0} MB while the learner was stopped"
    );

    // The learner goes on: it updates again and the held batch goes in.
    signal(&learner, "CONT");
    let updates = learner_status(&rt, &laddr).unwrap().updates;
    let t2 = Instant::now();
    loop {
        let now = learner_status(&rt, &laddr).map_or(0, |s| s.updates);
        if now >= updates + 100 && acked.load(Ordering::Acquire) > held_at {
            break;
        }
        assert!(
            t2.elapsed() < Duration::from_secs(120),
            "training did not resume: {now} updates, client acked {}\n{}",
            acked.load(Ordering::Acquire),
            learner.text()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    client.abort();
    a0.term();
    let _ = a0.wait_exit(Duration::from_secs(30));
    learner.stop();
    replay.term();
    let _ = replay.wait_exit(Duration::from_secs(30));
}
