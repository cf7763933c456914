//! The network: its layers and parameters, their seeded initial values, and the rollout over
//! a history and the frames ahead.

use rand::Rng;
use rand::rngs::StdRng;
use tch::{Kind, Tensor};

use super::{MnnConfig, Normalisation};

/// One layer of neurons with memories: weights from the outputs (`w`) and from the memories
/// (`v`) of the layer below, bias, and the free parameters of its own memories.
pub(super) struct Layer {
    w: Tensor,
    v: Tensor,
    pub(super) b: Tensor,
    alpha_logit: Tensor,
}

/// The MNN's tensors (variables of a store in training, plain tensors in inference).
pub(super) struct Net {
    /// Free parameters of the two input memories.
    in_alpha_logit: Tensor,
    hidden: Vec<Layer>,
    pub(super) out: Layer,
    /// Weight of each output neuron's own memory.
    out_beta: Tensor,
    /// `[2]` tensors of the normalisation.
    mean: Tensor,
    std: Tensor,
}

/// Names and shapes of every parameter of a network of `cfg`, in store order.
pub(super) fn param_shapes(cfg: &MnnConfig) -> Vec<(String, Vec<i64>)> {
    pmp_common::predict::mnn::param_shapes(cfg.shape())
}

/// Slope of the two hidden neurons that start as copies of the input memories (small, so
/// that `tanh` is nearly linear over normalised inputs).
const COPY_SLOPE: f32 = 0.05;

