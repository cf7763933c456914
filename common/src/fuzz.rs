//! A deterministic mutation fuzzer for the readers of untrusted bytes: the NGSIM parsers, the
//! compact grid decoder, the replay's snapshot and log readers, the checkpoint manifest loader.
//!
//! Each harness (the `fuzz_*` tests of the crates) starts from valid inputs, applies a few
//! random mutations per case (bit flips, bytes set to boundary values, inserted and deleted
//! ranges, duplicated ranges, truncation, number-shaped splices such as `NaN`, `1e308` or
//! `-0`), and calls the reader under [`run`], which fails the test on a panic and writes the
//! input that caused it to a file for replay. A reader may refuse an input (that is what most
//! mutations get); it must never panic, hang or accept garbage silently, which the harnesses
//! check case by case where they can (e.g. an accepted compact grid decodes to values in
//! [0, 1]).
//!
//! With `PMP_FUZZ_SEEDS_OUT=DIR`, each harness also writes its corpus (the valid inputs it
//! starts from) to `DIR/NAME/seed-I`: the seed corpora of the coverage-guided targets in
//! `fuzz/` (`make fuzz`, libFuzzer through cargo-fuzz).
//!
//! Runs are reproducible from their seed. `make test` runs every harness briefly (their default
//! iteration counts); `PMP_FUZZ_ITERS=N` sets the count of every harness for a long run, and
//! the stats each prints (cases tried, accepted, refused, distinct refusals) are what the long
//! runs report.

use std::collections::BTreeSet;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Byte values at the edges of what readers expect.
const INTERESTING_BYTES: [u8; 14] =
    [0, 1, 0x7f, 0x80, 0xff, b',', b'\n', b'\r', b'-', b'.', b'e', b'0', b'9', b' '];

/// Number-shaped text that parsers of numbers must survive.
const INTERESTING_TEXT: [&str; 12] = [
    "NaN",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e-320",
    "-0",
    "99999999999999999999999",
    "-2147483649",
    "4294967296",
    "0x1F",
    "",
];

/// `PMP_FUZZ_SEEDS_OUT`: the corpus of harness `name` as files `DIR/NAME/seed-I`.
fn write_seeds(name: &str, corpus: &[Vec<u8>]) {
    let Some(dir) = std::env::var_os("PMP_FUZZ_SEEDS_OUT") else { return };
    let dir = PathBuf::from(dir).join(name);
    let written = std::fs::create_dir_all(&dir).and_then(|()| {
        corpus
            .iter()
            .enumerate()
            .try_for_each(|(i, c)| std::fs::write(dir.join(format!("seed-{i}")), c))
    });
    if let Err(e) = written {
        panic!("fuzz harness {name}: cannot write its seeds to {}: {e}", dir.display());
    }
}

/// Mutations of valid inputs, from a seed.
#[derive(Debug)]
pub struct Mutator {
    rng: StdRng,
}

impl Mutator {
    /// A mutator whose cases follow from `seed`.
    pub fn new(seed: u64) -> Mutator {
        Mutator { rng: StdRng::seed_from_u64(seed) }
    }

    /// A random number in `0..n` (`n` ≥ 1), for harnesses that pick among their own choices.
    pub fn below(&mut self, n: usize) -> usize {
        self.rng.random_range(0..n.max(1))
    }

    /// Writes into `out` a copy of `input` with 1 to 4 random mutations.
    pub fn mutate(&mut self, input: &[u8], out: &mut Vec<u8>) {
        out.clear();
        out.extend_from_slice(input);
        let n = self.rng.random_range(1..=4);
        for _ in 0..n {
            self.one(out);
        }
    }

    fn pos(&mut self, len: usize) -> usize {
        if len == 0 { 0 } else { self.rng.random_range(0..len) }
    }

    fn one(&mut self, b: &mut Vec<u8>) {
        let len = b.len();
        match self.rng.random_range(0..8) {
            0 if len > 0 => {
                let i = self.pos(len);
                b[i] ^= 1 << self.rng.random_range(0..8);
            }
            1 if len > 0 => {
                let i = self.pos(len);
                b[i] = INTERESTING_BYTES[self.rng.random_range(0..INTERESTING_BYTES.len())];
            }
            2 => {
                let i = self.pos(len + 1);
                let k = self.rng.random_range(1..=8);
                let bytes: Vec<u8> = (0..k).map(|_| self.rng.random()).collect();
                b.splice(i..i, bytes);
            }
            3 if len > 0 => {
                let i = self.pos(len);
                let k = self.rng.random_range(1..=(len - i).min(64));
                b.drain(i..i + k);
            }
            4 if len > 0 => {
                let i = self.pos(len);
                let k = self.rng.random_range(1..=(len - i).min(64));
                let piece = b[i..i + k].to_vec();
                let j = self.pos(len + 1);
                b.splice(j..j, piece);
            }
            5 if len > 0 => {
                let keep = self.pos(len);
                b.truncate(keep);
            }
            6 => {
                // Replace a run of digits (or any byte) with number-shaped text.
                let i = self.pos(len + 1);
                let mut j = i;
                while j < len && (b[j].is_ascii_digit() || b[j] == b'.' || b[j] == b'-') {
                    j += 1;
                }
                let t = INTERESTING_TEXT[self.rng.random_range(0..INTERESTING_TEXT.len())];
                b.splice(i..j, t.bytes());
            }
            _ if len > 0 => {
                // Overwrite 2, 4 or 8 bytes with a boundary integer (binary formats' lengths).
                let w = [2usize, 4, 8][self.rng.random_range(0..3)].min(len);
                let i = self.pos(len - w + 1);
                let v: u64 = [0, 1, u64::MAX, u64::MAX / 2, u32::MAX as u64, 1 << 31, 255]
                    [self.rng.random_range(0..7)];
                b[i..i + w].copy_from_slice(&v.to_le_bytes()[..w]);
            }
            _ => b.push(self.rng.random()),
        }
    }
}

