//! Tests of the replay server: exactly-once inserts, the limiter, snapshots and the log,
//! phase authority, bounds.
use super::*;
use pmp_proto::v1::Transition;
use pmp_proto::v1::replay_client::ReplayClient;

fn t(v: f32) -> Transition {
    let b: Vec<u8> = (0..4).flat_map(|_| v.to_le_bytes()).collect();
    Transition {
        embedding: b.clone().into(),
        action: 1,
        reward: v,
        next_embedding: b.into(),
        done: false,
        priority: 0.0,
    }
}

fn batch(actor: &str, sequence: u64, n: usize) -> InsertBatch {
    InsertBatch {
        actor_id: actor.into(),
        sequence,
        phase: 0,
        transitions: (0..n).map(|i| t(i as f32)).collect(),
        timeout_ms: 200,
    }
}

async fn server(cfg: ReplayConfig) -> (ReplayHandle, ReplayClient<tonic::transport::Channel>) {
    let cfg = ReplayConfig { listen: "127.0.0.1:0".into(), metrics_listen: None, ..cfg };
    let h = spawn(cfg, false).await.unwrap();
    let c = ReplayClient::connect(format!("http://{}", h.addr)).await.unwrap();
    (h, c)
}

/// Sends `batches` on one stream and collects the answers.
async fn send(
    c: &mut ReplayClient<tonic::transport::Channel>,
    batches: Vec<InsertBatch>,
) -> Vec<Result<InsertAck, Status>> {
    let n = batches.len();
    let mut acks = c.insert(tokio_stream::iter(batches)).await.unwrap().into_inner();
    let mut out = Vec::new();
    while out.len() < n {
        match acks.message().await {
            Ok(Some(a)) => out.push(Ok(a)),
            Ok(None) => break,
            Err(e) => {
                out.push(Err(e));
                break;
            }
        }
    }
    out
}

