//! The policy average: an exponential moving average of the online head's parameters
//! (Polyak averaging of the iterates), the weights a [`Ddqn`](super::Ddqn) with
//! [`DdqnConfig::policy_average`](super::DdqnConfig::policy_average) > 0 evaluates, writes into
//! its checkpoints and answers queries with. The actors keep acting on the online head.
//!
//! Two checkpoints of the same run 1,000 updates apart can differ on a test window by as much
//! as two seeds do; the average over the last `1 / (1 − δ)` updates was meant to keep what
//! they agree on. Measured, it scored as the online head does (docs/design.md, "Averaging the
//! online heads"), so it is off by default.

use super::native::NAMES;
use super::{ENCODER_PREFIX, NamedTensor, Weights, tensor_values};
use crate::{Error, Result};
use tch::Tensor;

/// The averaged head, tensor by tensor in [`NAMES`] order.
#[derive(Debug, Clone)]
pub(super) struct PolicyAverage {
    decay: f64,
    values: [Vec<f32>; 6],
}

impl PolicyAverage {
    /// An average of decay `decay` that starts at `online`.
    pub(super) fn new(decay: f64, online: [&[f32]; 6]) -> PolicyAverage {
        PolicyAverage { decay, values: online.map(<[f32]>::to_vec) }
    }

    /// Starts the average again at `online` (after a load or an import of weights).
    pub(super) fn reset(&mut self, online: [&[f32]; 6]) {
        for (v, o) in self.values.iter_mut().zip(online) {
            v.clear();
            v.extend_from_slice(o);
        }
    }

    /// The decay after update number `t` (1-based): `min(δ, (1 + t) / (10 + t))`, so that the
    /// average of a young run is not held back by its random initial weights (the
    /// `num_updates` form of TensorFlow's `ExponentialMovingAverage`).
    pub(super) fn decay_at(&self, t: u64) -> f64 {
        let t = t as f64;
        self.decay.min((1.0 + t) / (10.0 + t))
    }

    /// Moves the average toward `online` after update number `t`: `a ← a + (1 − d)(θ − a)`.
    pub(super) fn step(&mut self, online: [&[f32]; 6], t: u64) {
        let w = (1.0 - self.decay_at(t)) as f32;
        for (avg, theta) in self.values.iter_mut().zip(online) {
            for (a, &x) in avg.iter_mut().zip(theta) {
                *a += w * (x - *a);
            }
        }
    }

    /// The averaged tensors, in [`NAMES`] order.
    pub(super) fn values(&self) -> [&[f32]; 6] {
        refs6(&self.values)
    }

    /// Replaces averaged tensor `which` ([`NAMES`] index); its length must stay.
    pub(super) fn set(&mut self, which: usize, values: &[f32]) -> Result<()> {
        let dst = &mut self.values[which];
        if dst.len() != values.len() {
            return Err(Error::invalid(
                "policy average",
                format!("`{}` has {} values, the head {}", NAMES[which], values.len(), dst.len()),
            ));
        }
        dst.copy_from_slice(values);
        Ok(())
    }
}

/// The policy average inside [`Ddqn`](super::Ddqn): started, moved after every update, read out.
impl super::Ddqn {
    /// The online head's tensors in [`NAMES`] order, read from the variables.
    pub(super) fn online_head_values(&self) -> Result<[Vec<f32>; 6]> {
        self.fresh();
        let vars = self.vs.variables();
        let mut out: [Vec<f32>; 6] = Default::default();
        for (k, name) in NAMES.iter().enumerate() {
            let t = vars.get(*name).ok_or_else(|| {
                Error::invalid("ddqn", format!("the online head has no `{name}`"))
            })?;
            out[k] = tensor_values(t);
        }
        Ok(out)
    }

    /// Starts the policy average again at the online head (after a load or an import).
    pub(super) fn reset_average(&mut self) -> Result<()> {
        if self.average.is_some() {
            let online = self.online_head_values()?;
            if let Some(a) = &mut self.average {
                a.reset(refs6(&online));
            }
        }
        Ok(())
    }

