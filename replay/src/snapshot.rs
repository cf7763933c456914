//! Replay snapshots: the table's items, counters, phase and per-actor sequence numbers in one
//! file, so a restarted server continues where it stopped (and retried batches stay
//! exactly-once across the restart). The log ([`crate::wal`]) holds what happened after it.
//!
//! Layout: the magic `PMPRPL01`, a little-endian `u32` header length, a JSON header
//! ([`Header`]), then the live items oldest first — `s` and `s′` (`dim` f32 each), action
//! (u8), reward (f32), done (u8), priority (f64) — and last the XXH3-64 of everything before
//! it. The file is written to a temporary name and renamed, so a crash leaves the previous
//! snapshot intact.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::limiter::RateLimiter;
use crate::state::{ActorRecord, State};
use crate::store::StoreCounters;

const MAGIC: &[u8; 8] = b"PMPRPL01";

/// Errors of reading or writing a snapshot.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// The file system failed.
    #[error("replay snapshot {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a valid snapshot.
    #[error("replay snapshot {path}: {what}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
}

/// The JSON header.
#[derive(Debug, Serialize, Deserialize)]
struct Header {
    dim: usize,
    items: usize,
    phase: u32,
    counters: StoreCounters,
    limiter_inserts: u64,
    limiter_samples: u64,
    actors: HashMap<String, ActorRecord>,
    duplicate_batches: u64,
    stale_dropped: u64,
    /// First log segment whose records are not in this snapshot (0: snapshots written before
    /// the log existed; every segment applies).
    #[serde(default)]
    wal_segment: u64,
    /// Streams forgotten beyond max_streams.
    #[serde(default)]
    streams_forgotten: u64,
}

pub(crate) fn encode(st: &State, wal_segment: u64) -> Vec<u8> {
    let header = Header {
        dim: st.store.dim(),
        items: st.store.len(),
        phase: st.phase,
        counters: st.store.counters(),
        limiter_inserts: st.limiter.inserts,
        limiter_samples: st.limiter.samples,
        actors: st.actors.clone(),
        duplicate_batches: st.duplicate_batches,
        stale_dropped: st.stale_dropped,
        wal_segment,
        streams_forgotten: st.streams_forgotten,
    };
    let json = serde_json::to_vec(&header).unwrap_or_default();
    let d = st.store.dim();
    let mut out = Vec::with_capacity(16 + json.len() + st.store.len() * (8 * d + 14) + 8);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    for key in st.store.keys() {
        if let Some((s, s2, a, r, done, p)) = st.store.get(key) {
            for x in s.iter().chain(s2) {
                out.extend_from_slice(&x.to_le_bytes());
            }
            out.push(a);
            out.extend_from_slice(&r.to_le_bytes());
            out.push(u8::from(done));
            out.extend_from_slice(&p.to_le_bytes());
        }
    }
    let h = xxhash_rust::xxh3::xxh3_64(&out);
    out.extend_from_slice(&h.to_le_bytes());
    out
}

pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SnapshotError> {
    let io = |source| SnapshotError::Io { path: path.to_path_buf(), source };
    if let Some(dir) = path.parent()
        && !dir.as_os_str().is_empty()
    {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let tmp = path.with_extension("tmp");
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp).map_err(io)?;
        f.write_all(bytes).map_err(io)?;
        f.sync_all().map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)?;
    Ok(())
}

/// Loads the snapshot into an empty table; returns the first log segment that follows it.
pub(crate) fn load(path: &Path, st: &mut State) -> Result<u64, SnapshotError> {
    let bytes =
        std::fs::read(path).map_err(|source| SnapshotError::Io { path: path.into(), source })?;
    let corrupt = |what: String| SnapshotError::Corrupt { path: path.into(), what };
    if bytes.len() < 20 || &bytes[..8] != MAGIC {
        return Err(corrupt("not a replay snapshot (bad magic)".into()));
    }
    let (body, sum) = bytes.split_at(bytes.len() - 8);
    let want = u64::from_le_bytes(sum.try_into().map_err(|_| corrupt("short file".into()))?);
    if xxhash_rust::xxh3::xxh3_64(body) != want {
        return Err(corrupt("checksum mismatch (truncated or damaged file)".into()));
    }
    let hlen = u32::from_le_bytes([body[8], body[9], body[10], body[11]]) as usize;
    let json = body.get(12..12 + hlen).ok_or_else(|| corrupt("header runs past the end".into()))?;
    let h: Header = serde_json::from_slice(json).map_err(|e| corrupt(format!("header: {e}")))?;
    let cfg_dim = st.store.dim();
    if h.items > 0 && cfg_dim != 0 && cfg_dim != h.dim {
        return Err(corrupt(format!(
            "holds {}-value embeddings, the server is configured for {cfg_dim}",
            h.dim
        )));
    }
    let rec = 8 * h.dim + 14;
    let items = &body[12 + hlen..];
    if items.len() != h.items * rec {
        return Err(corrupt(format!(
            "{} bytes of items, the header announces {} items of {rec} bytes",
            items.len(),
            h.items
        )));
    }
    // A smaller capacity than the snapshot's keeps the newest items.
    let skip = h.items.saturating_sub(st.store.capacity());
    let counters = StoreCounters { evictions: h.counters.evictions + skip as u64, ..h.counters };
    st.store.restore_keys(h.counters.inserts.saturating_sub((h.items - skip) as u64), counters);
    let f32s = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    };
    for r in items.chunks_exact(rec).skip(skip) {
        let d = h.dim * 4;
        let s = f32s(&r[..d]);
        let s2 = f32s(&r[d..2 * d]);
        let a = r[2 * d];
        let reward = f32::from_le_bytes([r[2 * d + 1], r[2 * d + 2], r[2 * d + 3], r[2 * d + 4]]);
        let done = r[2 * d + 5] != 0;
        let mut p = [0u8; 8];
        p.copy_from_slice(&r[2 * d + 6..2 * d + 14]);
        st.store.push_values(&s, &s2, a, reward, done, f64::from_le_bytes(p));
    }
    st.phase = h.phase;
    st.limiter =
        RateLimiter { cfg: st.limiter.cfg, inserts: h.limiter_inserts, samples: h.limiter_samples };
    st.actors = h.actors;
    st.duplicate_batches = h.duplicate_batches;
    st.stale_dropped = h.stale_dropped;
    st.streams_forgotten = h.streams_forgotten;
    Ok(h.wal_segment)
}