#[tokio::test]
async fn retried_batches_are_stored_once_and_gaps_are_refused() {
    let (h, mut c) = server(ReplayConfig::default()).await;
    let acks =
        send(&mut c, vec![batch("a", 1, 3), batch("a", 2, 2), batch("a", 2, 2), batch("a", 1, 3)])
            .await;
    let acks: Vec<InsertAck> = acks.into_iter().map(|a| a.unwrap()).collect();
    assert_eq!(
        acks.iter().map(|a| (a.sequence, a.stored, a.duplicate)).collect::<Vec<_>>(),
        vec![(1, 3, false), (2, 2, false), (2, 0, true), (1, 0, true)]
    );
    let acks = send(&mut c, vec![batch("a", 4, 1)]).await;
    let e = acks[0].as_ref().unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(e.message().contains("expected 3"), "{}", e.message());
    let s = c.stats(StatsRequest {}).await.unwrap().into_inner();
    assert_eq!((s.size, s.inserts, s.duplicate_batches), (5, 5, 2));
    assert_eq!(s.actors[0].transitions, 5);
    // A bad batch names the field.
    let mut bad = batch("b", 1, 2);
    bad.transitions[1].embedding.truncate(3);
    let e = send(&mut c, vec![bad]).await.remove(0).unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("transitions[1].embedding: 3 bytes"), "{}", e.message());
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_rate_limiter_blocks_the_side_ahead_and_times_out_clearly() {
    let rl =
        RateLimiterConfig { samples_per_insert: 1.0, min_size_to_sample: 2, error_buffer: 2.0 };
    let (h, mut c) = server(ReplayConfig { rate_limiter: rl, ..ReplayConfig::default() }).await;
    send(&mut c, vec![batch("a", 1, 1)]).await[0].as_ref().unwrap();
    let e = c.sample(SampleRequest { batch_size: 1, timeout_ms: 100 }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
    assert!(e.message().contains("table holds 1 items, sampling needs 2"), "{}", e.message());
    // Inserts run ahead: diff = inserts − samples may reach 2·1 + 2 = 4.
    let acks = send(&mut c, (2..=6).map(|s| batch("a", s, 1)).collect()).await;
    assert!(acks[..4].iter().all(|a| a.is_ok()), "{acks:?}");
    let e = acks[4].as_ref().unwrap_err();
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
    assert!(e.message().contains("waiting for the learner"), "{}", e.message());
    // A sample unblocks the inserts: a waiting insert goes through as soon as it can.
    let mut c2 = c.clone();
    let waiting = tokio::spawn(async move { send(&mut c2, vec![batch("a", 6, 1)]).await });
    tokio::time::sleep(Duration::from_millis(50)).await;
    let blocked = c.stats(StatsRequest {}).await.unwrap().into_inner().rate_limiter.unwrap();
    assert_eq!(blocked.blocked_inserts, 1);
    c.sample(SampleRequest { batch_size: 2, timeout_ms: 100 }).await.unwrap();
    let acks = waiting.await.unwrap();
    assert_eq!(acks[0].as_ref().unwrap().stored, 1);
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_snapshot_restores_items_and_sequences_after_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let snap = dir.path().join("replay.snap");
    let cfg = ReplayConfig { snapshot: Some(snap.clone()), capacity: 4, ..ReplayConfig::default() };
    let (h, mut c) = server(cfg.clone()).await;
    send(&mut c, vec![batch("a", 1, 3), batch("a", 2, 3)]).await;
    c.reset(ResetRequest { phase: 0, keep_items: false, embedding_dim: 0 }).await.unwrap();
    h.shutdown().await.unwrap();
    let (h, mut c) = server(cfg).await;
    let s = c.stats(StatsRequest {}).await.unwrap().into_inner();
    assert_eq!((s.size, s.inserts, s.evictions), (4, 6, 2));
    assert_eq!(s.actors[0].last_sequence, 2);
    let acks = send(&mut c, vec![batch("a", 2, 3), batch("a", 3, 1)]).await;
    assert!(acks[0].as_ref().unwrap().duplicate);
    assert_eq!(acks[1].as_ref().unwrap().stored, 1);
    let d = c.sample(SampleRequest { batch_size: 50, timeout_ms: 100 }).await.unwrap().into_inner();
    assert!(d.keys.iter().all(|k| (3..7).contains(k)), "{:?}", d.keys);
    // A damaged snapshot is a clear error, not a silent empty table.
    h.shutdown().await.unwrap();
    let mut bytes = std::fs::read(&snap).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0xff;
    std::fs::write(&snap, bytes).unwrap();
    let e = spawn(
        ReplayConfig {
            listen: "127.0.0.1:0".into(),
            metrics_listen: None,
            snapshot: Some(snap),
            ..ReplayConfig::default()
        },
        false,
    )
    .await
    .unwrap_err();
    assert!(e.to_string().contains("checksum mismatch"), "{e}");
}

fn logged(dir: &std::path::Path, sync: WalSync) -> ReplayConfig {
    ReplayConfig {
        listen: "127.0.0.1:0".into(),
        metrics_listen: None,
        snapshot: Some(dir.join("replay.snap")),
        wal_sync: sync,
        ..ReplayConfig::default()
    }
}

/// A service that is dropped without its shutdown path is a killed process: no final
/// snapshot, nothing flushed but what the log wrote before each acknowledgement.
async fn insert_all(svc: &ReplayService, actor: &str, seqs: std::ops::RangeInclusive<u64>) {
    for s in seqs {
        let a = svc.insert_one(batch(actor, s, 3)).await.unwrap();
        assert_eq!(a.stored, 3);
    }
}

#[tokio::test]
async fn what_was_acknowledged_survives_a_kill_before_any_snapshot() {
    for sync in [WalSync::Write, WalSync::Fsync] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = logged(dir.path(), sync);
        let svc = ReplayService::new(cfg.clone(), &Registry::new()).unwrap();
        insert_all(&svc, "a", 1..=20).await;
        insert_all(&svc, "b", 1..=5).await;
        svc.sample(Request::new(SampleRequest { batch_size: 7, timeout_ms: 100 })).await.unwrap();
        drop(svc);
        let svc = ReplayService::new(cfg.clone(), &Registry::new()).unwrap();
        let s = svc.shared.stats().unwrap();
        assert_eq!((s.size, s.inserts, s.samples), (75, 75, 7), "{sync:?}");
        let seq: Vec<(String, u64)> =
            s.actors.iter().map(|a| (a.actor_id.clone(), a.last_sequence)).collect();
        assert_eq!(seq, vec![("a…".into(), 20), ("b…".into(), 5)]);
        // The streams carry on where they were acknowledged: a retry is a duplicate, the
        // next batch is stored.
        assert!(svc.insert_one(batch("a", 20, 3)).await.unwrap().duplicate);
        assert_eq!(svc.insert_one(batch("a", 21, 3)).await.unwrap().stored, 3);
    }
}