    /// Moves the policy average after an update (the native head's buffers are read in
    /// place; the libtorch head's tensors are copied out).
    pub(super) fn step_average(&mut self) -> Result<()> {
        let t = self.updates;
        match (&mut self.average, &self.native) {
            (None, _) => {}
            (Some(a), Some(n)) => a.step(n.online(), t),
            (Some(_), None) => {
                let online = self.online_head_values()?;
                if let Some(a) = &mut self.average {
                    a.step(refs6(&online), t);
                }
            }
        }
        Ok(())
    }

    /// The policy's weights at the current version: the encoder and the policy average of the
    /// online head ([`DdqnConfig::policy_average`](super::DdqnConfig::policy_average)), or [`weights`](Self::weights) without
    /// one. What evaluations, checkpoints and queries use.
    pub fn policy_weights(&self) -> Weights {
        let Some(avg) = &self.average else { return self.weights() };
        self.fresh();
        let mut w = Weights::of(&self.vs, &[ENCODER_PREFIX], self.updates);
        let vars = self.vs.variables();
        for (name, values) in NAMES.iter().zip(avg.values()) {
            let shape =
                vars.get(*name).map(Tensor::size).unwrap_or_else(|| vec![values.len() as i64]);
            w.tensors.push(NamedTensor { name: (*name).to_string(), shape, data: values.to_vec() });
        }
        w.tensors.sort_by(|a, b| a.name.cmp(&b.name));
        w
    }

    /// Whether the policy is an average of the online heads
    /// ([`DdqnConfig::policy_average`](super::DdqnConfig::policy_average)).
    pub fn averages_policy(&self) -> bool {
        self.average.is_some()
    }
}

/// Borrowed views of six owned tensors.
pub(super) fn refs6(v: &[Vec<f32>; 6]) -> [&[f32]; 6] {
    [0, 1, 2, 3, 4, 5].map(|k| v[k].as_slice())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head(x: f32) -> [Vec<f32>; 6] {
        [vec![x; 3], vec![x; 1], vec![x; 2], vec![x; 1], vec![x; 2], vec![x; 1]]
    }

    /// A constant online head leaves the average where it is; a step toward another head
    /// moves every value by (1 − d) of the difference, with d the warm-up-limited decay.
    #[test]
    fn the_average_moves_by_one_minus_the_decay_of_the_difference() {
        let (zero, one) = (head(0.0), head(1.0));
        let mut avg = PolicyAverage::new(0.99, refs6(&zero));
        avg.step(refs6(&zero), 1);
        assert!(avg.values().iter().all(|v| v.iter().all(|&x| x == 0.0)));
        // Update 1: d = min(0.99, 2 / 11).
        avg.step(refs6(&one), 1);
        let w = 1.0 - 2.0 / 11.0;
        assert!(avg.values().iter().all(|v| v.iter().all(|&x| (x - w as f32).abs() < 1e-6)));
        // Late in a run the decay is δ itself.
        assert_eq!(avg.decay_at(1_000_000), 0.99);
        assert!(avg.decay_at(100) < 0.99);
    }

    /// After many steps toward a fixed head the average is that head; after a reset it is the
    /// new head at once.
    #[test]
    fn the_average_converges_to_a_fixed_head_and_resets_to_a_new_one() {
        let (zero, two, five) = (head(0.0), head(2.0), head(5.0));
        let mut avg = PolicyAverage::new(0.9, refs6(&zero));
        for t in 1..=400 {
            avg.step(refs6(&two), t);
        }
        assert!(avg.values().iter().all(|v| v.iter().all(|&x| (x - 2.0).abs() < 1e-4)));
        avg.reset(refs6(&five));
        assert!(avg.values().iter().all(|v| v.iter().all(|&x| x == 5.0)));
        assert!(avg.set(0, &[1.0]).is_err(), "a tensor of another length is refused");
        avg.set(0, &[1.0, 2.0, 3.0]).unwrap();
        assert_eq!(avg.values()[0], &[1.0, 2.0, 3.0]);
    }
}
