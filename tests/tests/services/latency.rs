//! An actor far from its servers: both of its connections (to the replay and to the learner)
//! pass through a proxy in the test that holds every chunk for a one-way delay and, now and
//! then, for a stall on top, as TCP holds a stream behind a lost segment until it is
//! retransmitted. `tc netem` would do this in the kernel; this kernel has no netem qdisc, so
//! the link is emulated in user space, above TCP: a segment cannot be lost there, its effect
//! on the stream (a stall of the bytes behind it) is what the proxy makes.

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::Instant as TokioInstant;

use super::*;

/// A proxied link, the same in both directions.
#[derive(Debug, Clone, Copy)]
struct Link {
    /// One-way delay of every chunk.
    delay: Duration,
    /// Probability that a chunk stalls the stream (a lost segment's retransmission).
    stall_p: f64,
    /// How long a stall holds the stream.
    stall: Duration,
}

/// Forwards every connection accepted on a fresh 127.0.0.1 port to `upstream` over `link`;
/// returns the port's address.
async fn delaying_proxy(upstream: String, link: Link, mut seed: u64) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("proxy port");
    let addr = listener.local_addr().expect("proxy address").to_string();
    tokio::spawn(async move {
        while let Ok((down, _)) = listener.accept().await {
            let Ok(up) = TcpStream::connect(&upstream).await else { continue };
            let _ = (down.set_nodelay(true), up.set_nodelay(true));
            let ((dr, dw), (ur, uw)) = (down.into_split(), up.into_split());
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            tokio::spawn(pipe(dr, uw, link, seed | 1));
            tokio::spawn(pipe(ur, dw, link, (seed >> 1) | 1));
        }
    });
    addr
}

