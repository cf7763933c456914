//! Conversions between the gRPC messages and the learner's types: weights as safetensors
//! bytes, sampled transitions into a [`Batch`], replay items into wire transitions, and
//! context grids from the bytes of an `Act` request.

use std::collections::HashMap;

use crate::core::Item;
use pmp_common::grid::{COMPACT_LEN, CompactGrid, ContextGrid, LEN};
use pmp_proto::f32_le_bytes;
use pmp_proto::v1::Transition;

use crate::ddqn::{Batch, NamedTensor, Weights};
use crate::{Error, Result};

/// Metadata key holding the weights version in the safetensors header.
const VERSION_KEY: &str = "pmp.version";

/// Encodes `w` as a safetensors file (f32 tensors, the version in the metadata).
pub fn weights_to_safetensors(w: &Weights) -> Result<Vec<u8>> {
    let bytes: Vec<Vec<u8>> = w.tensors.iter().map(|t| f32_le_bytes(&t.data)).collect();
    let mut views = Vec::with_capacity(w.tensors.len());
    for (t, b) in w.tensors.iter().zip(&bytes) {
        let shape: Vec<usize> = t.shape.iter().map(|&d| d.max(0) as usize).collect();
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape, b)
            .map_err(|e| Error::invalid("weights", format!("tensor `{}`: {e:?}", t.name)))?;
        views.push((t.name.clone(), view));
    }
    let meta = HashMap::from([(VERSION_KEY.to_string(), w.version.to_string())]);
    safetensors::tensor::serialize(views, &Some(meta))
        .map_err(|e| Error::invalid("weights", format!("safetensors: {e:?}")))
}

/// Decodes a safetensors file written by [`weights_to_safetensors`] (or any file of f32
/// tensors; the version is then 0).
pub fn weights_from_safetensors(bytes: &[u8]) -> Result<Weights> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::invalid("weights", format!("safetensors header: {e:?}")))?;
    let version = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(VERSION_KEY))
        .map(|v| v.parse::<u64>())
        .transpose()
        .map_err(|e| Error::invalid("weights", format!("{VERSION_KEY}: {e}")))?
        .unwrap_or(0);
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| Error::invalid("weights", format!("safetensors: {e:?}")))?;
    let mut tensors = Vec::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(Error::invalid(
                "weights",
                format!("tensor `{name}` is {:?}, expected F32", view.dtype()),
            ));
        }
        let data = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        tensors.push(NamedTensor {
            name,
            shape: view.shape().iter().map(|&d| d as i64).collect(),
            data,
        });
    }
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(Weights { version, tensors })
}

fn f32s(b: &[u8], out: &mut Vec<f32>) {
    out.extend(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
}

/// Appends sampled wire transitions to `batch` (sizes checked).
pub fn push_transitions(batch: &mut Batch, ts: &[Transition]) -> Result<()> {
    let dim = batch.dim();
    let (mut s, mut s2) = (Vec::with_capacity(dim), Vec::with_capacity(dim));
    for (i, t) in ts.iter().enumerate() {
        if t.embedding.len() != 4 * dim || t.next_embedding.len() != 4 * dim {
            return Err(Error::invalid(
                format!("sampled transition {i}"),
                format!(
                    "embeddings of {} and {} bytes, the model takes {dim} values ({} bytes)",
                    t.embedding.len(),
                    t.next_embedding.len(),
                    4 * dim
                ),
            ));
        }
        s.clear();
        s2.clear();
        f32s(&t.embedding, &mut s);
        f32s(&t.next_embedding, &mut s2);
        let action = u8::try_from(t.action).map_err(|_| {
            Error::invalid(format!("sampled transition {i}"), format!("action {}", t.action))
        })?;
        batch.push_parts(&s, action, t.reward, &s2, t.done)?;
    }
    Ok(())
}

/// The wire form of a replay item.
pub fn item_to_transition(it: &Item) -> Transition {
    Transition {
        embedding: f32_le_bytes(&it.embedding).into(),
        action: u32::from(it.action),
        reward: it.reward,
        next_embedding: f32_le_bytes(&it.next_embedding).into(),
        done: it.done,
        priority: 0.0,
    }
}

/// A context grid from an `Act` request: `60·13·3` f32 little endian, or a 441-byte
/// compact grid. `index` names the grid in errors.
pub fn grid_from_bytes(b: &[u8], index: usize) -> Result<ContextGrid> {
    let mut g = ContextGrid::new();
    if b.len() == 4 * LEN {
        for (o, c) in g.values_mut().iter_mut().zip(b.chunks_exact(4)) {
            let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::invalid(
                    format!("ActRequest.grids[{index}]"),
                    format!("cell value {v} is outside [0, 1]"),
                ));
            }
            *o = v;
        }
        Ok(g)
    } else if b.len() == COMPACT_LEN {
        CompactGrid::from_bytes(b)
            .and_then(|c| c.decode(&mut g))
            .map_err(|e| Error::invalid(format!("ActRequest.grids[{index}]"), e.to_string()))?;
        Ok(g)
    } else {
        Err(Error::invalid(
            format!("ActRequest.grids[{index}]"),
            format!(
                "{} bytes: expected {} (60·13·3 float32) or {} (compact grid)",
                b.len(),
                4 * LEN,
                COMPACT_LEN
            ),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_round_trip_through_safetensors() {
        let w = Weights {
            version: 42,
            tensors: vec![
                NamedTensor {
                    name: "a.weight".into(),
                    shape: vec![2, 3],
                    data: (0..6).map(|i| i as f32).collect(),
                },
                NamedTensor { name: "b.bias".into(), shape: vec![1], data: vec![-0.5] },
            ],
        };
        let b = weights_to_safetensors(&w).unwrap();
        assert_eq!(weights_from_safetensors(&b).unwrap(), w);
        assert!(weights_from_safetensors(&b[..10]).is_err());
    }

    #[test]
    fn grids_are_checked() {
        assert!(
            grid_from_bytes(&[0u8; 7], 3).unwrap_err().to_string().contains("ActRequest.grids[3]")
        );
        let mut raw = vec![0u8; 4 * LEN];
        raw[..4].copy_from_slice(&2.0f32.to_le_bytes());
        assert!(grid_from_bytes(&raw, 0).unwrap_err().to_string().contains("outside [0, 1]"));
        raw[..4].copy_from_slice(&1.0f32.to_le_bytes());
        assert_eq!(grid_from_bytes(&raw, 0).unwrap().values()[0], 1.0);
    }
}
