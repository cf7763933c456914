//! What an actor must share with the learner.

use serde::{Deserialize, Serialize};

use pmp_common::env::EnvConfig;

use crate::ddqn::EpsilonConfig;
use crate::encoder::EncoderConfig;

fn one_step() -> u32 {
    1
}

/// What an actor must share with the learner, sent as JSON at registration
/// (`RegisterResponse.settings_json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActorSettings {
    /// Encoder architecture.
    pub encoder: EncoderConfig,
    /// Q head widths.
    pub hidden: [i64; 2],
    /// Whether the Q head takes the ego state beside the embedding.
    #[serde(default)]
    pub ego_state: bool,
    /// Environment settings.
    pub env: EnvConfig,
    /// n of the n-step return (in decisions).
    pub n_step: usize,
    /// Environment steps a decision holds for.
    #[serde(default = "one_step")]
    pub decision_period: u32,
    /// Steps of a training episode at most, a piece of its track (`None`: whole tracks).
    #[serde(default)]
    pub episode_steps: Option<u32>,
    /// Discount.
    pub gamma: f64,
    /// Exploration schedule.
    pub epsilon: EpsilonConfig,
    /// Actors expected (for the ε spread).
    pub expected_actors: usize,
    /// Keep 1 in this many cruise transitions.
    pub cruise_keep_every: u32,
    /// Transitions per insert batch.
    pub send_batch: usize,
    /// Seconds a lease lasts without renewal (actors renew every third of it).
    pub lease_timeout_s: f64,
}

impl ActorSettings {
    /// The rollout settings of actor `actor` under these settings.
    pub fn rollout(&self, actor: usize, seed: u64) -> super::RolloutConfig {
        super::RolloutConfig {
            n_step: self.n_step,
            gamma: self.gamma,
            cruise_keep_every: self.cruise_keep_every,
            epsilon: self.epsilon.clone(),
            actor,
            actors: self.expected_actors,
            seed,
            decision_period: self.decision_period,
            episode_steps: self.episode_steps,
        }
    }
}
