//! Load: 32 concurrent insert streams and 2 samplers against one replay process.

use super::*;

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
                        embedding: v.clone().into(),
                        action: 2,
                        reward: -1.0,
                        next_embedding: v.into(),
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
