//! Schedules of training hyper-parameters that configurations and command lines share (the
//! command-line crate parses them without linking the networks' crates).

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// A linear fall of the learning rate: the configured rate `lr` (pmp-model's `DdqnConfig::lr`)
/// until `start` updates, then linearly down to `lr · factor` at `end` updates, and that from
/// then on. Written `START:END:FACTOR` on command lines (`80000:120000:0.1`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LrDecay {
    /// Updates made when the fall starts.
    pub start: u64,
    /// Updates made when it ends; more than `start`.
    pub end: u64,
    /// The final rate's fraction of `lr`, in (0, 1].
    pub factor: f64,
}

impl LrDecay {
    /// The rate after `updates` updates of a run whose configured rate is `lr`.
    pub fn rate(&self, lr: f64, updates: u64) -> f64 {
        let done =
            (updates.saturating_sub(self.start) as f64 / (self.end - self.start) as f64).min(1.0);
        lr * (1.0 - (1.0 - self.factor) * done)
    }

    /// Checks that the fall ends after it starts and that its factor lies in (0, 1].
    pub fn validate(&self) -> Result<()> {
        if self.end <= self.start {
            return Err(Error::invalid(
                "ddqn.lr_decay",
                format!("must end after it starts, got {}..{} updates", self.start, self.end),
            ));
        }
        if !(self.factor > 0.0 && self.factor <= 1.0) {
            return Err(Error::invalid(
                "ddqn.lr_decay.factor",
                format!("must lie in (0, 1], got {}", self.factor),
            ));
        }
        Ok(())
    }
}

impl std::str::FromStr for LrDecay {
    type Err = Error;

    fn from_str(s: &str) -> Result<LrDecay> {
        let bad = |why: String| Error::invalid("lr decay", format!("`{s}`: {why}"));
        let parts: Vec<&str> = s.split(':').collect();
        let [start, end, factor] = parts[..] else {
            return Err(bad("expected START:END:FACTOR (e.g. 80000:120000:0.1)".into()));
        };
        let count = |what: &str, v: &str| {
            v.trim()
                .parse::<u64>()
                .map_err(|e| bad(format!("{what} `{v}` is not an update count: {e}")))
        };
        let d = LrDecay {
            start: count("START", start)?,
            end: count("END", end)?,
            factor: factor
                .trim()
                .parse()
                .map_err(|e| bad(format!("FACTOR `{factor}` is not a number: {e}")))?,
        };
        d.validate().map_err(|e| bad(e.to_string()))?;
        Ok(d)
    }
}

impl std::fmt::Display for LrDecay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}:{}", self.start, self.end, self.factor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_decay_parses_from_its_written_form_and_bad_ones_say_what_is_wrong() {
        let d: LrDecay = "80000:120000:0.1".parse().unwrap();
        assert_eq!(d, LrDecay { start: 80_000, end: 120_000, factor: 0.1 });
        assert_eq!(d.to_string(), "80000:120000:0.1");
        for (bad, why) in [
            ("1:1:0.5", "end after it starts"),
            ("2:1:0.5", "end after it starts"),
            ("0:10:0", "(0, 1]"),
            ("0:10:1.5", "(0, 1]"),
            ("0:10", "START:END:FACTOR"),
            ("a:10:0.5", "START `a`"),
            ("0:10:x", "FACTOR `x`"),
        ] {
            let e = bad.parse::<LrDecay>().expect_err(bad).to_string();
            assert!(e.contains(bad) && e.contains(why), "{bad}: {e}");
        }
    }
}
