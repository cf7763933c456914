//! The replay's write-ahead log: every change of the table is appended here before it is
//! acknowledged, so what an actor was told is stored survives the server being killed.
//!
//! # Durability policy ([`WalSync`])
//! - `write` (default): each record is handed to the operating system (`write(2)`) before the
//!   acknowledgement. A killed process (SIGKILL, OOM, panic) loses nothing acknowledged; a
//!   machine that loses power may lose what the kernel had not written yet.
//! - `fsync`: the acknowledgement also waits for `fdatasync` of the record. Waiters are
//!   group-committed: one sync covers every record appended before it started, so concurrent
//!   streams share syncs. Survives a power loss.
//! - `off`: no log; what was acknowledged since the last snapshot is lost with the process.
//!
//! # Files
//! The log lives beside the snapshot `S` as segments `S.wal.0000000001`, `S.wal.0000000002`, …
//! A snapshot records the first segment that is not in it: taking one rotates the log to a new
//! segment under the table's lock, writes the snapshot, then deletes the older segments. A
//! restart loads the snapshot and replays the segments from that number on, in order.
//!
//! # Records
//! `[u32 length][u64 XXH3-64 of the payload][payload]`, little-endian; the payload is a kind
//! byte and its body: 1 an accepted `InsertBatch` (protobuf; stored or dropped as stale),
//! 2 a Reset to a phase (`u32`, then 1 when it kept the items, then the embedding size `u32`), 3 items sampled (`u64`, the rate limiter's counter),
//! 4 an `UpdatePrioritiesRequest` (protobuf). A record cut short or failing its checksum at the
//! end of the last segment is a write torn by a crash (never acknowledged): it is dropped, the
//! file truncated before it, and the drop logged. Anywhere else (a closed segment, or a damaged
//! record with bytes after its frame) it is corruption and the server refuses to start.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use prost::Message;
use serde::{Deserialize, Serialize};

use pmp_proto::v1::{InsertBatch, UpdatePrioritiesRequest};

use crate::state::{Admission, State};

/// When an acknowledged change is durable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum WalSync {
    /// No log.
    Off,
    /// Written to the operating system before the acknowledgement.
    #[default]
    Write,
    /// Synced to the disk before the acknowledgement (group commit).
    Fsync,
}

impl WalSync {
    /// `off`, `write` or `fsync`.
    pub fn name(self) -> &'static str {
        match self {
            WalSync::Off => "off",
            WalSync::Write => "write",
            WalSync::Fsync => "fsync",
        }
    }
}

impl std::str::FromStr for WalSync {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "off" => Ok(WalSync::Off),
            "write" => Ok(WalSync::Write),
            "fsync" => Ok(WalSync::Fsync),
            other => Err(format!("unknown log sync `{other}` (expected off, write or fsync)")),
        }
    }
}

/// Errors of the log.
#[derive(Debug, thiserror::Error)]
pub enum WalError {
    /// The file system failed.
    #[error("replay log {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A record that cannot be a torn tail is damaged, or does not apply to the table.
    #[error("replay log {path}, byte {offset}: {what}")]
    Corrupt {
        /// The segment.
        path: PathBuf,
        /// Offset of the record.
        offset: u64,
        /// What is wrong.
        what: String,
    },
}

/// One change of the table.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Record {
    /// An accepted batch.
    Insert(InsertBatch),
    /// The table moved to this phase (keeping its items or not) and took an embedding size
    /// (0: none given).
    Reset(u32, bool, u32),
    /// Items sampled.
    Samples(u64),
    /// New priorities.
    Priorities(UpdatePrioritiesRequest),
}

const HEADER: usize = 12;

/// Appends one record frame of `payload` to `out`: its length (u32 LE), its XXH3-64 (LE),
/// the payload.
fn push_frame(out: &mut Vec<u8>, payload: &[u8]) {
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&xxhash_rust::xxh3::xxh3_64(payload).to_le_bytes());
    out.extend_from_slice(payload);
}

