//! Adam (Kingma & Ba 2015) over the Q head's parameters, with its state in the open: the
//! first and second moment estimates and the step count are saved in training checkpoints,
//! so a learner that restarts from one continues exactly where it was (libtorch's optimizer
//! behind `tch::nn::Optimizer` keeps its state out of reach).
//!
//! The update is PyTorch's `torch.optim.Adam` without weight decay or AMSGrad:
//! `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
//! `p ← p − (lr / (1−β₁ᵗ)) · m / (√v / √(1−β₂ᵗ) + ε)`, with β₁ 0.9, β₂ 0.999, ε 1e-8 (its
//! defaults). Gradient clipping by the global L2 norm is `torch.nn.utils.clip_grad_norm_`'s.

use tch::{Kind, Tensor};

use crate::{Error, Result};

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

/// The optimizer: one `(name, parameter, m, v)` per trained tensor, sorted by name.
#[derive(Debug)]
pub(crate) struct Adam {
    step: u64,
    params: Vec<(String, Tensor, Tensor, Tensor)>,
}

impl Adam {
    /// Adam over `params` (shallow clones of the variables); each step is given its rate.
    pub(crate) fn new(mut params: Vec<(String, Tensor)>) -> Adam {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let params = params
            .into_iter()
            .map(|(n, p)| {
                let m = p.zeros_like().set_requires_grad(false);
                let v = p.zeros_like().set_requires_grad(false);
                (n, p, m, v)
            })
            .collect();
        Adam { step: 0, params }
    }

    /// Clears the parameters' gradients.
    pub(crate) fn zero_grad(&mut self) {
        for (_, p, _, _) in &mut self.params {
            p.zero_grad();
        }
    }

    /// Scales the gradients so that their global L2 norm is at most `max`.
    pub(crate) fn clip_grad_norm(&mut self, max: f64) {
        tch::no_grad(|| {
            let norms: Vec<Tensor> = self
                .params
                .iter()
                .map(|(_, p, _, _)| p.grad())
                .filter(Tensor::defined)
                .map(|g| g.norm())
                .collect();
            if norms.is_empty() {
                return;
            }
            let total = Tensor::stack(&norms, 0).norm().double_value(&[]);
            let coef = max / (total + 1e-6);
            if coef < 1.0 {
                for (_, p, _, _) in &self.params {
                    let mut g = p.grad();
                    if g.defined() {
                        let _ = g.g_mul_scalar_(coef);
                    }
                }
            }
        });
    }

    /// One step of rate `lr` on the current gradients (parameters without a gradient are
    /// left alone).
    pub(crate) fn step(&mut self, lr: f64) {
        self.step += 1;
        let t = self.step as f64;
        let bc1 = 1.0 - BETA1.powf(t);
        let bc2 = 1.0 - BETA2.powf(t);
        tch::no_grad(|| {
            for (_, p, m, v) in &mut self.params {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(BETA1);
                let _ = m.g_add_(&(&g * (1.0 - BETA1)));
                let _ = v.g_mul_scalar_(BETA2);
                let _ = v.g_add_(&(&g * &g * (1.0 - BETA2)));
                let denom = v.sqrt() / bc2.sqrt() + EPS;
                let _ = p.g_sub_(&(&*m / denom * (lr / bc1)));
            }
        });
    }

    /// The state as named tensors (`adam.m.NAME`, `adam.v.NAME`) and the step count.
    pub(crate) fn state(&self) -> (Vec<(String, Tensor)>, u64) {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for (n, _, m, v) in &self.params {
            out.push((format!("adam.m.{n}"), m.detach().to_kind(Kind::Float).contiguous()));
            out.push((format!("adam.v.{n}"), v.detach().to_kind(Kind::Float).contiguous()));
        }
        (out, self.step)
    }

    /// Restores a [`state`](Self::state); every moment must be present with its shape.
    pub(crate) fn restore(
        &mut self,
        stored: &std::collections::HashMap<String, Tensor>,
        step: u64,
    ) -> Result<()> {
        for (n, p, m, v) in &mut self.params {
            for (key, dst) in [(format!("adam.m.{n}"), &mut *m), (format!("adam.v.{n}"), &mut *v)] {
                let src = stored.get(&key).ok_or_else(|| {
                    Error::invalid("training state", format!("`{key}` is missing"))
                })?;
                if src.size() != p.size() {
                    return Err(Error::invalid(
                        "training state",
                        format!("`{key}` has shape {:?}, the parameter {:?}", src.size(), p.size()),
                    ));
                }
                tch::no_grad(|| dst.copy_(&src.to_kind(dst.kind())));
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module, OptimizerConfig};

    /// The same steps as libtorch's Adam (torch.optim.Adam), with clipping.
    #[test]
    fn steps_match_libtorchs_adam() {
        // No global RNG: other tests draw from it concurrently.
        let vs_a = nn::VarStore::new(tch::Device::Cpu);
        let lin_a = nn::linear(vs_a.root() / "l", 4, 3, Default::default());
        let mut vs_b = nn::VarStore::new(tch::Device::Cpu);
        let lin_b = nn::linear(vs_b.root() / "l", 4, 3, Default::default());
        vs_b.copy(&vs_a).unwrap();
        let mut ours = Adam::new(vs_a.variables().into_iter().collect());
        let mut theirs = nn::Adam::default().build(&vs_b, 1e-2).unwrap();
        let init = lin_a.ws.copy();
        for k in 0..25 {
            let xs: Vec<f32> =
                (0..32).map(|i| ((i * 13 + k * 7) % 17) as f32 / 8.0 - 1.0).collect();
            let ys: Vec<f32> = (0..24).map(|i| ((i * 5 + k * 11) % 19) as f32 - 9.0).collect();
            let x = Tensor::from_slice(&xs).view([8, 4]);
            let y = Tensor::from_slice(&ys).view([8, 3]);
            ours.zero_grad();
            (lin_a.forward(&x) - &y).square().mean(Kind::Float).backward();
            ours.clip_grad_norm(1.0);
            ours.step(1e-2);
            theirs.zero_grad();
            (lin_b.forward(&x) - &y).square().mean(Kind::Float).backward();
            theirs.clip_grad_norm(1.0);
            theirs.step();
        }
        let (a, b) = (vs_a.variables(), vs_b.variables());
        let moved = (&a["l.weight"] - &init).abs().max().double_value(&[]);
        assert!(moved > 1e-2, "the weights moved by {moved}");
        for (n, t) in &a {
            let d = (t - &b[n]).abs().max().double_value(&[]);
            assert!(d < 1e-6, "{n}: differs by {d}");
        }
    }
}
