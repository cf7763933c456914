//! The table state behind the server's mutex, and the state changes that the server makes
//! and that recovery replays from the log ([`crate::wal`]): one definition of each, so a
//! recovered table is the table that acknowledged.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use pmp_proto::v1::InsertBatch;

use crate::limiter::RateLimiter;
use crate::store::{StoreError, TransitionStore};

/// Highest phase a Reset may name: the learner moves one phase at a time, so a larger value is
/// a client error, not a curriculum.
pub const MAX_PHASE: u32 = 65_535;

/// What the table remembers of one insert stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActorRecord {
    /// Last acknowledged sequence number.
    pub last_sequence: u64,
    /// Transitions acknowledged (stored, or dropped as stale).
    pub transitions: u64,
    /// When the stream last had a batch accepted, milliseconds since the Unix epoch (0:
    /// written before this was kept).
    #[serde(default)]
    pub last_active_ms: u64,
}

fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// Default number of insert streams a table remembers (their last sequence numbers).
pub const DEFAULT_MAX_STREAMS: usize = 10_000;

/// Everything behind the mutex.
#[derive(Debug)]
pub(crate) struct State {
    pub(crate) store: TransitionStore,
    pub(crate) limiter: RateLimiter,
    pub(crate) actors: HashMap<String, ActorRecord>,
    pub(crate) phase: u32,
    pub(crate) duplicate_batches: u64,
    pub(crate) stale_dropped: u64,
    pub(crate) insert_timeouts: u64,
    pub(crate) sample_timeouts: u64,
    pub(crate) blocked_inserts: u64,
    pub(crate) blocked_samples: u64,
    /// The open log (a snapshot configured and the log not `off`).
    pub(crate) wal: Option<crate::wal::Wal>,
    /// First log segment not yet in a snapshot (what a snapshot records without an open log).
    pub(crate) wal_floor: u64,
    /// Streams remembered at most; beyond, the least recently active one is forgotten (if it
    /// comes back it is told to start again at 1).
    pub(crate) max_streams: usize,
    /// Streams forgotten so.
    pub(crate) streams_forgotten: u64,
}

/// How a batch's sequence number relates to what its stream has had acknowledged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Admission {
    /// The next batch of the stream (or batch 1 of a new stream).
    Next,
    /// Already acknowledged: acknowledge again, store nothing.
    Duplicate,
    /// A gap: batches between were never acknowledged here.
    SkipsAhead {
        /// The sequence number the stream must send next.
        expected: u64,
    },
}

/// What storing an admitted batch did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Applied {
    /// Stored this many transitions.
    Stored(u64),
    /// The batch was collected in an older phase: acknowledged, dropped.
    Stale(u64),
}