/// Iterations of a harness: `PMP_FUZZ_ITERS` when set, else `default`.
pub fn iterations(default: usize) -> usize {
    std::env::var("PMP_FUZZ_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// What a harness saw.
#[derive(Debug, Default, Clone)]
pub struct Stats {
    /// Cases run.
    pub cases: usize,
    /// Cases the reader accepted.
    pub accepted: usize,
    /// Cases it refused with an error.
    pub refused: usize,
    /// Distinct refusal messages (their first 80 characters, numbers blanked), at most 1000.
    pub refusals: BTreeSet<String>,
}

impl std::fmt::Display for Stats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} cases: {} accepted, {} refused ({} distinct refusals)",
            self.cases,
            self.accepted,
            self.refused,
            self.refusals.len()
        )
    }
}

/// Whether a case was accepted, or refused with a message.
pub type Outcome = std::result::Result<(), String>;

/// Runs `reader` over `iters` mutations of the `corpus` inputs (and each input once as is,
/// which must be accepted), seeded by `seed`. A panic in the reader fails with the case's
/// number and the path of a file holding its input. Prints and returns the stats.
pub fn run(
    name: &str,
    corpus: &[Vec<u8>],
    iters: usize,
    seed: u64,
    mut reader: impl FnMut(&[u8]) -> Outcome,
) -> Stats {
    assert!(!corpus.is_empty(), "fuzz harness {name}: empty corpus");
    write_seeds(name, corpus);
    let mut stats = Stats::default();
    for (i, input) in corpus.iter().enumerate() {
        if let Err(e) = reader(input) {
            panic!("fuzz harness {name}: corpus input {i} is refused: {e}");
        }
    }
    let mut m = Mutator::new(seed);
    let mut case = Vec::new();
    for k in 0..iters {
        let base = &corpus[m.below(corpus.len())];
        m.mutate(base, &mut case);
        let got = catch_unwind(AssertUnwindSafe(|| reader(&case)));
        stats.cases += 1;
        match got {
            Ok(Ok(())) => stats.accepted += 1,
            Ok(Err(e)) => {
                stats.refused += 1;
                if stats.refusals.len() < 1000 {
                    let key: String = e
                        .chars()
                        .map(|c| if c.is_ascii_digit() { '#' } else { c })
                        .take(80)
                        .collect();
                    stats.refusals.insert(key);
                }
            }
            Err(p) => {
                let path = failure_path(name, seed, k);
                let _ = std::fs::write(&path, &case);
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                panic!(
                    "fuzz harness {name}: case {k} (seed {seed}) panicked: {msg}; input in {}",
                    path.display()
                );
            }
        }
    }
    println!("fuzz {name}: {stats}");
    stats
}

fn failure_path(name: &str, seed: u64, case: usize) -> PathBuf {
    let safe: String =
        name.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).collect();
    std::env::temp_dir().join(format!("pmp-fuzz-{safe}-seed{seed}-case{case}.bin"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_are_reproducible_and_change_the_input() {
        let input = b"1,2,3.5,-4\n5,6,7,8\n".to_vec();
        let (mut a, mut b) = (Mutator::new(3), Mutator::new(3));
        let (mut x, mut y) = (Vec::new(), Vec::new());
        let mut changed = 0;
        for _ in 0..200 {
            a.mutate(&input, &mut x);
            b.mutate(&input, &mut y);
            assert_eq!(x, y);
            changed += usize::from(x != input);
        }
        assert!(changed > 150, "{changed} of 200 cases changed the input");
        // Every kind of mutation survives empty and one-byte inputs.
        for seed in 0..50 {
            let mut m = Mutator::new(seed);
            m.mutate(b"", &mut x);
            m.mutate(b"x", &mut x);
        }
    }

    #[test]
    fn a_panicking_reader_fails_with_the_input_saved() {
        let r = catch_unwind(|| {
            run("self-test", &[b"ok".to_vec()], 100, 1, |b| {
                if b.len() > 2 {
                    panic!("too long");
                }
                Ok(())
            })
        });
        let e = r.expect_err("the harness must fail");
        let msg = e.downcast_ref::<String>().cloned().unwrap_or_default();
        assert!(msg.contains("panicked: too long") && msg.contains("input in"), "{msg}");
        let stats = run("self-test-ok", &[b"ok".to_vec()], 50, 1, |b| {
            if b == b"ok" { Ok(()) } else { Err(format!("{} bytes", b.len())) }
        });
        assert_eq!(stats.cases, 50);
        assert_eq!(stats.accepted + stats.refused, 50);
        assert!(stats.refused > 30);
    }
}
