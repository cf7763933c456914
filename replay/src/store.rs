//! The transition store behind the replay service: a bounded ring of transitions held as flat
//! arrays, FIFO eviction, uniform or prioritized sampling (a sum tree over `priority^α`).
//!
//! Items get increasing keys (`0, 1, 2, …` in insertion order, continuing across resets);
//! key `k` lives in slot `k % capacity`. A transition's two embeddings sit side by side in one
//! `f32` arena (`2·dim` values per slot), its action, reward and done flag in their own arrays:
//! `8·dim + 6` bytes per item, plus 16 bytes of sum tree under prioritized sampling. The
//! arrays grow in steps of at most [`GROW_STEP`] slots up to the capacity, so a large capacity
//! costs nothing until it fills.
//!
//! Sampling draws with replacement with the store's seeded generator: reproducible given the
//! seed and the sequence of calls.

use std::hint::black_box;

use prost::bytes::BytesMut;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use pmp_proto::v1::{SampledBatch, Transition};
use pmp_proto::{f32_le_bytes, write_f32_le};

/// Default bound on the magnitude of embedding values and rewards.
pub const DEFAULT_MAX_ABS: f32 = 1e6;

/// Slots added at a time when the arrays grow.
pub const GROW_STEP: usize = 1 << 16;

/// How items are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SamplerKind {
    /// Every live item equally likely.
    #[default]
    Uniform,
    /// Item `i` with probability `p_i^α / Σ p^α` (Schaul et al. 2016; Ape-X).
    Prioritized,
}

impl SamplerKind {
    /// `uniform` or `prioritized`.
    pub fn name(self) -> &'static str {
        match self {
            SamplerKind::Uniform => "uniform",
            SamplerKind::Prioritized => "prioritized",
        }
    }
}

impl std::str::FromStr for SamplerKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "uniform" => Ok(SamplerKind::Uniform),
            "prioritized" => Ok(SamplerKind::Prioritized),
            other => Err(format!("unknown sampler `{other}` (expected uniform or prioritized)")),
        }
    }
}

/// Errors of the store; each names the field at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StoreError {
    /// A store needs room for at least one item.
    #[error("replay capacity must be at least 1")]
    ZeroCapacity,
    /// An embedding's byte length is not `4 · dim`.
    #[error("{field}: {got} bytes, but the table holds {dim}-value embeddings ({} bytes)", 4 * dim)]
    EmbeddingSize {
        /// Which field, e.g. `transitions[3].next_embedding`.
        field: String,
        /// Bytes sent.
        got: usize,
        /// Values per embedding of the table.
        dim: usize,
    },
    /// An embedding holds a non-finite value, or one beyond the table's bound.
    #[error(
        "{field}: value {index} is {value:e}, outside the bound ±{bound:e} (ReplayConfig::max_abs_value)"
    )]
    NonFinite {
        /// Which field.
        field: String,
        /// Index of the bad value.
        index: usize,
        /// The value.
        value: f32,
        /// The bound.
        bound: f32,
    },
    /// An action index outside `0..20`.
    #[error("{field}: action {got} is outside 0..20")]
    Action {
        /// Which field.
        field: String,
        /// The index sent.
        got: u32,
    },
    /// A reward or priority that is not finite (or a negative priority).
    #[error("{field}: {what}")]
    Value {
        /// Which field.
        field: String,
        /// What is wrong.
        what: String,
    },
    /// Sampling from a store without items.
    #[error("cannot sample {requested} items from an empty replay table")]
    Empty {
        /// Batch size asked for.
        requested: usize,
    },
}

/// A binary sum tree over `n` leaves (`n` a power of two): `O(log n)` updates and
/// prefix-sum searches.
#[derive(Debug, Clone)]
struct SumTree {
    n: usize,
    nodes: Vec<f64>,
}