/// A log segment of record `payloads` (each a kind byte and its body), every frame's length
/// and checksum right: what the fuzz harnesses give the reader so that mutated payloads
/// reach the record decoder.
pub fn frame_payloads<P: AsRef<[u8]>>(payloads: &[P]) -> Vec<u8> {
    let mut out = Vec::new();
    for p in payloads {
        push_frame(&mut out, p.as_ref());
    }
    out
}

/// The payloads of a record list as the fuzz harnesses write one (the input of the
/// `replay_log_records` target): each payload's length as u32 LE, then the payload; a length
/// past the end takes the rest.
pub fn split_payload_list(mut bytes: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    while let Some((len, rest)) = bytes.split_first_chunk::<4>() {
        let n = (u32::from_le_bytes(*len) as usize).min(rest.len());
        out.push(&rest[..n]);
        bytes = &rest[n..];
    }
    out
}
/// Largest record accepted when reading: a whole gRPC message and its kind byte.
const MAX_RECORD: usize = pmp_proto::MAX_MESSAGE_BYTES + 64;

impl Record {
    /// The framed bytes.
    fn frame(&self) -> Vec<u8> {
        let mut payload = Vec::new();
        match self {
            Record::Insert(b) => {
                payload.reserve(1 + b.encoded_len());
                payload.push(1);
                b.encode(&mut payload).unwrap_or_default();
            }
            Record::Reset(p, keep, dim) => {
                payload.push(2);
                payload.extend_from_slice(&p.to_le_bytes());
                payload.push(u8::from(*keep));
                payload.extend_from_slice(&dim.to_le_bytes());
            }
            Record::Samples(n) => {
                payload.push(3);
                payload.extend_from_slice(&n.to_le_bytes());
            }
            Record::Priorities(r) => {
                payload.reserve(1 + r.encoded_len());
                payload.push(4);
                r.encode(&mut payload).unwrap_or_default();
            }
        }
        let mut out = Vec::with_capacity(HEADER + payload.len());
        push_frame(&mut out, &payload);
        out
    }

    fn decode(payload: &[u8]) -> Result<Record, String> {
        let (&kind, body) = payload.split_first().ok_or("empty record")?;
        let fixed = |n: usize| -> Result<&[u8], String> {
            (body.len() == n).then_some(body).ok_or_else(|| {
                format!("record of kind {kind} has {} bytes, expected {n}", body.len())
            })
        };
        match kind {
            1 => InsertBatch::decode(body).map(Record::Insert).map_err(|e| format!("insert: {e}")),
            2 => {
                let b = fixed(9)?;
                Ok(Record::Reset(
                    u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
                    b[4] != 0,
                    u32::from_le_bytes([b[5], b[6], b[7], b[8]]),
                ))
            }
            3 => {
                let mut a = [0u8; 8];
                a.copy_from_slice(fixed(8)?);
                Ok(Record::Samples(u64::from_le_bytes(a)))
            }
            4 => UpdatePrioritiesRequest::decode(body)
                .map(Record::Priorities)
                .map_err(|e| format!("priorities: {e}")),
            other => Err(format!("unknown record kind {other}")),
        }
    }
}

/// The path of segment `n` of the log beside `base`.
pub fn segment_path(base: &Path, n: u64) -> PathBuf {
    let mut name = base.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".wal.{n:010}"));
    base.with_file_name(name)
}

/// The log's segments beside `base`, by number.
pub fn segments(base: &Path) -> Result<Vec<(u64, PathBuf)>, WalError> {
    let dir = match base.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let prefix = format!("{}.wal.", base.file_name().unwrap_or_default().to_string_lossy());
    let mut out = Vec::new();
    let rd = match std::fs::read_dir(&dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(source) => return Err(WalError::Io { path: dir, source }),
    };
    for entry in rd {
        let entry = entry.map_err(|source| WalError::Io { path: dir.clone(), source })?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if let Some(n) = name.strip_prefix(&prefix).and_then(|s| s.parse::<u64>().ok()) {
            out.push((n, entry.path()));
        }
    }
    out.sort();
    Ok(out)
}

