//! A batch of sampled transitions as flat buffers, checked as they are pushed, and its
//! tensors for an update.

use tch::Tensor;

use super::ACTIONS;
use crate::core::Item;
use crate::{Error, Result};

/// A batch of transitions as flat buffers, ready for [`Ddqn::update`].
#[derive(Debug, Clone, Default)]
pub struct Batch {
    dim: usize,
    /// `len × dim` embeddings of `s`.
    pub embeddings: Vec<f32>,
    /// Joint action indices.
    pub actions: Vec<i64>,
    /// Rewards (as the environment gave them; [`DdqnConfig::reward_scale`](super::DdqnConfig::reward_scale) applies in the
    /// target).
    pub rewards: Vec<f32>,
    /// `len × dim` embeddings of `s′`.
    pub next_embeddings: Vec<f32>,
    /// 1.0 where the episode ended, else 0.0.
    pub dones: Vec<f32>,
}

impl Batch {
    /// An empty batch of `dim`-sized embeddings.
    pub fn new(dim: usize) -> Batch {
        Batch { dim, ..Default::default() }
    }

    /// Size of the embeddings.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Empties the batch, keeping its buffers.
    pub fn clear(&mut self) {
        self.embeddings.clear();
        self.actions.clear();
        self.rewards.clear();
        self.next_embeddings.clear();
        self.dones.clear();
    }

    /// Appends one transition given by parts; checks sizes, the action and finiteness.
    pub fn push_parts(
        &mut self,
        s: &[f32],
        action: u8,
        reward: f32,
        s_next: &[f32],
        done: bool,
    ) -> Result<()> {
        if s.len() != self.dim || s_next.len() != self.dim {
            return Err(Error::invalid(
                "transition",
                format!(
                    "embeddings of {} and {} values, the model takes {}",
                    s.len(),
                    s_next.len(),
                    self.dim
                ),
            ));
        }
        if i64::from(action) >= ACTIONS {
            return Err(Error::invalid(
                "transition",
                format!("action {action} is not in 0..{ACTIONS}"),
            ));
        }
        if !reward.is_finite() {
            return Err(Error::invalid("transition", format!("reward {reward} is not finite")));
        }
        self.embeddings.extend_from_slice(s);
        self.actions.push(i64::from(action));
        self.rewards.push(reward);
        self.next_embeddings.extend_from_slice(s_next);
        self.dones.push(if done { 1.0 } else { 0.0 });
        Ok(())
    }

    /// Appends a replay item.
    pub fn push(&mut self, item: &Item) -> Result<()> {
        self.push_parts(&item.embedding, item.action, item.reward, &item.next_embedding, item.done)
    }

    pub(super) fn tensors(&self) -> (Tensor, Tensor, Tensor, Tensor, Tensor) {
        let n = self.len() as i64;
        let d = self.dim as i64;
        (
            Tensor::from_slice(&self.embeddings).view([n, d]),
            Tensor::from_slice(&self.actions),
            Tensor::from_slice(&self.rewards),
            Tensor::from_slice(&self.next_embeddings).view([n, d]),
            Tensor::from_slice(&self.dones),
        )
    }
}