impl SumTree {
    fn new(leaves: usize) -> SumTree {
        let n = leaves.max(1).next_power_of_two();
        SumTree { n, nodes: vec![0.0; 2 * n] }
    }

    fn total(&self) -> f64 {
        self.nodes[1]
    }

    fn get(&self, i: usize) -> f64 {
        self.nodes[self.n + i]
    }

    fn set(&mut self, i: usize, v: f64) {
        let mut j = self.n + i;
        self.nodes[j] = v;
        while j > 1 {
            j /= 2;
            self.nodes[j] = self.nodes[2 * j] + self.nodes[2 * j + 1];
        }
    }

    /// The leaf whose cumulative range holds `u` (`0 ≤ u < total`): one descent, the
    /// reference for [`SumTree::find_many`].
    #[cfg(test)]
    fn find(&self, mut u: f64) -> usize {
        let mut j = 1;
        while j < self.n {
            let left = self.nodes[2 * j];
            if u < left {
                j *= 2;
            } else {
                u -= left;
                j = 2 * j + 1;
            }
        }
        j - self.n
    }

    /// [`SumTree::find`] of every value in `us`, the descents taken one level at a time for
    /// all of them: the reads of one level do not depend on one another, so their cache misses
    /// overlap instead of following one another down each path.
    fn find_many(&self, us: &[f64]) -> Vec<usize> {
        let mut u = us.to_vec();
        let mut j = vec![1usize; us.len()];
        let mut width = 1;
        while width < self.n {
            for (j, u) in j.iter_mut().zip(u.iter_mut()) {
                let left = self.nodes[2 * *j];
                if *u < left {
                    *j *= 2;
                } else {
                    *u -= left;
                    *j = 2 * *j + 1;
                }
            }
            width *= 2;
        }
        j.into_iter().map(|j| j - self.n).collect()
    }

    fn clear(&mut self) {
        self.nodes.fill(0.0);
    }

    fn bytes(&self) -> usize {
        self.nodes.len() * 8
    }
}

/// Counters of a store.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct StoreCounters {
    /// Items inserted since creation (also the next key).
    pub inserts: u64,
    /// Items handed out by sampling (a batch of `n` counts `n`).
    pub samples: u64,
    /// Items evicted (FIFO) or removed by [`TransitionStore::clear`].
    pub evictions: u64,
}

/// The bounded transition store.
#[derive(Debug, Clone)]
pub struct TransitionStore {
    capacity: usize,
    dim: usize,
    sampler: SamplerKind,
    exponent: f64,
    states: Vec<f32>,
    action: Vec<u8>,
    reward: Vec<f32>,
    done: Vec<bool>,
    tree: Option<SumTree>,
    max_priority: f64,
    /// Key of the oldest live item.
    front: u64,
    /// Key stored in slot 0 when the arrays started filling (0, or the first key restored
    /// from a snapshot): key `k` lives in slot `(k − origin) % capacity`.
    origin: u64,
    counters: StoreCounters,
    rng: SmallRng,
    /// Largest magnitude accepted for an embedding value or a reward.
    max_abs: f32,
}

/// One drawn batch, in the wire form.
#[derive(Debug, Default)]
pub struct Drawn {
    /// The transitions.
    pub transitions: Vec<Transition>,
    /// Their keys.
    pub keys: Vec<u64>,
    /// Probability of each in one draw.
    pub probabilities: Vec<f64>,
}

impl Drawn {
    /// The `Sample` response carrying this batch, drawn from `table_size` live items of a
    /// table in `phase`.
    pub fn into_batch(self, table_size: u64, phase: u32) -> SampledBatch {
        SampledBatch {
            transitions: self.transitions,
            keys: self.keys,
            probabilities: self.probabilities,
            table_size,
            phase,
        }
    }
}