/// Syncs the current segment for waiters outside the table's lock (group commit).
#[derive(Debug)]
pub(crate) struct Syncer {
    inner: Mutex<SyncInner>,
    /// Bytes appended since the log was opened (a position over all segments).
    written: AtomicU64,
}

#[derive(Debug)]
struct SyncInner {
    file: File,
    path: PathBuf,
    synced: u64,
}

impl Syncer {
    /// Returns once every byte up to `pos` is on the disk. One sync serves every waiter whose
    /// record was appended before it began.
    pub(crate) fn sync_to(&self, pos: u64) -> Result<(), WalError> {
        let mut g = self.inner.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if g.synced >= pos {
            return Ok(());
        }
        let target = self.written.load(Ordering::Acquire);
        g.file.sync_data().map_err(|source| WalError::Io { path: g.path.clone(), source })?;
        g.synced = g.synced.max(target);
        Ok(())
    }
}

/// The open log: appends go to the newest segment.
#[derive(Debug)]
pub(crate) struct Wal {
    base: PathBuf,
    file: File,
    path: PathBuf,
    segment: u64,
    len: u64,
    sync: WalSync,
    syncer: std::sync::Arc<Syncer>,
}

fn open_segment(path: &Path) -> Result<File, WalError> {
    let f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|source| WalError::Io { path: path.into(), source })?;
    // The directory entry of a new segment must survive a power loss too.
    if let Some(dir) = path.parent()
        && let Ok(d) = File::open(if dir.as_os_str().is_empty() { Path::new(".") } else { dir })
    {
        let _ = d.sync_all();
    }
    Ok(f)
}

impl Wal {
    /// Starts segment `segment` beside `base` (a new, empty file).
    pub(crate) fn create(base: &Path, segment: u64, sync: WalSync) -> Result<Wal, WalError> {
        if let Some(dir) = base.parent()
            && !dir.as_os_str().is_empty()
        {
            std::fs::create_dir_all(dir)
                .map_err(|source| WalError::Io { path: dir.into(), source })?;
        }
        let path = segment_path(base, segment);
        let file = open_segment(&path)?;
        file.set_len(0).map_err(|source| WalError::Io { path: path.clone(), source })?;
        let clone =
            file.try_clone().map_err(|source| WalError::Io { path: path.clone(), source })?;
        Ok(Wal {
            base: base.into(),
            syncer: std::sync::Arc::new(Syncer {
                inner: Mutex::new(SyncInner { file: clone, path: path.clone(), synced: 0 }),
                written: AtomicU64::new(0),
            }),
            file,
            path,
            segment,
            len: 0,
            sync,
        })
    }

    /// The policy.
    pub(crate) fn sync_policy(&self) -> WalSync {
        self.sync
    }

    /// The syncer for waiters.
    pub(crate) fn syncer(&self) -> std::sync::Arc<Syncer> {
        std::sync::Arc::clone(&self.syncer)
    }

    /// Appends one record; returns the log position after it (for [`Syncer::sync_to`]). A
    /// failed write is cut off again, so the segment stays a sequence of whole records.
    pub(crate) fn append(&mut self, rec: &Record) -> Result<u64, WalError> {
        let bytes = rec.frame();
        if let Err(source) = self.file.write_all(&bytes) {
            let _ = self.file.set_len(self.len);
            return Err(WalError::Io { path: self.path.clone(), source });
        }
        self.len += bytes.len() as u64;
        Ok(self.syncer.written.fetch_add(bytes.len() as u64, Ordering::AcqRel) + bytes.len() as u64)
    }

