//! The network: the decision heads, [`ImitationNet`] (encoder and heads), its loss, the
//! one-hot targets and the seeded initial weights; and the encoder's throughput.

use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use pmp_common::grid::{CHANNELS, COLS, ROWS};

use super::{ImitationConfig, LATERAL_CLASSES, LONGITUDINAL_CLASSES, SampleSet};
use crate::encoder::{Encoder, EncoderConfig, NativeEncoder};
use crate::{Error, Result};

/// A decision head: one hidden ReLU layer, then one logit per class.
#[derive(Debug)]
struct Head {
    fc1: nn::Linear,
    fc2: nn::Linear,
}

impl Head {
    fn new(p: &nn::Path, input: i64, hidden: i64, classes: i64) -> Head {
        Head {
            fc1: nn::linear(p / "fc1", input, hidden, Default::default()),
            fc2: nn::linear(p / "fc2", hidden, classes, Default::default()),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        x.apply(&self.fc1).relu().apply(&self.fc2)
    }
}

/// The imitation network: the [`Encoder`] (variables under `encoder`), then the lateral
/// (`lateral.fc1`, `lateral.fc2`) and longitudinal (`longitudinal.fc1`, `longitudinal.fc2`)
/// heads.
#[derive(Debug)]
pub struct ImitationNet {
    /// The state encoder.
    pub encoder: Encoder,
    lateral: Head,
    longitudinal: Head,
}

impl ImitationNet {
    /// Creates the network's variables under `p` (use `vs.root()`, so that the encoder's are
    /// `encoder.conv1.weight` and so on).
    pub fn new(p: &nn::Path, cfg: &ImitationConfig) -> ImitationNet {
        let encoder = Encoder::new(&(p / "encoder"), &cfg.encoder);
        let e = cfg.encoder.embedding;
        ImitationNet {
            encoder,
            lateral: Head::new(&(p / "lateral"), e, cfg.head_hidden, LATERAL_CLASSES as i64),
            longitudinal: Head::new(
                &(p / "longitudinal"),
                e,
                cfg.head_hidden,
                LONGITUDINAL_CLASSES as i64,
            ),
        }
    }

    /// Logits `([N, 5], [N, 4])` of grids `[N, 60, 13, 3]`.
    pub fn logits(&self, grids: &Tensor) -> (Tensor, Tensor) {
        let z = self.encoder.forward(grids);
        (self.lateral.forward(&z), self.longitudinal.forward(&z))
    }

    /// Logits of head inputs (embeddings `[N, E]`).
    pub fn logits_of_embeddings(&self, z: &Tensor) -> (Tensor, Tensor) {
        (self.lateral.forward(z), self.longitudinal.forward(z))
    }

    /// Logits of `n` grids given as their values (`n × 60 × 13 × 3`, `ContextGrid` order),
    /// without gradients: the embeddings from `native` (this network's encoder in native
    /// form, on rayon's pool) when given, else from libtorch on `device`.
    pub fn logits_of_values(
        &self,
        native: Option<&NativeEncoder>,
        grids: &[f32],
        n: usize,
        device: Device,
    ) -> Result<(Tensor, Tensor)> {
        tch::no_grad(|| match native {
            Some(enc) => {
                let e = enc.embedding();
                let mut z = vec![0f32; n * e];
                enc.forward_par(grids, n, &mut z);
                let z = Tensor::f_from_slice(&z)?.f_view([n as i64, e as i64])?;
                Ok(self.logits_of_embeddings(&z.f_to_device(device)?))
            }
            None => Ok(self.logits(&super::samples::grids_tensor(grids, n)?.f_to_device(device)?)),
        })
    }