impl TransitionStore {
    /// An empty store of `capacity` items. `dim` is the embedding size (0: taken from the
    /// first insert). `exponent` is α of prioritized sampling.
    pub fn new(
        capacity: usize,
        dim: usize,
        sampler: SamplerKind,
        exponent: f64,
        seed: u64,
    ) -> Result<TransitionStore, StoreError> {
        if capacity == 0 {
            return Err(StoreError::ZeroCapacity);
        }
        if !(exponent.is_finite() && exponent >= 0.0) {
            return Err(StoreError::Value {
                field: "priority_exponent".into(),
                what: format!("must be finite and ≥ 0, got {exponent}"),
            });
        }
        Ok(TransitionStore {
            capacity,
            dim,
            sampler,
            exponent,
            states: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            done: Vec::new(),
            tree: (sampler == SamplerKind::Prioritized).then(|| SumTree::new(capacity)),
            max_priority: 1.0,
            front: 0,
            origin: 0,
            counters: StoreCounters::default(),
            rng: SmallRng::seed_from_u64(seed),
            max_abs: DEFAULT_MAX_ABS,
        })
    }

    /// Sets the largest magnitude accepted for embedding values and rewards (default
    /// [`DEFAULT_MAX_ABS`]): a finite but huge value (3e38) makes every loss that samples it
    /// infinite, so it is refused at the door.
    pub fn with_value_bound(mut self, max_abs: f32) -> Result<TransitionStore, StoreError> {
        if !(max_abs.is_finite() && max_abs > 0.0) {
            return Err(StoreError::Value {
                field: "max_abs_value".into(),
                what: format!("must be finite and > 0, got {max_abs}"),
            });
        }
        self.max_abs = max_abs;
        Ok(self)
    }

    /// Live items.
    pub fn len(&self) -> usize {
        (self.counters.inserts - self.front) as usize
    }

    /// Whether no item is live.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Maximum live items.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Embedding size (0 until known).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The sampler.
    pub fn sampler(&self) -> SamplerKind {
        self.sampler
    }

    /// Counters since creation.
    pub fn counters(&self) -> StoreCounters {
        self.counters
    }

    /// Keys of the live items.
    pub fn keys(&self) -> std::ops::Range<u64> {
        self.front..self.counters.inserts
    }

    /// Bytes held by the arrays (allocated, not only used) and the sum tree.
    pub fn bytes(&self) -> usize {
        self.states.capacity() * 4
            + self.action.capacity()
            + self.reward.capacity() * 4
            + self.done.capacity()
            + self.tree.as_ref().map_or(0, SumTree::bytes)
    }

    /// Checks a batch before anything of it is stored (so a batch is stored whole or not at
    /// all); fixes the embedding size on the first batch.
    pub fn validate(&mut self, batch: &[Transition]) -> Result<(), StoreError> {
        let mut dim = self.dim;
        for (i, t) in batch.iter().enumerate() {
            if dim == 0 {
                dim = t.embedding.len() / 4;
                if dim == 0 || t.embedding.len() % 4 != 0 {
                    return Err(StoreError::EmbeddingSize {
                        field: format!("transitions[{i}].embedding"),
                        got: t.embedding.len(),
                        dim: dim.max(1),
                    });
                }
            }
            for (name, bytes) in
                [("embedding", &t.embedding), ("next_embedding", &t.next_embedding)]
            {
                if bytes.len() != 4 * dim {
                    return Err(StoreError::EmbeddingSize {
                        field: format!("transitions[{i}].{name}"),
                        got: bytes.len(),
                        dim,
                    });
                }
                let bound = self.max_abs;
                if let Some((index, value)) = bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .enumerate()
                    .find(|(_, v)| !v.is_finite() || v.abs() > bound)
                {
                    return Err(StoreError::NonFinite {
                        field: format!("transitions[{i}].{name}"),
                        index,
                        value,
                        bound,
                    });
                }
            }
            if t.action >= 20 {
                return Err(StoreError::Action {
                    field: format!("transitions[{i}].action"),
                    got: t.action,
                });
            }
            if !t.reward.is_finite() || t.reward.abs() > self.max_abs {
                return Err(StoreError::Value {
                    field: format!("transitions[{i}].reward"),
                    what: format!(
                        "{:e} is outside the bound ±{:e} (ReplayConfig::max_abs_value)",
                        t.reward, self.max_abs
                    ),
                });
            }
            if !(t.priority.is_finite() && t.priority >= 0.0 && t.priority <= self.max_abs) {
                return Err(StoreError::Value {
                    field: format!("transitions[{i}].priority"),
                    what: format!("{} is not a finite value ≥ 0", t.priority),
                });
            }
        }
        self.dim = dim;
        Ok(())
    }