    /// Closes the current segment (synced) and starts the next; returns its number.
    pub(crate) fn rotate(&mut self) -> Result<u64, WalError> {
        self.file.sync_data().map_err(|source| WalError::Io { path: self.path.clone(), source })?;
        let next = self.segment + 1;
        let path = segment_path(&self.base, next);
        let file = open_segment(&path)?;
        file.set_len(0).map_err(|source| WalError::Io { path: path.clone(), source })?;
        let clone =
            file.try_clone().map_err(|source| WalError::Io { path: path.clone(), source })?;
        {
            let mut g = self.syncer.inner.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            g.file = clone;
            g.path = path.clone();
            g.synced = self.syncer.written.load(Ordering::Acquire);
        }
        self.file = file;
        self.path = path;
        self.segment = next;
        self.len = 0;
        Ok(next)
    }
}

/// Deletes the segments beside `base` numbered below `first` (they are in a snapshot).
pub(crate) fn remove_before(base: &Path, first: u64) -> Result<usize, WalError> {
    let mut n = 0;
    for (k, path) in segments(base)? {
        if k < first {
            std::fs::remove_file(&path).map_err(|source| WalError::Io { path, source })?;
            n += 1;
        }
    }
    Ok(n)
}

/// What recovery replayed.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Recovered {
    /// Segments read.
    pub segments: usize,
    /// Records applied.
    pub records: u64,
    /// Batches among them.
    pub batches: u64,
    /// Bytes of a torn tail record dropped (0 after a clean stop).
    pub torn_bytes: u64,
    /// The number for the next segment.
    pub next_segment: u64,
}

/// Applies the segments beside `base` numbered `first` and above to `st`, in order.
pub(crate) fn recover(base: &Path, first: u64, st: &mut State) -> Result<Recovered, WalError> {
    let all = segments(base)?;
    let mut out = Recovered { next_segment: first.max(1), ..Recovered::default() };
    let live: Vec<&(u64, PathBuf)> = all.iter().filter(|(k, _)| *k >= first).collect();
    for (i, (k, path)) in live.iter().enumerate() {
        let last = i + 1 == live.len();
        let bytes =
            std::fs::read(path).map_err(|source| WalError::Io { path: path.clone(), source })?;
        let corrupt = |offset: usize, what: String| WalError::Corrupt {
            path: path.clone(),
            offset: offset as u64,
            what,
        };
        let mut at = 0usize;
        while at < bytes.len() {
            let rest = &bytes[at..];
            let whole = rest.len() >= HEADER && {
                let len = u32::from_le_bytes([rest[0], rest[1], rest[2], rest[3]]) as usize;
                len <= MAX_RECORD && rest.len() >= HEADER + len && {
                    let mut h = [0u8; 8];
                    h.copy_from_slice(&rest[4..12]);
                    xxhash_rust::xxh3::xxh3_64(&rest[HEADER..HEADER + len]) == u64::from_le_bytes(h)
                }
            };
            if !whole {
                if !last {
                    return Err(corrupt(at, "damaged record in a closed segment".into()));
                }
                // A torn write is the tail of the file: a record whose frame ends before the
                // end of the file, with bytes after it, failed its checksum for another
                // reason, and the records after it were acknowledged.
                if rest.len() >= HEADER {
                    let len = u32::from_le_bytes([rest[0], rest[1], rest[2], rest[3]]) as usize;
                    if len <= MAX_RECORD && rest.len() > HEADER + len {
                        return Err(corrupt(
                            at,
                            format!(
                                "damaged record followed by {} more bytes (not a torn tail)",
                                rest.len() - HEADER - len
                            ),
                        ));
                    }
                }
                let torn = (bytes.len() - at) as u64;
                tracing::warn!(
                    path = %path.display(),
                    offset = at,
                    bytes = torn,
                    "replay log ends in a torn record (a write cut by a crash, never acknowledged); dropped"
                );
                let f = OpenOptions::new()
                    .write(true)
                    .open(path)
                    .map_err(|source| WalError::Io { path: path.clone(), source })?;
                f.set_len(at as u64)
                    .map_err(|source| WalError::Io { path: path.clone(), source })?;
                out.torn_bytes = torn;
                break;
            }
            let len = u32::from_le_bytes([rest[0], rest[1], rest[2], rest[3]]) as usize;
            let rec = Record::decode(&rest[HEADER..HEADER + len]).map_err(|w| corrupt(at, w))?;
            if matches!(rec, Record::Insert(_)) {
                out.batches += 1;
            }
            apply(st, rec).map_err(|w| corrupt(at, w))?;
            out.records += 1;
            at += HEADER + len;
        }
        out.segments += 1;
        out.next_segment = out.next_segment.max(k + 1);
    }
    Ok(out)
}

