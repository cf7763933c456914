//! The samples-per-insert rate limiter (Reverb's `SampleToInsertRatio`).
//!
//! With `diff = inserts · spi − samples` counted since the last reset (items, not calls), and
//! `min_diff = min_size · spi − error_buffer`, `max_diff = min_size · spi + error_buffer`:
//!
//! - an insert may proceed while `diff ≤ max_diff` (the actors are not too far ahead);
//! - a sample may proceed once the table holds `min_size` items and while `diff ≥ min_diff`
//!   (the learner is not too far ahead).
//!
//! A call is admitted on the state *before* it, so a batch may overshoot the bound by its own
//! size; a batch larger than the buffer can therefore never wedge the table. Since
//! `max_diff > min_diff`, one side can always proceed once `min_size` items are in: the two
//! sides cannot both wait on each other. A side that waits longer than its timeout gets a
//! clear error naming the state (see [`Blocked`]). `samples_per_insert = 0` turns the ratio
//! off (only `min_size` holds samples back).

use serde::{Deserialize, Serialize};

/// Settings of the limiter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RateLimiterConfig {
    /// Target samples per inserted item (0: no ratio). Default 0.
    pub samples_per_insert: f64,
    /// Items the table must hold before the first sample. Default 1.
    pub min_size_to_sample: u64,
    /// Slack around the ratio, in samples. Default 1000.
    pub error_buffer: f64,
}

impl Default for RateLimiterConfig {
    fn default() -> Self {
        RateLimiterConfig { samples_per_insert: 0.0, min_size_to_sample: 1, error_buffer: 1000.0 }
    }
}

impl RateLimiterConfig {
    /// Checks ranges: `spi ≥ 0`, `error_buffer ≥ max(1, spi)` when a ratio is set.
    pub fn validate(&self) -> Result<(), String> {
        let spi = self.samples_per_insert;
        if !(spi.is_finite() && spi >= 0.0) {
            return Err(format!("samples_per_insert must be finite and ≥ 0, got {spi}"));
        }
        if spi > 0.0 && !(self.error_buffer.is_finite() && self.error_buffer >= spi.max(1.0)) {
            return Err(format!(
                "error_buffer must be at least max(1, samples_per_insert) = {}, got {}",
                spi.max(1.0),
                self.error_buffer
            ));
        }
        Ok(())
    }
}

/// Why a call waits.
#[derive(Debug, Clone, PartialEq)]
pub enum Blocked {
    /// Samples wait for the table to reach `min_size`.
    BelowMinSize {
        /// Live items.
        size: u64,
        /// Items needed.
        min_size: u64,
    },
    /// Samples wait for inserts: the learner is ahead.
    SamplesAhead {
        /// `inserts · spi − samples`.
        diff: f64,
        /// Lower bound.
        min_diff: f64,
    },
    /// Inserts wait for samples: the actors are ahead.
    InsertsAhead {
        /// `inserts · spi − samples`.
        diff: f64,
        /// Upper bound.
        max_diff: f64,
    },
}

impl std::fmt::Display for Blocked {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Blocked::BelowMinSize { size, min_size } => {
                write!(
                    f,
                    "table holds {size} items, sampling needs {min_size} (min_size_to_sample)"
                )
            }
            Blocked::SamplesAhead { diff, min_diff } => write!(
                f,
                "samples are ahead of inserts: inserts·spi − samples = {diff:.0} < {min_diff:.0}; waiting for actors"
            ),
            Blocked::InsertsAhead { diff, max_diff } => write!(
                f,
                "inserts are ahead of samples: inserts·spi − samples = {diff:.0} > {max_diff:.0}; waiting for the learner"
            ),
        }
    }
}

/// Counters and the decisions of the limiter.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RateLimiter {
    /// Settings.
    pub cfg: RateLimiterConfig,
    /// Items inserted since the last reset.
    pub inserts: u64,
    /// Items sampled since the last reset.
    pub samples: u64,
}

impl RateLimiter {
    /// A limiter with zero counts.
    pub fn new(cfg: RateLimiterConfig) -> RateLimiter {
        RateLimiter { cfg, inserts: 0, samples: 0 }
    }

    fn diff(&self) -> f64 {
        self.inserts as f64 * self.cfg.samples_per_insert - self.samples as f64
    }

    fn bounds(&self) -> (f64, f64) {
        let c = self.cfg.min_size_to_sample as f64 * self.cfg.samples_per_insert;
        (c - self.cfg.error_buffer, c + self.cfg.error_buffer)
    }

    /// `None` when an insert may proceed now.
    pub fn insert_blocked(&self) -> Option<Blocked> {
        if self.cfg.samples_per_insert <= 0.0 {
            return None;
        }
        let (_, max_diff) = self.bounds();
        let diff = self.diff();
        (diff > max_diff).then_some(Blocked::InsertsAhead { diff, max_diff })
    }

    /// `None` when a sample may proceed now from a table of `size` items.
    pub fn sample_blocked(&self, size: u64) -> Option<Blocked> {
        let min_size = self.cfg.min_size_to_sample.max(1);
        if size < min_size {
            return Some(Blocked::BelowMinSize { size, min_size });
        }
        if self.cfg.samples_per_insert <= 0.0 {
            return None;
        }
        let (min_diff, _) = self.bounds();
        let diff = self.diff();
        (diff < min_diff).then_some(Blocked::SamplesAhead { diff, min_diff })
    }

    /// Zeroes the counts (a new curriculum phase).
    pub fn reset(&mut self) {
        self.inserts = 0;
        self.samples = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ratio_blocks_whichever_side_runs_ahead() {
        let mut l = RateLimiter::new(RateLimiterConfig {
            samples_per_insert: 4.0,
            min_size_to_sample: 10,
            error_buffer: 20.0,
        });
        assert!(matches!(l.sample_blocked(5), Some(Blocked::BelowMinSize { .. })));
        // Inserts may run to diff = 10·4 + 20 = 60: 15 items, plus one batch of overshoot.
        l.inserts = 15;
        assert!(l.insert_blocked().is_none());
        l.inserts = 16;
        let b = l.insert_blocked().unwrap();
        assert!(b.to_string().contains("waiting for the learner"), "{b}");
        assert!(l.sample_blocked(16).is_none());
        // Samples may go until diff < 40 − 20 = 20.
        l.samples = 44;
        assert!(l.sample_blocked(16).is_none());
        l.samples = 45;
        assert!(matches!(l.sample_blocked(16), Some(Blocked::SamplesAhead { .. })));
        assert!(l.insert_blocked().is_none(), "one side can always go");
    }

    #[test]
    fn no_ratio_only_holds_back_samples_below_min_size() {
        let l = RateLimiter::new(RateLimiterConfig {
            samples_per_insert: 0.0,
            min_size_to_sample: 3,
            error_buffer: 1.0,
        });
        assert!(l.insert_blocked().is_none());
        assert!(l.sample_blocked(2).is_some());
        assert!(l.sample_blocked(3).is_none());
    }

    #[test]
    fn validation_asks_for_a_buffer_of_at_least_one_insert() {
        let bad =
            RateLimiterConfig { samples_per_insert: 8.0, min_size_to_sample: 1, error_buffer: 4.0 };
        assert!(bad.validate().unwrap_err().contains("error_buffer"));
        assert!(RateLimiterConfig::default().validate().is_ok());
    }
}
