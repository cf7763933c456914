//! The in-process trainer's replay buffer: bounded capacity, FIFO eviction, uniform sampling
//! (the distributed service uses the replay server instead).
//!
//! Items get increasing keys (`0, 1, 2, …` in insertion order) and live in a ring; when the
//! table is full, an insert evicts the oldest item. Sampling draws a batch uniformly *with
//! replacement* from the live items with the table's own seeded generator, so a run is
//! reproducible given the seed and the sequence of calls. The table is a plain value: share it
//! between threads behind a `Mutex` (every mutating call takes `&mut self`).
//!
//! The table is generic over what it stores; [`Item`] is the DDQN's transition with the state
//! carried as the frozen encoder's embedding (`pmp_proto::v1::Transition` is its wire form, [`crate::wire`] converts).
//! Prioritized sampling and the samples-per-insert rate limiter are not here yet.

use std::collections::VecDeque;

/// One transition `(s, a, r, s′, done)` with states as encoder embeddings.
#[derive(Debug, Clone, PartialEq)]
pub struct Item {
    /// Embedding of `s_t`.
    pub embedding: Box<[f32]>,
    /// Joint action index in `0..20` (`lateral * 4 + longitudinal`).
    pub action: u8,
    /// Reward `r_t`.
    pub reward: f32,
    /// Embedding of `s_{t+1}` (unused by the target when `done`; may then be anything of the
    /// same length).
    pub next_embedding: Box<[f32]>,
    /// True when the episode ended with this step (no bootstrap from `s_{t+1}`).
    pub done: bool,
}

/// Errors of the table.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TableError {
    /// A table needs room for at least one item.
    #[error("replay table capacity must be at least 1")]
    ZeroCapacity,
    /// Sampling from a table without items.
    #[error("cannot sample {requested} items from an empty replay table")]
    Empty {
        /// Batch size asked for.
        requested: usize,
    },
}

/// Counters of a table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TableStats {
    /// Live items.
    pub size: usize,
    /// Maximum number of live items.
    pub capacity: usize,
    /// Items inserted since creation (also the next key).
    pub inserts: u64,
    /// Items handed out by sampling since creation (a batch of `n` counts `n`).
    pub samples: u64,
    /// Items evicted (FIFO) or removed by [`ReplayTable::clear`].
    pub evictions: u64,
}

/// A uniformly sampled batch: the keys of the chosen items and the items themselves, in the
/// order drawn (with replacement, so a key may repeat).
#[derive(Debug)]
pub struct Sample<'a, T> {
    /// Keys of the sampled items.
    pub keys: Vec<u64>,
    /// The sampled items, `items[i]` has key `keys[i]`.
    pub items: Vec<&'a T>,
    /// Probability of drawing each item in one draw: `1 / size` under uniform sampling.
    pub probability: f64,
}

/// A bounded FIFO replay table of `T` items (by default [`Item`]).
#[derive(Debug, Clone)]
pub struct ReplayTable<T = Item> {
    items: VecDeque<T>,
    capacity: usize,
    /// Key of `items[0]`.
    front_key: u64,
    inserts: u64,
    samples: u64,
    evictions: u64,
    rng: SplitMix64,
}

impl<T> ReplayTable<T> {
    /// An empty table holding at most `capacity` items, sampling with a generator seeded by
    /// `seed`.
    pub fn new(capacity: usize, seed: u64) -> Result<Self, TableError> {
        if capacity == 0 {
            return Err(TableError::ZeroCapacity);
        }
        Ok(ReplayTable {
            // Reserve lazily beyond a modest start: a large capacity need not be touched up front.
            items: VecDeque::with_capacity(capacity.min(1 << 16)),
            capacity,
            front_key: 0,
            inserts: 0,
            samples: 0,
            evictions: 0,
            rng: SplitMix64::new(seed),
        })
    }

    /// Inserts `item`, evicting the oldest item when full; returns the new item's key.
    pub fn insert(&mut self, item: T) -> u64 {
        if self.items.len() == self.capacity {
            self.items.pop_front();
            self.front_key += 1;
            self.evictions += 1;
        }
        self.items.push_back(item);
        let key = self.inserts;
        self.inserts += 1;
        key
    }

    /// Inserts every item of `items` in order; returns the key of the first one (the others
    /// follow consecutively), or `None` when `items` is empty.
    pub fn extend(&mut self, items: impl IntoIterator<Item = T>) -> Option<u64> {
        let first = self.inserts;
        for item in items {
            self.insert(item);
        }
        (self.inserts > first).then_some(first)
    }

    /// Number of live items.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether the table holds no items.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Maximum number of live items.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Key range of the live items, `oldest..next` (empty when the table is).
    pub fn keys(&self) -> std::ops::Range<u64> {
        self.front_key..self.inserts
    }

    /// The live item of `key`, if it has not been evicted.
    pub fn get(&self, key: u64) -> Option<&T> {
        let i = usize::try_from(key.checked_sub(self.front_key)?).ok()?;
        self.items.get(i)
    }

    /// Live items, oldest first, with their keys.
    pub fn iter(&self) -> impl Iterator<Item = (u64, &T)> {
        self.items.iter().enumerate().map(move |(i, t)| (self.front_key + i as u64, t))
    }

    /// Removes every item (keys keep increasing; the removed items count as evictions).
    pub fn clear(&mut self) {
        self.evictions += self.items.len() as u64;
        self.front_key = self.inserts;
        self.items.clear();
    }