/// Replays one record onto the table, through the same checks as the live server.
fn apply(st: &mut State, rec: Record) -> Result<(), String> {
    match rec {
        Record::Insert(b) => match st.admission(&b) {
            // Already in the snapshot the log continues (idempotent).
            Admission::Duplicate => Ok(()),
            Admission::SkipsAhead { expected } => Err(format!(
                "batch {} of stream `{}` skips ahead; expected {expected}",
                b.sequence, b.actor_id
            )),
            Admission::Next => {
                st.check_insert(&b).map_err(|e| e.to_string())?;
                st.apply_insert(&b);
                Ok(())
            }
        },
        Record::Reset(p, keep, dim) => {
            if st.check_reset(p).map_err(|e| e.to_string())? {
                st.apply_reset(p, keep);
            }
            st.apply_dim(dim as usize);
            Ok(())
        }
        Record::Samples(n) => {
            st.store.count_samples(n);
            st.note_samples(n);
            Ok(())
        }
        Record::Priorities(r) => {
            st.store.update_priorities(&r.keys, &r.priorities).map_err(|e| e.to_string())?;
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_through_their_frames() {
        let recs = [
            Record::Insert(InsertBatch {
                actor_id: "a".into(),
                sequence: 7,
                phase: 2,
                transitions: vec![pmp_proto::v1::Transition {
                    embedding: vec![0, 0, 128, 63].into(),
                    action: 3,
                    reward: -1.5,
                    next_embedding: vec![0, 0, 0, 64].into(),
                    done: true,
                    priority: 0.0,
                }],
                timeout_ms: 0,
            }),
            Record::Reset(3, true, 72),
            Record::Samples(1 << 40),
            Record::Priorities(UpdatePrioritiesRequest {
                keys: vec![1, 2],
                priorities: vec![0.5, 2.0],
            }),
        ];
        for r in recs {
            let f = r.frame();
            let len = u32::from_le_bytes([f[0], f[1], f[2], f[3]]) as usize;
            assert_eq!(f.len(), HEADER + len);
            assert_eq!(Record::decode(&f[HEADER..]).unwrap(), r);
        }
        assert!(Record::decode(&[9, 1]).unwrap_err().contains("unknown record kind 9"));
        assert!(Record::decode(&[2, 1]).unwrap_err().contains("expected 9"));
    }

    #[test]
    fn segments_are_listed_in_number_order_and_only_their_own() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("snap");
        for n in [3u64, 1, 12] {
            std::fs::write(segment_path(&base, n), b"").unwrap();
        }
        std::fs::write(dir.path().join("other.wal.0000000002"), b"").unwrap();
        std::fs::write(dir.path().join("snap.wal.x"), b"").unwrap();
        let got: Vec<u64> = segments(&base).unwrap().into_iter().map(|(k, _)| k).collect();
        assert_eq!(got, vec![1, 3, 12]);
        assert_eq!(remove_before(&base, 3).unwrap(), 1);
        let got: Vec<u64> = segments(&base).unwrap().into_iter().map(|(k, _)| k).collect();
        assert_eq!(got, vec![3, 12]);
    }
}