/// A state change refused.
#[derive(Debug, thiserror::Error)]
pub enum Refused {
    /// The batch's phase is ahead of the table's.
    #[error(
        "batch phase {batch} is ahead of the table's phase {table}; phases advance only by the learner's Reset"
    )]
    PhaseAhead {
        /// The batch's phase.
        batch: u32,
        /// The table's phase.
        table: u32,
    },
    /// A Reset to an older phase.
    #[error("ResetRequest.phase {asked} is older than the table's phase {table}")]
    PhaseBehind {
        /// The phase asked for.
        asked: u32,
        /// The table's phase.
        table: u32,
    },
    /// A Reset beyond [`MAX_PHASE`].
    #[error("ResetRequest.phase {0} exceeds the limit {MAX_PHASE}")]
    PhaseTooLarge(u32),
    /// A transition the table cannot hold.
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl State {
    /// An empty table.
    pub(crate) fn new(store: TransitionStore, limiter: RateLimiter) -> State {
        State {
            store,
            limiter,
            actors: HashMap::new(),
            phase: 0,
            duplicate_batches: 0,
            stale_dropped: 0,
            insert_timeouts: 0,
            sample_timeouts: 0,
            blocked_inserts: 0,
            blocked_samples: 0,
            wal: None,
            wal_floor: 0,
            max_streams: DEFAULT_MAX_STREAMS,
            streams_forgotten: 0,
        }
    }

    /// Where `batch` stands in its stream.
    pub(crate) fn admission(&self, batch: &InsertBatch) -> Admission {
        match self.actors.get(&batch.actor_id).map(|r| r.last_sequence) {
            // A stream starts at 1: a later first number means batches this table never saw.
            None if batch.sequence == 1 => Admission::Next,
            None => Admission::SkipsAhead { expected: 1 },
            Some(last) if batch.sequence <= last => Admission::Duplicate,
            Some(last) if batch.sequence == last + 1 => Admission::Next,
            Some(last) => Admission::SkipsAhead { expected: last + 1 },
        }
    }

    /// Checks an admitted batch against the table without changing what it holds (the
    /// embedding size is fixed by the first batch of a table configured without one).
    pub(crate) fn check_insert(&mut self, batch: &InsertBatch) -> Result<(), Refused> {
        if batch.phase > self.phase {
            return Err(Refused::PhaseAhead { batch: batch.phase, table: self.phase });
        }
        if batch.phase == self.phase {
            self.store.validate(&batch.transitions)?;
        }
        Ok(())
    }

    /// Stores (or drops as stale) a batch that [`check_insert`](Self::check_insert) accepted,
    /// and moves its stream's sequence on.
    pub(crate) fn apply_insert(&mut self, batch: &InsertBatch) -> Applied {
        let n = batch.transitions.len() as u64;
        let applied = if batch.phase < self.phase {
            self.stale_dropped += n;
            Applied::Stale(n)
        } else {
            self.store.insert_validated(&batch.transitions);
            self.limiter.inserts += n;
            Applied::Stored(n)
        };
        let fresh = !self.actors.contains_key(&batch.actor_id);
        let rec = self.actors.entry(batch.actor_id.clone()).or_default();
        rec.last_sequence = batch.sequence;
        rec.transitions += n;
        rec.last_active_ms = now_ms();
        if fresh && self.actors.len() > self.max_streams.max(1) {
            // The record map is bounded: the stream idle the longest goes.
            let oldest = self
                .actors
                .iter()
                .filter(|(id, _)| **id != batch.actor_id)
                .min_by_key(|(_, r)| r.last_active_ms)
                .map(|(id, _)| id.clone());
            if let Some(id) = oldest {
                self.actors.remove(&id);
                self.streams_forgotten += 1;
            }
        }
        applied
    }

    /// Checks a Reset: `Ok(true)` when it moves the phase, `Ok(false)` for the current phase.
    pub(crate) fn check_reset(&self, phase: u32) -> Result<bool, Refused> {
        if phase > MAX_PHASE {
            return Err(Refused::PhaseTooLarge(phase));
        }
        if phase < self.phase {
            return Err(Refused::PhaseBehind { asked: phase, table: self.phase });
        }
        Ok(phase > self.phase)
    }

    /// Moves the table to a newer phase; unless `keep_items`, every item is cleared and the
    /// limiter restarted. Returns the items removed.
    pub(crate) fn apply_reset(&mut self, phase: u32, keep_items: bool) -> u64 {
        let n = if keep_items {
            0
        } else {
            self.limiter.reset();
            self.store.clear()
        };
        self.phase = phase;
        n
    }

    /// Takes the learner's embedding size: a table of another size is cleared first. Returns
    /// the items removed.
    pub(crate) fn apply_dim(&mut self, dim: usize) -> u64 {
        if dim == 0 || dim == self.store.dim() {
            return 0;
        }
        let n = if self.store.is_empty() { 0 } else { self.store.clear() };
        if n > 0 {
            self.limiter.reset();
        }
        // Cannot fail: the store is empty now.
        let _ = self.store.set_dim(dim);
        n
    }

    /// Counts `n` sampled items in the limiter (the store counts its own draws).
    pub(crate) fn note_samples(&mut self, n: u64) {
        self.limiter.samples += n;
    }
}