#[tokio::test]
async fn a_snapshot_compacts_the_log_and_the_log_continues_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = logged(dir.path(), WalSync::Write);
    let base = cfg.snapshot.clone().unwrap();
    let svc = ReplayService::new(cfg.clone(), &Registry::new()).unwrap();
    insert_all(&svc, "a", 1..=4).await;
    svc.shared.save_snapshot().unwrap();
    let segs: Vec<u64> = wal::segments(&base).unwrap().into_iter().map(|(k, _)| k).collect();
    assert_eq!(segs, vec![2], "the snapshot holds segment 1");
    insert_all(&svc, "a", 5..=6).await;
    svc.reset(Request::new(ResetRequest { phase: 1, keep_items: false, embedding_dim: 0 }))
        .await
        .unwrap();
    let mut b = batch("a", 7, 2);
    b.phase = 1;
    svc.insert_one(b).await.unwrap();
    drop(svc);
    let svc = ReplayService::new(cfg.clone(), &Registry::new()).unwrap();
    let s = svc.shared.stats().unwrap();
    assert_eq!((s.size, s.inserts, s.evictions, s.phase), (2, 20, 18, 1));
    assert_eq!(s.actors[0].last_sequence, 7);
    // Restarted twice without a clean stop: still the same table, the log is not applied
    // twice.
    drop(svc);
    let svc = ReplayService::new(cfg, &Registry::new()).unwrap();
    let s2 = svc.shared.stats().unwrap();
    assert_eq!((s2.size, s2.inserts, s2.phase), (2, 20, 1));
}

#[tokio::test]
async fn a_torn_tail_is_dropped_and_damage_elsewhere_refuses_to_start() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = logged(dir.path(), WalSync::Write);
    let base = cfg.snapshot.clone().unwrap();
    let svc = ReplayService::new(cfg.clone(), &Registry::new()).unwrap();
    insert_all(&svc, "a", 1..=3).await;
    drop(svc);
    // A crash in the middle of a write: the last record cut short.
    let (_, seg) = wal::segments(&base).unwrap().pop().unwrap();
    let len = std::fs::metadata(&seg).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(&seg).unwrap();
    f.set_len(len - 5).unwrap();
    let svc = ReplayService::new(cfg.clone(), &Registry::new()).unwrap();
    let s = svc.shared.stats().unwrap();
    assert_eq!((s.size, s.actors[0].last_sequence), (6, 2));
    // The stream resends its unacknowledged batch 3.
    assert_eq!(svc.insert_one(batch("a", 3, 3)).await.unwrap().stored, 3);
    drop(svc);
    // A flipped byte inside a closed segment is not a torn write.
    let segs = wal::segments(&base).unwrap();
    assert!(segs.len() >= 2, "{segs:?}");
    let mut bytes = std::fs::read(&segs[0].1).unwrap();
    bytes[20] ^= 0x40;
    std::fs::write(&segs[0].1, bytes).unwrap();
    let e = ReplayService::new(cfg, &Registry::new()).unwrap_err();
    assert!(e.to_string().contains("damaged record in a closed segment"), "{e}");
    assert!(e.to_string().contains(&segs[0].1.display().to_string()), "{e}");
}