/// Initial values of every parameter of `cfg` (names and shapes of [`param_shapes`]), drawn
/// from `rng`: weights uniform in `±1/sqrt(fan in)` (outputs and memories of the layer below
/// count), biases and `β` zero, input memories `α = 0.8` and hidden and output memories
/// spread over `0.5 ..= 0.95`, so that the neurons start with different time constants.
///
/// With [`MnnConfig::cv_init`], hidden neurons 0 and 1 of every layer start as near-linear
/// copies of the memories of `Δx` and `Δy` and the output reads them (its other weights are
/// scaled by 0.1): the untrained network predicts a smoothed constant velocity, and training
/// starts from a sensible rollout rather than from one that drifts away within a few frames.
pub(super) fn initial_values(
    cfg: &MnnConfig,
    rng: &mut StdRng,
) -> Vec<(String, Vec<i64>, Vec<f32>)> {
    let logit = |a: f64| (a / (1.0 - a)).ln() as f32;
    let h = cfg.hidden;
    let copies = if cfg.cv_init { h.min(2) } else { 0 };
    param_shapes(cfg)
        .into_iter()
        .map(|(name, shape)| {
            let n = shape.iter().product::<i64>().max(0) as usize;
            let mut v: Vec<f32> = if name == "input.alpha_logit" {
                vec![logit(0.8); n]
            } else if name.ends_with("alpha_logit") {
                (0..n)
                    .map(|i| {
                        logit(if n == 1 { 0.8 } else { 0.5 + 0.45 * i as f64 / (n - 1) as f64 })
                    })
                    .collect()
            } else if name.ends_with(".w") || name.ends_with(".v") {
                let bound = 1.0 / ((2 * shape[0]) as f64).sqrt();
                (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect()
            } else {
                vec![0.0; n]
            };
            let rows = shape[0] as usize;
            if copies > 0
                && name.starts_with("hidden")
                && (name.ends_with(".w") || name.ends_with(".v"))
            {
                let first_layer = name.starts_with("hidden0.");
                for a in 0..copies {
                    for i in 0..rows {
                        // Layer 0 copies the input memory (`v`); deeper layers pass the copy on (`w`).
                        let on = i == a && (first_layer == name.ends_with(".v"));
                        v[i * h + a] = if !on {
                            0.0
                        } else if first_layer {
                            COPY_SLOPE
                        } else {
                            1.0
                        };
                    }
                }
            }
            if copies > 0 && (name == "output.w" || name == "output.v") {
                for (i, row) in v.chunks_exact_mut(2).enumerate() {
                    for (a, w) in row.iter_mut().enumerate() {
                        *w = if name == "output.w" && i < copies {
                            if i == a { 1.0 / COPY_SLOPE } else { 0.0 }
                        } else {
                            0.1 * *w
                        };
                    }
                }
            }
            (name, shape, v)
        })
        .collect()
}

impl Net {
    /// Builds the network from a lookup of its parameters by name.
    pub(super) fn from_params(
        cfg: &MnnConfig,
        norm: &Normalisation,
        mut get: impl FnMut(&str) -> Tensor,
    ) -> Net {
        let mut layer = |p: &str| Layer {
            w: get(&format!("{p}.w")),
            v: get(&format!("{p}.v")),
            b: get(&format!("{p}.b")),
            alpha_logit: get(&format!("{p}.alpha_logit")),
        };
        let hidden = (0..cfg.hidden_layers).map(|l| layer(&format!("hidden{l}"))).collect();
        let out = layer("output");
        Net {
            in_alpha_logit: get("input.alpha_logit"),
            hidden,
            out,
            out_beta: get("output.beta"),
            mean: Tensor::from_slice(&norm.mean),
            std: Tensor::from_slice(&norm.std),
        }
    }

    /// Rolls the network over `hist` (`[B, history, 2]`, normalised increments) and then
    /// `steps` frames ahead, feeding predictions back; returns the predicted normalised
    /// increments `[B, steps, 2]` (the first predicts the increment after the last input).
    fn rollout(&self, hist: &Tensor, steps: usize) -> Tensor {
        let n_hist = hist.size()[1] as usize;
        let a_in = self.in_alpha_logit.sigmoid();
        let a_hidden: Vec<Tensor> = self.hidden.iter().map(|l| l.alpha_logit.sigmoid()).collect();
        let a_out = self.out.alpha_logit.sigmoid();
        // Per memory: (value of its neuron at t − 1, memory at t − 1).
        let mut mem_in: Option<(Tensor, Tensor)> = None;
        let mut mem_hidden: Vec<Option<(Tensor, Tensor)>> =
            self.hidden.iter().map(|_| None).collect();
        let mut mem_out: Option<(Tensor, Tensor)> = None;
        let inputs = hist.unbind(1);
        let Some(first) = inputs.first().map(Tensor::shallow_clone).filter(|_| steps > 0) else {
            return Tensor::zeros([hist.size()[0], 0, 2], (Kind::Float, hist.device()));
        };
        let mut x = first.shallow_clone();
        let mut outs = Vec::with_capacity(steps);
        for t in 0..n_hist + steps.saturating_sub(1) {
            let mut below_m = advance(&mut mem_in, &x, &a_in, &x);
            let mut below = x;
            for ((layer, alpha), mem) in self.hidden.iter().zip(&a_hidden).zip(&mut mem_hidden) {
                let h = layer.b.addmm(&below, &layer.w).addmm(&below_m, &layer.v).tanh();
                below_m = advance(mem, &h, alpha, &h);
                below = h;
            }
            let my = memory(&mut mem_out, &a_out, &first);
            let y = self
                .out
                .b
                .addmm(&below, &self.out.w)
                .addmm(&below_m, &self.out.v)
                .addcmul(&self.out_beta, &my);
            mem_out = Some((y.shallow_clone(), my));
            if t + 1 >= n_hist {
                outs.push(y.shallow_clone());
            }
            x = match inputs.get(t + 1) {
                Some(next) => next.shallow_clone(),
                None => y,
            };
        }
        Tensor::stack(&outs, 1)
    }

    /// Offsets in metres `[B, steps, 2]` relative to the last observed position.
    pub(super) fn offsets(&self, hist: &Tensor, steps: usize) -> Tensor {
        let inc = self.rollout(hist, steps) * &self.std + &self.mean;
        inc.cumsum(1, Kind::Float)
    }
}

/// The memory at `t` of neurons whose slot holds (value, memory) at `t − 1`, with
/// coefficients `alpha`; `start` is the memory at the first step (empty slot).
fn memory(slot: &mut Option<(Tensor, Tensor)>, alpha: &Tensor, start: &Tensor) -> Tensor {
    match slot.take() {
        None => start.shallow_clone(),
        // α m(t−1) + (1 − α) x(t−1), one libtorch op.
        Some((prev, mem)) => prev.lerp_tensor(&mem, alpha),
    }
}

/// [`memory`], then records `value` as the neuron's value at `t`.
fn advance(
    slot: &mut Option<(Tensor, Tensor)>,
    value: &Tensor,
    alpha: &Tensor,
    start: &Tensor,
) -> Tensor {
    let m = memory(slot, alpha, start);
    *slot = Some((value.shallow_clone(), m.shallow_clone()));
    m
}
