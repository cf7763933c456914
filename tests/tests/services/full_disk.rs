//! A full disk under the replay, for real: its log and snapshot live on a 256 KiB tmpfs
//! mounted in a user and mount namespace of its own (`unshare -Urm`, `nsenter`, util-linux),
//! so writes there fail with ENOSPC while the test process sees its own file system.

use super::*;

use pmp_proto::v1::{InsertAck, InsertBatch};

/// Transitions per batch; 8-value embeddings, so about 5 KB of log per batch.
const N: usize = 64;

/// The namespace that holds the small file system: a process that mounts it on `dir`, fills
/// most of it with `dir/filler`, says "mounted" and sleeps until killed.
fn small_disk(dir: &Path) -> Proc {
    let mut cmd = Command::new("unshare");
    cmd.args(["-Urm", "sh", "-c"])
        .arg(
            "mount -t tmpfs -o size=256k tmpfs \"$1\" && head -c 160000 /dev/zero > \"$1/filler\" \
             && echo mounted && exec sleep 3600",
        )
        .arg("sh")
        .arg(dir);
    let mut p = Proc::start("small-disk", cmd);
    let t0 = Instant::now();
    while !p.text().contains("mounted") {
        if let Ok(Some(st)) = p.child.try_wait() {
            panic!(
                "unshare -Urm could not mount a tmpfs ({st}); this test needs user and mount \
                 namespaces (util-linux, kernel.unprivileged_userns_clone or root):\n{}",
                p.text()
            );
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "no mount:\n{}", p.text());
        std::thread::sleep(Duration::from_millis(20));
    }
    p
}

/// `args` run inside the small disk's namespace.
fn inside(disk: &Proc, program: &Path) -> Command {
    let mut c = Command::new("nsenter");
    c.args(["-t", &disk.child.id().to_string(), "-U", "-m", "--preserve-credentials", "--"])
        .arg(program);
    c
}

fn pmp_path() -> std::path::PathBuf {
    std::path::PathBuf::from(pmp().get_program())
}

fn replay_on(disk: &Proc, snapshot: &Path, listen: &str) -> Proc {
    let mut c = inside(disk, &pmp_path());
    c.args(["replay", "--listen", listen, "--metrics-listen", "off"])
        .args(["--capacity", "100000", "--snapshot-every-s", "3600"])
        .arg("--snapshot")
        .arg(snapshot)
        .env("PMP_LOG", "info");
    Proc::start("replay", c)
}

fn batch(sequence: u64) -> InsertBatch {
    let transitions = numbered_transitions(sequence, N, 8);
    InsertBatch { actor_id: "disk#secret".into(), sequence, phase: 0, transitions, timeout_ms: 0 }
}

/// One batch on a stream of its own: its acknowledgement or the status the stream ended with.
async fn insert(addr: &str, b: InsertBatch) -> Result<InsertAck, tonic::Status> {
    let mut c = ReplayClient::connect(format!("http://{addr}")).await.unwrap();
    let mut acks = c.insert(tokio_stream::iter(vec![b])).await?.into_inner();
    match acks.message().await? {
        Some(a) => Ok(a),
        None => Err(tonic::Status::unknown("the stream ended without an answer")),
    }
}

/// The disk fills: every batch the replay acknowledged is in its log, the one it could not log
/// is refused with UNAVAILABLE and the reason (no space, which file), nothing half-stored; the
/// replay keeps serving; once there is room the refused batch goes in with its own sequence
/// number; a SIGKILL then loses nothing that was acknowledged.
#[test]
fn a_replay_on_a_full_disk_refuses_what_it_cannot_log_and_loses_nothing_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let mount = dir.path().join("disk");
    std::fs::create_dir(&mount).unwrap();
    let disk = small_disk(&mount);
    let snap = mount.join("replay.snap");
    let mut replay = replay_on(&disk, &snap, "127.0.0.1:0");
    let addr = replay.wait_addr(Duration::from_secs(30));
    let rt = rt();

    let mut acked = 0u64;
    let refused = loop {
        let sequence = acked + 1;
        match rt.block_on(insert(&addr, batch(sequence))) {
            Ok(a) => {
                assert_eq!((a.sequence, a.stored, a.duplicate), (sequence, N as u32, false));
                acked = sequence;
            }
            Err(status) => break status,
        }
        assert!(acked < 200, "256 KiB took 200 batches: is the tmpfs mounted?");
    };
    assert!(acked >= 3, "the disk filled after {acked} batches");
    assert_eq!(refused.code(), tonic::Code::Unavailable, "{refused:?}");
    let msg = refused.message();
    assert!(
        msg.contains("the change was not made")
            && msg.contains("No space left on device")
            && msg.contains("replay.snap.wal"),
        "{msg}"
    );
    // Only what was acknowledged is stored; the server still answers.
    let st = replay_stats(&rt, &addr);
    assert_eq!((st.size, st.inserts), (acked * N as u64, acked * N as u64), "{st:?}");
    replay.wait_text("replay log write failed", Duration::from_secs(10));
    let again = rt.block_on(insert(&addr, batch(acked + 1))).unwrap_err();
    assert_eq!(again.code(), tonic::Code::Unavailable, "{again:?}");

    // Room again: the refused batch goes in, then more.
    let rm = inside(&disk, Path::new("rm")).arg(mount.join("filler")).status().unwrap();
    assert!(rm.success());
    for sequence in acked + 1..=acked + 3 {
        let a = rt.block_on(insert(&addr, batch(sequence))).unwrap();
        assert_eq!((a.sequence, a.stored, a.duplicate), (sequence, N as u32, false));
    }
    acked += 3;
    let st = replay_stats(&rt, &addr);
    assert_eq!(st.size, acked * N as u64, "{st:?}");

    // Killed: the restart on the same disk has every acknowledged transition, once.
    replay.child.kill().unwrap();
    let _ = replay.child.wait();
    let mut replay2 = replay_on(&disk, &snap, &addr);
    assert_eq!(replay2.wait_addr(Duration::from_secs(60)), addr);
    let st = replay_stats(&rt, &addr);
    assert_eq!((st.size, st.inserts), (acked * N as u64, acked * N as u64), "{st:?}");
    let rec = st.actors.iter().find(|r| r.actor_id.starts_with("disk#")).unwrap();
    assert_eq!(rec.last_sequence, acked, "{st:?}");
    // A resent acknowledged batch is a duplicate, not a second copy.
    let dup = rt.block_on(insert(&addr, batch(acked))).unwrap();
    assert!(dup.duplicate, "{dup:?}");
    replay2.stop();
    drop(disk);
}