    /// Draws `n` items uniformly with replacement from the live items.
    pub fn sample(&mut self, n: usize) -> Result<Sample<'_, T>, TableError> {
        let size = self.items.len();
        if size == 0 {
            return Err(TableError::Empty { requested: n });
        }
        let mut keys = Vec::with_capacity(n);
        let mut items = Vec::with_capacity(n);
        for _ in 0..n {
            let i = self.rng.below(size as u64) as usize;
            keys.push(self.front_key + i as u64);
            items.push(&self.items[i]);
        }
        self.samples += n as u64;
        Ok(Sample { keys, items, probability: 1.0 / size as f64 })
    }

    /// Like [`ReplayTable::sample`], but hands each drawn item to `visit(key, item)` instead of
    /// collecting references (no allocation per call).
    pub fn sample_with(
        &mut self,
        n: usize,
        mut visit: impl FnMut(u64, &T),
    ) -> Result<(), TableError> {
        let size = self.items.len();
        if size == 0 {
            return Err(TableError::Empty { requested: n });
        }
        for _ in 0..n {
            let i = self.rng.below(size as u64) as usize;
            visit(self.front_key + i as u64, &self.items[i]);
        }
        self.samples += n as u64;
        Ok(())
    }

    /// The table's counters.
    pub fn stats(&self) -> TableStats {
        TableStats {
            size: self.items.len(),
            capacity: self.capacity,
            inserts: self.inserts,
            samples: self.samples,
            evictions: self.evictions,
        }
    }
}

/// SplitMix64 (Steele, Lea and Flood 2014): a small, fast, well-mixed 64-bit generator, plenty
/// for picking replay indices.
#[derive(Debug, Clone)]
struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n > 0`) without modulo bias (Lemire's multiply-and-reject).
    fn below(&mut self, n: u64) -> u64 {
        debug_assert!(n > 0);
        let threshold = n.wrapping_neg() % n;
        loop {
            let m = u128::from(self.next_u64()) * u128::from(n);
            if (m as u64) >= threshold {
                return (m >> 64) as u64;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn item(i: u32) -> Item {
        Item {
            embedding: vec![i as f32; 4].into_boxed_slice(),
            action: (i % 20) as u8,
            reward: i as f32,
            next_embedding: vec![i as f32 + 1.0; 4].into_boxed_slice(),
            done: i.is_multiple_of(7),
        }
    }

    #[test]
    fn zero_capacity_is_an_error() {
        assert_eq!(ReplayTable::<Item>::new(0, 1).unwrap_err(), TableError::ZeroCapacity);
    }

    #[test]
    fn evicts_the_oldest_items_first() {
        let mut t = ReplayTable::new(3, 1).unwrap();
        for i in 0..5u32 {
            assert_eq!(t.insert(item(i)), u64::from(i));
        }
        assert_eq!(t.len(), 3);
        assert_eq!(t.keys(), 2..5);
        assert!(t.get(0).is_none() && t.get(1).is_none() && t.get(5).is_none());
        let live: Vec<(u64, f32)> = t.iter().map(|(k, it)| (k, it.reward)).collect();
        assert_eq!(live, vec![(2, 2.0), (3, 3.0), (4, 4.0)]);
        assert_eq!(t.get(3).map(|it| it.action), Some(3));
        // One more insert evicts key 2, exactly the oldest.
        t.insert(item(5));
        assert_eq!(t.keys(), 3..6);
        assert_eq!(t.iter().next().map(|(k, _)| k), Some(3));
        assert_eq!(t.extend((6..8).map(item)), Some(6));
        assert_eq!(t.extend(std::iter::empty()), None);
        assert_eq!(t.keys(), 5..8);
    }

    #[test]
    fn samples_only_live_items_and_covers_them_uniformly() {
        let mut t = ReplayTable::new(10, 7).unwrap();
        for i in 0..25u32 {
            t.insert(item(i));
        }
        let mut counts = [0u32; 10];
        for _ in 0..200 {
            let s = t.sample(50).unwrap();
            assert_eq!(s.keys.len(), 50);
            assert!((s.probability - 0.1).abs() < 1e-12);
            for (k, it) in s.keys.iter().zip(&s.items) {
                assert!((15..25).contains(k), "key {k} is not live");
                assert_eq!(it.reward, *k as f32, "item and key disagree");
                counts[(*k - 15) as usize] += 1;
            }
        }
        // 10 000 draws over 10 items: each expects 1000 (sd ≈ 30); ±150 is 5 sd.
        for (i, c) in counts.iter().enumerate() {
            assert!((850..=1150).contains(c), "item {i} drawn {c} times: {counts:?}");
        }
        let mut seen = Vec::new();
        t.sample_with(5, |k, it| seen.push((k, it.reward))).unwrap();
        assert!(seen.iter().all(|&(k, r)| (15..25).contains(&k) && r == k as f32));
    }

    #[test]
    fn sampling_is_reproducible_from_the_seed() {
        let draw = |seed| {
            let mut t = ReplayTable::new(100, seed).unwrap();
            t.extend((0..100).map(item));
            t.sample(32).unwrap().keys
        };
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
    }

    #[test]
    fn empty_table_cannot_be_sampled_and_stats_count() {
        let mut t = ReplayTable::new(4, 1).unwrap();
        assert_eq!(t.sample(8).unwrap_err(), TableError::Empty { requested: 8 });
        t.extend((0..6).map(item));
        t.sample(8).unwrap();
        t.sample_with(2, |_, _| {}).unwrap();
        assert_eq!(
            t.stats(),
            TableStats { size: 4, capacity: 4, inserts: 6, samples: 10, evictions: 2 }
        );
        t.clear();
        assert!(t.is_empty());
        assert_eq!(t.keys(), 6..6);
        assert!(t.sample(1).is_err());
        assert_eq!(t.insert(item(9)), 6, "keys keep increasing after a clear");
        assert_eq!(t.get(6).map(|it| it.reward), Some(9.0));
        let s = t.stats();
        assert_eq!((s.size, s.inserts, s.evictions), (1, 7, 6));
    }
}