#[tokio::test]
async fn phases_move_only_by_reset_and_only_within_bounds() {
    let svc = ReplayService::new(
        ReplayConfig { metrics_listen: None, ..ReplayConfig::default() },
        &Registry::new(),
    )
    .unwrap();
    insert_all(&svc, "a", 1..=2).await;
    // An insert from a phase the learner has not started clears nothing.
    let mut ahead = batch("x", 1, 1);
    ahead.phase = 1000;
    let e = Status::from(svc.insert_one(ahead).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(e.message().contains("phase 1000 is ahead of the table's phase 0"), "{}", e.message());
    assert_eq!(svc.shared.stats().unwrap().size, 6);
    let reset =
        |phase, keep_items| Request::new(ResetRequest { phase, keep_items, embedding_dim: 0 });
    let e = svc.reset(reset(u32::MAX, false)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(e.message().contains("exceeds the limit 65535"), "{}", e.message());
    // keep_items moves the phase and keeps the table.
    let r = svc.reset(reset(1, true)).await.unwrap().into_inner();
    assert_eq!((r.phase, r.cleared), (1, 0));
    assert_eq!(svc.shared.stats().unwrap().size, 6);
    // A batch of the old phase is acknowledged and dropped as stale.
    let a = svc.insert_one(batch("a", 3, 2)).await.unwrap();
    assert_eq!((a.stored, a.duplicate, a.phase), (0, false, 1));
    let r = svc.reset(reset(2, false)).await.unwrap().into_inner();
    assert_eq!((r.phase, r.cleared), (2, 6));
    let e = svc.reset(reset(1, false)).await.unwrap_err();
    assert!(e.message().contains("older than the table's phase 2"), "{}", e.message());
}

#[tokio::test]
async fn a_gap_answer_carries_the_expected_sequence() {
    let svc = ReplayService::new(
        ReplayConfig { metrics_listen: None, ..ReplayConfig::default() },
        &Registry::new(),
    )
    .unwrap();
    insert_all(&svc, "a", 1..=3).await;
    let e = Status::from(svc.insert_one(batch("a", 9, 1)).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    let v = e.metadata().get(EXPECTED_SEQUENCE).unwrap().to_str().unwrap();
    assert_eq!(v, "4");
    assert_eq!(redact_stream_id("host-1#0123456789abcdef"), "host-1#0123…");
    // A stream this table never saw starts at 1.
    let e = Status::from(svc.insert_one(batch("new", 5, 1)).await.unwrap_err());
    assert_eq!(e.metadata().get(EXPECTED_SEQUENCE).unwrap().to_str().unwrap(), "1");
}

#[tokio::test]
async fn an_insert_over_the_message_limit_is_an_error_the_client_hears() {
    let (h, mut c) = server(ReplayConfig::default()).await;
    let mut big = batch("a", 1, 1);
    big.transitions[0].embedding = vec![0; pmp_proto::MAX_MESSAGE_BYTES + 1024].into();
    let r = send(&mut c, vec![big]).await;
    let e = r.into_iter().next().expect("an answer").unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("exceeds the message limit"), "{}", e.message());
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn stream_records_are_bounded_and_stats_lists_the_recent_ones() {
    let svc = ReplayService::new(
        ReplayConfig { metrics_listen: None, max_streams: 3, ..ReplayConfig::default() },
        &Registry::new(),
    )
    .unwrap();
    for k in 0..5 {
        insert_all(&svc, &format!("s{k}"), 1..=2).await;
        tokio::time::sleep(Duration::from_millis(3)).await;
    }
    let s = svc.shared.stats().unwrap();
    assert_eq!((s.streams, s.streams_forgotten), (3, 2));
    let ids: Vec<&str> = s.actors.iter().map(|a| a.actor_id.as_str()).collect();
    assert_eq!(ids, vec!["s2…", "s3…", "s4…"], "the two idle the longest went");
    // A forgotten stream is told to start again.
    let e = Status::from(svc.insert_one(batch("s0", 3, 1)).await.unwrap_err());
    assert_eq!(e.metadata().get(EXPECTED_SEQUENCE).unwrap().to_str().unwrap(), "1");
    assert_eq!(svc.insert_one(batch("s1", 1, 1)).await.unwrap().stored, 1);
    assert_eq!(svc.shared.stats().unwrap().streams, 3);
}

#[tokio::test]
async fn the_learner_sets_the_embedding_size_and_a_stray_first_insert_cannot() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = logged(dir.path(), WalSync::Write);
    let svc = ReplayService::new(cfg.clone(), &Registry::new()).unwrap();
    // A stray client gets there first with 1-value embeddings.
    let mut stray = batch("stray", 1, 1);
    stray.transitions[0].embedding.truncate(4);
    stray.transitions[0].next_embedding.truncate(4);
    svc.insert_one(stray).await.unwrap();
    assert_eq!(svc.shared.stats().unwrap().embedding_dim, 1);
    let reset = |dim| Request::new(ResetRequest { phase: 0, keep_items: true, embedding_dim: dim });
    let r = svc.reset(reset(4)).await.unwrap().into_inner();
    assert_eq!(r.cleared, 1, "the stray item goes");
    let s = svc.shared.stats().unwrap();
    assert_eq!((s.embedding_dim, s.size), (4, 0));
    let mut stray2 = batch("stray", 2, 1);
    stray2.transitions[0].embedding.truncate(4);
    stray2.transitions[0].next_embedding.truncate(4);
    let e = Status::from(svc.insert_one(stray2).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    insert_all(&svc, "actor", 1..=2).await;
    drop(svc);
    // The size survives a kill (it is in the log).
    let svc = ReplayService::new(cfg, &Registry::new()).unwrap();
    let s = svc.shared.stats().unwrap();
    assert_eq!((s.embedding_dim, s.size), (4, 6));
    // A replay configured for a size refuses a learner with another.
    let fixed = ReplayService::new(
        ReplayConfig { metrics_listen: None, embedding_dim: 8, ..ReplayConfig::default() },
        &Registry::new(),
    )
    .unwrap();
    let e = fixed.reset(reset(4)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(e.message().contains("configured for 8-value embeddings"), "{}", e.message());
}

#[tokio::test]
async fn a_snapshot_that_cannot_be_written_keeps_the_old_one_and_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = logged(dir.path(), WalSync::Write);
    let snap = cfg.snapshot.clone().unwrap();
    let svc = ReplayService::new(cfg.clone(), &Registry::new()).unwrap();
    insert_all(&svc, "a", 1..=2).await;
    svc.shared.save_snapshot().unwrap();
    let good = std::fs::read(&snap).unwrap();
    // The snapshot's temporary name is taken by a directory: the write fails.
    std::fs::create_dir(snap.with_extension("tmp")).unwrap();
    insert_all(&svc, "a", 3..=4).await;
    let e = svc.shared.save_snapshot().unwrap_err();
    assert!(e.to_string().contains("replay snapshot"), "{e}");
    assert_eq!(std::fs::read(&snap).unwrap(), good, "the previous snapshot is kept");
    // Still serving, and the log still holds what the failed snapshot did not.
    insert_all(&svc, "a", 5..=5).await;
    assert_eq!(svc.shared.stats().unwrap().size, 15);
    drop(svc);
    let svc = ReplayService::new(cfg, &Registry::new()).unwrap();
    let s = svc.shared.stats().unwrap();
    assert_eq!((s.size, s.actors[0].last_sequence), (15, 5));
}

/// The payloads of a log segment's records.
fn payloads(seg: &[u8]) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    let mut at = 0;
    while at + 12 <= seg.len() {
        let len = u32::from_le_bytes(seg[at..at + 4].try_into().unwrap()) as usize;
        out.push(seg[at + 12..at + 12 + len].to_vec());
        at += 12 + len;
    }
    out
}

/// Fuzz harnesses of the replay's startup readers (pmp_common::fuzz): a snapshot and a log
/// written by a real service, mutated (raw bytes, and with the checksums recomputed so that the
/// mutations reach the decoders), then loaded by `ReplayService::new`. A damaged file is refused
/// with an error naming it, or (a torn log tail) dropped; nothing panics; a service that starts
/// answers its stats.
#[tokio::test]
async fn fuzz_the_snapshot_and_log_readers() {
    use pmp_common::fuzz;
    let dir = tempfile::tempdir().unwrap();
    let cfg = logged(dir.path(), WalSync::Write);
    let base = cfg.snapshot.clone().unwrap();
    let svc = ReplayService::new(cfg.clone(), &Registry::new()).unwrap();
    insert_all(&svc, "a", 1..=3).await;
    insert_all(&svc, "b", 1..=2).await;
    svc.shared.save_snapshot().unwrap();
    insert_all(&svc, "a", 4..=5).await;
    svc.reset(Request::new(ResetRequest { phase: 1, keep_items: true, embedding_dim: 0 }))
        .await
        .unwrap();
    svc.sample(Request::new(SampleRequest { batch_size: 4, timeout_ms: 100 })).await.unwrap();
    drop(svc);
    let snap = std::fs::read(&base).unwrap();
    let (_, seg_path) = wal::segments(&base).unwrap().pop().unwrap();
    let seg = std::fs::read(&seg_path).unwrap();
    let records = payloads(&seg);
    assert!(records.len() >= 4, "{} records", records.len());
    // A service on this snapshot (none: `None`) and this one log segment.
    let start = |snap_bytes: Option<&[u8]>, seg_bytes: &[u8]| -> fuzz::Outcome {
        // Only these two files: a service that started may have opened a new segment.
        for (_, p) in wal::segments(&base).unwrap() {
            std::fs::remove_file(p).unwrap();
        }
        match snap_bytes {
            Some(b) => std::fs::write(&base, b).unwrap(),
            None => std::fs::remove_file(&base)
                .or_else(|e| match e.kind() {
                    std::io::ErrorKind::NotFound => Ok(()),
                    _ => Err(e),
                })
                .unwrap(),
        }
        std::fs::write(&seg_path, seg_bytes).unwrap();
        match ReplayService::new(cfg.clone(), &Registry::new()) {
            Ok(svc) => {
                svc.shared.stats().map_err(|e| format!("stats after start: {e}"))?;
                Ok(())
            }
            Err(e) => {
                let msg = e.to_string();
                assert!(msg.contains("replay.snap"), "the error must name the file: {msg}");
                Err(msg)
            }
        }
    };
    let iters = fuzz::iterations(1_500);
    let raw = fuzz::run("replay-snapshot-raw", std::slice::from_ref(&snap), iters, 5, |b| {
        start(Some(b), &seg)
    });
    assert!(raw.refused > 0, "{raw}");
    let body = snap[..snap.len() - 8].to_vec();
    let fixed = fuzz::run("replay-snapshot", &[body], iters, 6, |b| {
        let mut file = b.to_vec();
        file.extend_from_slice(&xxhash_rust::xxh3::xxh3_64(b).to_le_bytes());
        start(Some(&file), &seg)
    });
    assert!(fixed.refused > 0 && fixed.accepted > 0, "{fixed}");
    let raw_log = fuzz::run("replay-log-raw", std::slice::from_ref(&seg), iters, 7, |b| {
        start(Some(&snap), b)
    });
    // Cuts and damage at the tail are torn writes (dropped); damage before acknowledged
    // records is refused.
    assert!(raw_log.accepted > 0 && raw_log.refused > 0, "{raw_log}");
    // One record's payload mutated, the frames' lengths and checksums made right.
    let mut refused = 0;
    for (i, rec) in records.iter().enumerate() {
        let name = format!("replay-log-record-{i}");
        let per = (iters / records.len()).max(1);
        let framed = fuzz::run(&name, std::slice::from_ref(rec), per, 10 + i as u64, |payload| {
            let mut recs = records.clone();
            recs[i] = payload.to_vec();
            start(Some(&snap), &wal::frame_payloads(&recs))
        });
        refused += framed.refused;
    }
    assert!(refused > 0, "no mutated record was refused");
    // The whole record list mutated (records dropped, repeated, cut, joined), each re-framed,
    // without a snapshot: the seed of the coverage-guided `replay_log_records` target, in its
    // list format (each payload's length as u32 LE, then the payload). The records of a
    // service that never took a snapshot, so that the list stands on its own.
    let fresh = tempfile::tempdir().unwrap();
    let fresh_cfg = logged(fresh.path(), WalSync::Write);
    let svc = ReplayService::new(fresh_cfg.clone(), &Registry::new()).unwrap();
    insert_all(&svc, "a", 1..=2).await;
    insert_all(&svc, "b", 1..=2).await;
    svc.reset(Request::new(ResetRequest { phase: 1, keep_items: true, embedding_dim: 0 }))
        .await
        .unwrap();
    svc.sample(Request::new(SampleRequest { batch_size: 4, timeout_ms: 100 })).await.unwrap();
    drop(svc);
    let base = fresh_cfg.snapshot.unwrap();
    let (_, fresh_seg) = wal::segments(&base).unwrap().pop().unwrap();
    let list: Vec<u8> = payloads(&std::fs::read(fresh_seg).unwrap())
        .iter()
        .flat_map(|r| (r.len() as u32).to_le_bytes().into_iter().chain(r.iter().copied()))
        .collect();
    let listed = fuzz::run("replay-log-records", &[list], iters, 9, |b| {
        start(None, &wal::frame_payloads(&wal::split_payload_list(b)))
    });
    assert!(listed.accepted > 0 && listed.refused > 0, "{listed}");
}