    /// Stores a batch that [`validate`](Self::validate) accepted, evicting the oldest items as
    /// needed; returns the key of the first.
    pub fn insert_validated(&mut self, batch: &[Transition]) -> u64 {
        let first = self.counters.inserts;
        for t in batch {
            let prio = if t.priority > 0.0 { f64::from(t.priority) } else { self.max_priority };
            self.push(&t.embedding, &t.next_embedding, t.action as u8, t.reward, t.done, prio);
        }
        first
    }

    /// Validates and stores a batch.
    pub fn insert(&mut self, batch: &[Transition]) -> Result<u64, StoreError> {
        self.validate(batch)?;
        Ok(self.insert_validated(batch))
    }

    fn slot(&self, key: u64) -> usize {
        ((key - self.origin) % self.capacity as u64) as usize
    }

    /// Stores one item given as little-endian embedding bytes (lengths already checked).
    fn push(&mut self, s: &[u8], s2: &[u8], action: u8, reward: f32, done: bool, prio: f64) {
        let key = self.counters.inserts;
        if self.len() == self.capacity {
            self.front += 1;
            self.counters.evictions += 1;
        }
        let slot = self.slot(key);
        let d = self.dim;
        if slot == self.action.len() {
            // Growing: the arrays are filled in slot order before the ring wraps.
            // Roughly doubling while small, then steps of GROW_STEP or an eighth.
            let want = (slot / 2).clamp(4096, GROW_STEP.max(slot / 8)).min(self.capacity - slot);
            if self.action.capacity() == slot {
                self.states.reserve_exact(want * 2 * d);
                self.action.reserve_exact(want);
                self.reward.reserve_exact(want);
                self.done.reserve_exact(want);
            }
            self.states
                .extend(s.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
            self.states
                .extend(s2.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
            self.action.push(action);
            self.reward.push(reward);
            self.done.push(done);
        } else {
            let dst = &mut self.states[slot * 2 * d..(slot + 1) * 2 * d];
            for (o, c) in dst.iter_mut().zip(s.chunks_exact(4).chain(s2.chunks_exact(4))) {
                *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            }
            self.action[slot] = action;
            self.reward[slot] = reward;
            self.done[slot] = done;
        }
        self.max_priority = self.max_priority.max(prio);
        let exponent = self.exponent;
        if let Some(tree) = &mut self.tree {
            tree.set(slot, prio.powf(exponent));
        }
        self.counters.inserts += 1;
    }

    /// Stores one item from `f32` slices (snapshots and tests).
    pub fn push_values(
        &mut self,
        s: &[f32],
        s2: &[f32],
        action: u8,
        reward: f32,
        done: bool,
        priority: f64,
    ) {
        if self.dim == 0 {
            self.dim = s.len();
        }
        let prio = if priority > 0.0 { priority } else { self.max_priority };
        self.push(&f32_le_bytes(s), &f32_le_bytes(s2), action, reward, done, prio);
    }

    /// The item of `key` as `(s, s′, action, reward, done, priority)`, if live.
    pub fn get(&self, key: u64) -> Option<(&[f32], &[f32], u8, f32, bool, f64)> {
        if !self.keys().contains(&key) {
            return None;
        }
        let slot = self.slot(key);
        let d = self.dim;
        let st = &self.states[slot * 2 * d..(slot + 1) * 2 * d];
        let prio = self.tree.as_ref().map_or(1.0, |t| {
            let p = t.get(slot);
            if self.exponent > 0.0 { p.powf(1.0 / self.exponent) } else { 1.0 }
        });
        Some((&st[..d], &st[d..], self.action[slot], self.reward[slot], self.done[slot], prio))
    }

    /// Draws `n` items with replacement.
    ///
    /// Three passes over the batch: the draws (the generator's calls in the same order as
    /// one item at a time, so a seed gives the same batch), then one read of every cache line
    /// the drawn items occupy, issued back to back so that the memory system serves them in
    /// parallel rather than one miss per field per item, then the copy into the wire form,
    /// from the caches. A table larger than the caches made the copy loop wait on main memory
    /// for most of its time (`replay/benches/sample.rs`; docs/performance.md, "The replay's
    /// sample path").
    pub fn sample(&mut self, n: usize) -> Result<Drawn, StoreError> {
        let len = self.len();
        if len == 0 {
            return Err(StoreError::Empty { requested: n });
        }
        let mut out = Drawn {
            transitions: Vec::with_capacity(n),
            keys: Vec::with_capacity(n),
            probabilities: Vec::with_capacity(n),
        };
        let front_slot = self.slot(self.front);
        let mut slots = Vec::with_capacity(n);
        match &self.tree {
            Some(tree) if tree.total() > 0.0 => {
                let total = tree.total();
                let (mut uniform, mut targets) = (Vec::with_capacity(n), Vec::with_capacity(n));
                for _ in 0..n {
                    uniform.push(self.front + self.rng.random_range(0..len as u64));
                    targets.push(self.rng.random::<f64>() * total);
                }
                let leaves = tree.find_many(&targets);
                for (mut slot, u) in leaves.into_iter().zip(uniform) {
                    // Guard against rounding landing on an empty leaf at the far end.
                    if slot >= self.action.len() || tree.get(slot) <= 0.0 {
                        slot = ((u - self.origin) % self.capacity as u64) as usize;
                    }
                    let off = (slot + self.capacity - front_slot) % self.capacity;
                    out.keys.push(self.front + off as u64);
                    out.probabilities.push(tree.get(slot) / total);
                    slots.push(slot);
                }
            }
            _ => {
                for _ in 0..n {
                    let key = self.front + self.rng.random_range(0..len as u64);
                    out.keys.push(key);
                    out.probabilities.push(1.0 / len as f64);
                    slots.push(self.slot(key));
                }
            }
        }
        black_box(self.touch(&slots));
        // One buffer for the whole batch; each transition's two fields are views into it.
        let d = self.dim;
        let mut buf = BytesMut::zeroed(n * 8 * d);
        for (row, &slot) in buf.chunks_exact_mut(8 * d).zip(&slots) {
            write_f32_le(row, &self.states[slot * 2 * d..(slot + 1) * 2 * d]);
        }
        let mut buf = buf.freeze();
        for &slot in &slots {
            let embedding = buf.split_to(4 * d);
            let next_embedding = buf.split_to(4 * d);
            out.transitions.push(Transition {
                embedding,
                action: u32::from(self.action[slot]),
                reward: self.reward[slot],
                next_embedding,
                done: self.done[slot],
                priority: 0.0,
            });
        }
        self.counters.samples += n as u64;
        Ok(out)
    }

    /// Reads one value from every cache line of the items in `slots` (their embeddings, then
    /// their action, reward and done entries). The loads do not depend on one another, so
    /// the processor keeps many misses in flight at once; the sum only keeps them from being
    /// optimised away.
    fn touch(&self, slots: &[usize]) -> f32 {
        const LINE: usize = 64 / std::mem::size_of::<f32>();
        let row = 2 * self.dim;
        let mut acc = 0.0f32;
        for &slot in slots {
            let st = &self.states[slot * row..(slot + 1) * row];
            acc += st.iter().step_by(LINE).sum::<f32>() + st.last().copied().unwrap_or(0.0);
        }
        let mut flags = 0u32;
        for &slot in slots {
            flags += u32::from(self.action[slot]) + u32::from(self.done[slot]);
            acc += self.reward[slot];
        }
        acc + flags as f32
    }

    /// Counts `n` items as sampled without drawing them (recovery from the log replays the
    /// counters of Sample calls, not their draws).
    pub fn count_samples(&mut self, n: u64) {
        self.counters.samples += n;
    }

    /// Sets the priorities of `keys`; returns (updated, missing). Uniform stores count every
    /// live key as updated and ignore the value.
    pub fn update_priorities(
        &mut self,
        keys: &[u64],
        priorities: &[f32],
    ) -> Result<(u32, u32), StoreError> {
        if keys.len() != priorities.len() {
            return Err(StoreError::Value {
                field: "priorities".into(),
                what: format!("{} priorities for {} keys", priorities.len(), keys.len()),
            });
        }
        if let Some(i) = priorities.iter().position(|p| !(p.is_finite() && *p >= 0.0)) {
            return Err(StoreError::Value {
                field: format!("priorities[{i}]"),
                what: format!("{} is not a finite value ≥ 0", priorities[i]),
            });
        }
        let (mut updated, mut missing) = (0u32, 0u32);
        let live = self.keys();
        for (&k, &p) in keys.iter().zip(priorities) {
            if !live.contains(&k) {
                missing += 1;
                continue;
            }
            updated += 1;
            let slot = self.slot(k);
            let p = f64::from(p).max(1e-6);
            self.max_priority = self.max_priority.max(p);
            let exponent = self.exponent;
            if let Some(tree) = &mut self.tree {
                tree.set(slot, p.powf(exponent));
            }
        }
        Ok((updated, missing))
    }

    /// Sets the embedding size of an empty store (a no-op when it has that size already).
    pub fn set_dim(&mut self, dim: usize) -> Result<(), StoreError> {
        if dim == self.dim {
            return Ok(());
        }
        if !self.is_empty() {
            return Err(StoreError::Value {
                field: "embedding_dim".into(),
                what: format!("the table holds {} items of {} values", self.len(), self.dim),
            });
        }
        // Items of the old size are gone; the arrays restart for the new one.
        self.states.clear();
        self.action.clear();
        self.reward.clear();
        self.done.clear();
        self.origin = self.counters.inserts;
        self.front = self.counters.inserts;
        self.dim = dim;
        Ok(())
    }

    /// Removes every item (keys keep increasing); returns how many were removed.
    pub fn clear(&mut self) -> u64 {
        let n = self.len() as u64;
        self.front = self.counters.inserts;
        self.counters.evictions += n;
        if let Some(t) = &mut self.tree {
            t.clear();
        }
        self.max_priority = 1.0;
        n
    }

    /// Prepares an empty store for restoring a snapshot: the next insert gets key `first`,
    /// and the counters continue from `counters` (their `inserts` is the key after the last
    /// restored item). Does nothing on a store that holds items.
    pub fn restore_keys(&mut self, first: u64, counters: StoreCounters) {
        if self.is_empty() && self.action.is_empty() {
            self.front = first;
            self.origin = first;
            self.counters = StoreCounters { inserts: first, ..counters };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(dim: usize, v: f32, action: u32) -> Transition {
        let b: Vec<u8> = (0..dim).flat_map(|_| v.to_le_bytes()).collect();
        Transition {
            embedding: b.clone().into(),
            action,
            reward: v,
            next_embedding: b.into(),
            done: false,
            priority: 0.0,
        }
    }

    #[test]
    fn fifo_eviction_keeps_the_newest_items() {
        let mut s = TransitionStore::new(3, 0, SamplerKind::Uniform, 0.6, 1).unwrap();
        for i in 0..5 {
            s.insert(&[t(4, i as f32, 1)]).unwrap();
        }
        assert_eq!(s.len(), 3);
        assert_eq!(s.keys(), 2..5);
        assert_eq!(s.counters().evictions, 2);
        assert!(s.get(1).is_none());
        assert_eq!(s.get(4).unwrap().3, 4.0);
        let d = s.sample(300).unwrap();
        assert!(d.keys.iter().all(|k| (2..5).contains(k)));
        for (k, tr) in d.keys.iter().zip(&d.transitions) {
            assert_eq!(tr.reward, *k as f32, "item of key {k} came back wrong");
        }
    }

    #[test]
    fn a_bad_item_rejects_the_whole_batch() {
        let mut s = TransitionStore::new(10, 4, SamplerKind::Uniform, 0.6, 1).unwrap();
        let mut bad = t(4, 1.0, 1);
        bad.next_embedding.truncate(15);
        let e = s.insert(&[t(4, 0.0, 0), bad]).unwrap_err();
        assert!(e.to_string().contains("transitions[1].next_embedding: 15 bytes"), "{e}");
        assert_eq!(s.len(), 0);
        let e = s.insert(&[t(4, 0.0, 25)]).unwrap_err();
        assert!(e.to_string().contains("transitions[0].action: action 25"), "{e}");
        let e = s.insert(&[t(4, f32::NAN, 2)]).unwrap_err();
        assert!(e.to_string().contains("transitions[0].embedding: value 0 is NaN"), "{e}");
        // Finite but poisonous: 3e38 squared is infinite in any loss.
        let mut huge = t(4, 0.0, 1);
        huge.reward = 3e38;
        let e = s.insert(&[huge]).unwrap_err();
        assert!(
            e.to_string().contains("transitions[0].reward: 3e38 is outside the bound ±1e6"),
            "{e}"
        );
        let e = s.insert(&[t(4, 2e6, 1)]).unwrap_err();
        assert!(e.to_string().contains("value 0 is 2e6, outside the bound ±1e6"), "{e}");
        let mut s = s.with_value_bound(1e7).unwrap();
        s.insert(&[t(4, 2e6, 1)]).unwrap();
        assert!(
            TransitionStore::new(1, 4, SamplerKind::Uniform, 0.6, 1)
                .unwrap()
                .with_value_bound(f32::NAN)
                .is_err()
        );
    }

    #[test]
    fn prioritized_sampling_follows_priorities() {
        let mut s = TransitionStore::new(8, 2, SamplerKind::Prioritized, 1.0, 7).unwrap();
        for i in 0..4 {
            s.insert(&[t(2, i as f32, 0)]).unwrap();
        }
        // Priorities 1, 1, 1, 7: key 3 should be drawn 70 % of the time.
        s.update_priorities(&[0, 1, 2, 3], &[1.0, 1.0, 1.0, 7.0]).unwrap();
        let d = s.sample(20_000).unwrap();
        let share = d.keys.iter().filter(|&&k| k == 3).count() as f64 / 20_000.0;
        assert!((share - 0.7).abs() < 0.02, "share {share}");
        let p3 = d.keys.iter().zip(&d.probabilities).find(|(k, _)| **k == 3).unwrap().1;
        assert!((p3 - 0.7).abs() < 1e-9);
        // Evicted keys are reported missing.
        let (u, m) = s.update_priorities(&[3, 99], &[1.0, 1.0]).unwrap();
        assert_eq!((u, m), (1, 1));
        assert!(s.update_priorities(&[3], &[-1.0]).is_err());
    }

    #[test]
    fn prioritized_sampling_survives_the_ring_wrapping() {
        let mut s = TransitionStore::new(5, 1, SamplerKind::Prioritized, 0.6, 3).unwrap();
        for i in 0..13 {
            s.insert(&[t(1, i as f32, 0)]).unwrap();
        }
        let d = s.sample(1000).unwrap();
        for (k, tr) in d.keys.iter().zip(&d.transitions) {
            assert!((8..13).contains(k), "key {k} is not live");
            assert_eq!(tr.reward, *k as f32);
        }
    }

    #[test]
    fn every_drawn_item_carries_its_own_fields() {
        // 37 values: rows that do not fill whole cache lines; 50 slots filled twice over, so
        // the ring has wrapped and slot and key differ.
        let dim = 37;
        let item = |k: u64| {
            let v = |off: f32| -> Vec<f32> {
                (0..dim).map(|j| k as f32 * 100.0 + off + j as f32 * 1e-2).collect()
            };
            (v(0.0), v(50.0), (k % 20) as u8, k % 3 == 0)
        };
        for sampler in [SamplerKind::Uniform, SamplerKind::Prioritized] {
            let mut stores: Vec<TransitionStore> =
                (0..2).map(|_| TransitionStore::new(50, dim, sampler, 0.6, 11).unwrap()).collect();
            for s in &mut stores {
                for k in 0..120u64 {
                    let (a, b, action, done) = item(k);
                    s.push_values(&a, &b, action, k as f32, done, 1.0 + (k % 7) as f64);
                }
            }
            let d = stores[0].sample(500).unwrap();
            assert_eq!(d.keys, stores[1].sample(500).unwrap().keys, "{sampler:?}: same seed");
            let floats = |b: &[u8]| -> Vec<f32> {
                b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
            };
            for (k, tr) in d.keys.iter().zip(&d.transitions) {
                assert!((70..120).contains(k), "{sampler:?}: key {k} is not live");
                let (a, b, action, done) = item(*k);
                assert_eq!(floats(&tr.embedding), a, "{sampler:?}: embedding of key {k}");
                assert_eq!(floats(&tr.next_embedding), b, "{sampler:?}: next of key {k}");
                assert_eq!((tr.action, tr.done, tr.reward), (u32::from(action), done, *k as f32));
            }
        }
    }

    #[test]
    fn descents_taken_together_find_what_each_finds_alone() {
        let mut tree = SumTree::new(1000);
        for i in 0..1000 {
            tree.set(i, ((i * 37) % 11) as f64 * 0.25);
        }
        let us: Vec<f64> = (0..777).map(|i| tree.total() * i as f64 / 777.0).collect();
        let alone: Vec<usize> = us.iter().map(|&u| tree.find(u)).collect();
        assert_eq!(tree.find_many(&us), alone);
        assert!(alone.iter().all(|&i| tree.get(i) > 0.0), "a zero leaf was found");
    }

    #[test]
    fn clear_empties_and_keys_continue() {
        let mut s = TransitionStore::new(4, 1, SamplerKind::Prioritized, 0.6, 3).unwrap();
        s.insert(&[t(1, 0.0, 0), t(1, 1.0, 0)]).unwrap();
        assert_eq!(s.clear(), 2);
        assert!(s.sample(1).is_err());
        assert_eq!(s.insert(&[t(1, 5.0, 0)]).unwrap(), 2);
        assert_eq!(s.sample(10).unwrap().keys, vec![2; 10]);
    }

    #[test]
    fn memory_per_item_is_the_packed_size() {
        let mut s = TransitionStore::new(200_000, 64, SamplerKind::Uniform, 0.6, 3).unwrap();
        let batch: Vec<Transition> = (0..1000).map(|i| t(64, i as f32, 1)).collect();
        for _ in 0..200 {
            s.insert(&batch).unwrap();
        }
        let per_item = s.bytes() as f64 / s.len() as f64;
        assert!(per_item < 8.0 * 64.0 + 6.0 + 1.0, "{per_item} bytes per item");
    }
}