    /// The loss: BCE of the sigmoid outputs against one-hot targets (`[N, 5]`, `[N, 4]`),
    /// averaged over samples and classes per head, summed over the heads.
    pub fn loss(&self, grids: &Tensor, lateral: &Tensor, longitudinal: &Tensor) -> Result<Tensor> {
        let (a, b) = self.logits(grids);
        bce(&a, &b, lateral, longitudinal)
    }
}

pub(super) fn bce(
    lat_logits: &Tensor,
    lon_logits: &Tensor,
    lat: &Tensor,
    lon: &Tensor,
) -> Result<Tensor> {
    let none: Option<&Tensor> = None;
    let a = lat_logits.f_binary_cross_entropy_with_logits(lat, none, none, tch::Reduction::Mean)?;
    let b = lon_logits.f_binary_cross_entropy_with_logits(lon, none, none, tch::Reduction::Mean)?;
    Ok(a.f_add(&b)?)
}

/// One-hot targets of samples `idx`: (`[N, 5]`, `[N, 4]`).
pub(super) fn one_hot(set: &SampleSet, idx: &[usize]) -> Result<(Tensor, Tensor)> {
    let n = idx.len();
    let mut lat = vec![0f32; n * LATERAL_CLASSES];
    let mut lon = vec![0f32; n * LONGITUDINAL_CLASSES];
    for (k, &i) in idx.iter().enumerate() {
        let s = &set.samples[i];
        lat[k * LATERAL_CLASSES + s.target.lateral as usize] = 1.0;
        lon[k * LONGITUDINAL_CLASSES + s.target.longitudinal as usize] = 1.0;
    }
    Ok((
        Tensor::f_from_slice(&lat)?.f_view([n as i64, LATERAL_CLASSES as i64])?,
        Tensor::f_from_slice(&lon)?.f_view([n as i64, LONGITUDINAL_CLASSES as i64])?,
    ))
}

/// Seeded initial weights: every weight `U(±√(6 / fan_in))` (Kaiming uniform for ReLU, as
/// `tch` draws it), every bias 0, then the heads' output biases at the log-odds of the class
/// shares `priors` (when given).
pub(super) fn init_weights(
    vs: &nn::VarStore,
    seed: u64,
    priors: Option<(&[f64], &[f64])>,
) -> Result<()> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    tch::no_grad(|| -> Result<()> {
        for (name, mut t) in vars {
            let size = t.size();
            let numel: i64 = size.iter().product();
            let values: Vec<f32> = if size.len() >= 2 {
                let fan_in: i64 = size[1..].iter().product();
                let bound = (6.0 / fan_in.max(1) as f64).sqrt() as f32;
                (0..numel).map(|_| rng.random_range(-bound..bound)).collect()
            } else {
                let p = match (priors, name.as_str()) {
                    (Some((lat, _)), "lateral.fc2.bias") => Some(lat),
                    (Some((_, lon)), "longitudinal.fc2.bias") => Some(lon),
                    _ => None,
                };
                match p {
                    Some(p) if p.len() as i64 == numel => p
                        .iter()
                        .map(|&q| {
                            let q = q.clamp(1e-4, 1.0 - 1e-4);
                            (q / (1.0 - q)).ln() as f32
                        })
                        .collect(),
                    _ => vec![0.0; numel as usize],
                }
            };
            let src =
                Tensor::f_from_slice(&values)?.f_view(size.as_slice())?.f_to_kind(t.kind())?;
            t.f_copy_(&src.f_to_device(t.device())?)?;
        }
        Ok(())
    })
}

// ---------------------------------------------------------------------------------------------
// Encoder throughput
// ---------------------------------------------------------------------------------------------

/// Forward throughput of an encoder of `cfg` in states per second, at batch `batch`, over
/// random grids, timed for at least `min_seconds` after a warm-up (no gradients). Uses the
/// current libtorch thread count: call `tch::set_num_threads(1)` first for a per-core figure.
pub fn encoder_throughput(cfg: &EncoderConfig, batch: usize, min_seconds: f64) -> Result<f64> {
    let c = ImitationConfig { encoder: cfg.clone(), ..ImitationConfig::default() };
    c.validate()?;
    if batch == 0 {
        return Err(Error::invalid("batch", "must be at least 1"));
    }
    let vs = nn::VarStore::new(Device::Cpu);
    let enc = Encoder::new(&(vs.root() / "encoder"), cfg);
    let x = Tensor::f_rand(
        [batch as i64, CHANNELS as i64, ROWS as i64, COLS as i64],
        (Kind::Float, Device::Cpu),
    )?;
    tch::no_grad(|| {
        for _ in 0..3 {
            let _ = enc.forward(&x);
        }
        let t0 = Instant::now();
        let mut states = 0usize;
        while t0.elapsed().as_secs_f64() < min_seconds || states == 0 {
            let _ = enc.forward(&x);
            states += batch;
        }
        Ok(states as f64 / t0.elapsed().as_secs_f64())
    })
}
