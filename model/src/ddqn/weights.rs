//! Versioned weights as plain vectors, for shipping to actors.

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::{Error, Result};

/// One tensor of a [`Weights`] blob.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NamedTensor {
    /// Variable name, e.g. `q.fc1.weight`.
    pub name: String,
    /// Shape.
    pub shape: Vec<i64>,
    /// Values, row-major.
    pub data: Vec<f32>,
}

/// A versioned set of weights as plain vectors, for shipping to actors (threads or, later,
/// gRPC peers). The version is the number of updates that produced them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Weights {
    /// Updates that produced these weights.
    pub version: u64,
    /// Tensors sorted by name.
    pub tensors: Vec<NamedTensor>,
}

impl Weights {
    /// Copies the variables of `vs` whose names start with one of `prefixes` (all when empty).
    pub fn of(vs: &VarStore, prefixes: &[&str], version: u64) -> Weights {
        let mut vars: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(n, _)| prefixes.is_empty() || prefixes.iter().any(|p| has_prefix(n, p)))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let tensors = vars
            .into_iter()
            .map(|(name, t)| {
                let t = t.detach().to_kind(Kind::Float).to_device(Device::Cpu).contiguous();
                let n = t.numel();
                let mut data = vec![0f32; n];
                t.copy_data(&mut data, n);
                NamedTensor { name, shape: t.size(), data }
            })
            .collect();
        Weights { version, tensors }
    }

    /// Copies every tensor of the blob into the variable of the same name of `vs`; each must
    /// exist there with the same shape (checked before anything is written). Variables of
    /// `vs` the blob does not name are left alone.
    pub fn apply_to(&self, vs: &VarStore) -> Result<()> {
        let vars = vs.variables();
        let mut pairs = Vec::with_capacity(self.tensors.len());
        for t in &self.tensors {
            let var = vars.get(&t.name).ok_or_else(|| {
                Error::invalid("weights", format!("tensor `{}` is not part of this model", t.name))
            })?;
            let numel: i64 = t.shape.iter().product();
            if var.size() != t.shape || usize::try_from(numel).ok() != Some(t.data.len()) {
                return Err(Error::invalid(
                    "weights",
                    format!(
                        "tensor `{}` has shape {:?} ({} values), the model expects {:?}",
                        t.name,
                        t.shape,
                        t.data.len(),
                        var.size()
                    ),
                ));
            }
            pairs.push((var.shallow_clone(), t));
        }
        tch::no_grad(|| {
            for (mut var, t) in pairs {
                let src = Tensor::from_slice(&t.data).view(t.shape.as_slice());
                var.copy_(&src);
            }
        });
        Ok(())
    }

    /// Number of values over all tensors.
    pub fn numel(&self) -> usize {
        self.tensors.iter().map(|t| t.data.len()).sum()
    }
}

pub(super) fn has_prefix(name: &str, prefix: &str) -> bool {
    name.strip_prefix(prefix).is_some_and(|rest| rest.starts_with('.'))
}