/// One direction of a link: chunks leave in order, each no earlier than its arrival plus
/// the delay (plus a stall, drawn by a xorshift from `seed`).
async fn pipe(mut from: OwnedReadHalf, mut to: OwnedWriteHalf, link: Link, mut seed: u64) {
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(TokioInstant, Vec<u8>)>();
    let writer = tokio::spawn(async move {
        while let Some((due, chunk)) = rx.recv().await {
            tokio::time::sleep_until(due).await;
            if to.write_all(&chunk).await.is_err() {
                break;
            }
        }
        let _ = to.shutdown().await;
    });
    let mut buf = vec![0u8; 64 * 1024];
    let mut last = TokioInstant::now();
    loop {
        let n = match from.read(&mut buf).await {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        let stalled = (seed >> 11) as f64 / (1u64 << 53) as f64 > 1.0 - link.stall_p;
        let extra = if stalled { link.stall } else { Duration::ZERO };
        let due = (TokioInstant::now() + link.delay + extra).max(last);
        last = due;
        if tx.send((due, buf[..n].to_vec())).is_err() {
            break;
        }
    }
    drop(tx);
    let _ = writer.await;
}

/// Three actors: one beside the servers, one behind a 50 ms one-way link (100 ms round
/// trip), one behind the same link with a 200 ms stall on 1 % of its chunks. Over 30 s all
/// stream and apply weights; at the end each one's acknowledged transitions are exactly what
/// the replay holds of its stream, and the far actor keeps at least 40 % of the near one's
/// pace.
/// The replay runs without a samples-per-insert ratio, so that each actor runs at its own
/// pace; every actor's env steps/s and policy lag are printed (the figures in
/// docs/performance.md come from this test). `PMP_LATENCY_ONE_WAY_MS` (default 50) and
/// `PMP_LATENCY_ENVS` (environments per actor, default 4) measure other links and actors.
#[test]
fn actors_a_hundred_milliseconds_away_stream_learn_and_lose_nothing_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let rt = rt();
    let proxies = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("the proxies' runtime");
    // No samples-per-insert ratio: each actor runs at its own pace, not at the learner's.
    let mut replay_cmd = pmp();
    replay_cmd
        .args(["replay", "--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"])
        .args(["--capacity", "100000", "--min-size", "300", "--snapshot"])
        .arg(dir.path().join("r.snap"))
        .env("PMP_LOG", "info");
    let mut replay = Proc::start("replay", replay_cmd);
    let raddr = replay.wait_addr(Duration::from_secs(30));
    // Every episode of the excerpt's train split in the phase's pool (the shared command
    // leases 24, which two actors with their lease-ahead use up: then an actor waits for
    // its own completions to come back, a round trip, and measures the pool, not the link).
    let mut learner_cmd = pmp();
    learner_cmd
        .args(["learner", "--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"])
        .arg("--replay")
        .arg(url(&raddr))
        .arg("--out")
        .arg(dir.path().join("learner"))
        .arg("--data")
        .arg(excerpt())
        .arg("--cache")
        .arg(&cache)
        .args(["--updates-per-phase", "1000000000", "--eval-episodes", "6"])
        .args(["--min-replay", "300", "--publish-every", "20", "--checkpoint-every", "1000"])
        .args(["--batch-size", "64", "--expected-actors", "3", "--epsilon-decay-steps", "2000"])
        .env("PMP_LOG", "info");
    let mut learner = Proc::start("learner", learner_cmd);

    let laddr = learner.wait_addr(Duration::from_secs(120));
    let knob = |name: &str, default: u64| {
        std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
    };
    let one_way = Duration::from_millis(knob("PMP_LATENCY_ONE_WAY_MS", 50));
    let envs = knob("PMP_LATENCY_ENVS", 4) as u32;
    let far_link = Link { delay: one_way, stall_p: 0.0, stall: Duration::ZERO };
    let lossy_link = Link { stall_p: 0.01, stall: Duration::from_millis(200), ..far_link };
    let (far_addrs, lossy_addrs) = proxies.block_on(async {
        (
            (
                delaying_proxy(raddr.clone(), far_link, 7).await,
                delaying_proxy(laddr.clone(), far_link, 11).await,
            ),
            (
                delaying_proxy(raddr.clone(), lossy_link, 13).await,
                delaying_proxy(laddr.clone(), lossy_link, 17).await,
            ),
        )
    });
    let actor = |id: &str, (r, l): (&str, &str)| actor_cmd_with(id, r, l, &cache, envs);
    let mut near = Proc::start("actor-near", actor("near", (raddr.as_str(), laddr.as_str())));
    let mut far =
        Proc::start("actor-far", actor("far", (far_addrs.0.as_str(), far_addrs.1.as_str())));
    let mut lossy = Proc::start(
        "actor-lossy",
        actor("lossy", (lossy_addrs.0.as_str(), lossy_addrs.1.as_str())),
    );
    let links = [("near", None), ("far", Some(far_link)), ("lossy", Some(lossy_link))];
    let updates =
        |rt: &tokio::runtime::Runtime| learner_status(rt, &laddr).map_or(0, |s| s.updates);

    let t0 = Instant::now();
    loop {
        let st = replay_stats(&rt, &raddr);
        if links.iter().all(|(id, _)| stream(&st, id) > 0) && updates(&rt) >= 100 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "the actors did not all stream: {st:?}\n{}\n{}",
            far.text(),
            learner.text()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let start_updates = updates(&rt);
    let st = replay_stats(&rt, &raddr);
    let start: Vec<u64> = links.iter().map(|(id, _)| stream(&st, id)).collect();
    std::thread::sleep(Duration::from_secs(30));
    let st = replay_stats(&rt, &raddr);
    for ((id, _), s0) in links.iter().zip(&start) {
        assert!(stream(&st, id) > *s0, "the {id} actor stopped streaming: {st:?}");
    }
    assert!(updates(&rt) > start_updates, "training stopped");

    near.stop();
    far.stop();
    lossy.stop();
    let st = replay_stats(&rt, &raddr);
    let mut reports = Vec::new();
    for (p, id) in [(&mut near, "near"), (&mut far, "far"), (&mut lossy, "lossy")] {
        let r = actor_report(p);
        assert_eq!(
            stream(&st, id),
            r["transitions_acked"].as_u64().unwrap(),
            "{id}: the replay holds another count than the actor was told: {r} {st:?}"
        );
        assert!(r["weights_applied"].as_u64().unwrap() > 1, "{id} applied no new weights: {r}");
        reports.push((id, r));
    }
    let rate = |r: &serde_json::Value| {
        r["env_steps"].as_f64().unwrap() / r["elapsed_s"].as_f64().unwrap().max(1e-9)
    };
    for ((id, r), (_, link)) in reports.iter().zip(&links) {
        eprintln!(
            "{id:>4} actor ({}): {:.0} env steps/s, {} episodes, {} transitions acknowledged, mean policy lag \
             {:.2} versions, {} weight versions applied, reconnects {} / {}",
            link.map_or("loopback".into(), |l| format!("{l:?}")),
            rate(r),
            r["episodes"],
            r["transitions_acked"],
            r["mean_policy_lag"].as_f64().unwrap(),
            r["weights_applied"],
            r["insert_reconnects"],
            r["weights_reconnects"]
        );
    }
    // The environment thread never waits for a round trip while it has episodes to step
    // (leases and their completions are asked for ahead, on the runtime): behind the pure
    // delay the far actor keeps most of the near one's pace (97-113 % measured with 4
    // environments; 73-79 % behind 250 ms each way with 16, where it holds the episodes of
    // two round trips ahead). When it waited for each lease and completion it made 16-18 %
    // of it on this link (docs/performance.md).
    let (near_rate, far_rate) = (rate(&reports[0].1), rate(&reports[1].1));
    assert!(
        far_rate >= 0.4 * near_rate,
        "the far actor stepped {far_rate:.0}/s against the near one's {near_rate:.0}/s: \
         something in its loop waits for the link"
    );
    learner.stop();
    replay.stop();
}
