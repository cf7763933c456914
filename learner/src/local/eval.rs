//! Plain evaluation of a policy on whole episodes for the trainer's tests and sweeps: the
//! undiscounted return of each episode under a greedy Q network, uniform random actions or
//! one fixed action.

use std::sync::Arc;

use rand::{Rng, SeedableRng};

use pmp_common::action::Action;
use pmp_common::env::{Env, EnvConfig, Scenario};
use pmp_common::grid::ContextGrid;
use pmp_model::ddqn::QNetwork;

use crate::Result;

/// A policy for [`episode_returns`].
pub enum EvalPolicy<'a> {
    /// Greedy with respect to a Q network, each decision held for the given number of steps
    /// (the network's `decision_period`).
    Greedy(&'a mut QNetwork, u32),
    /// Uniformly random joint actions from a seeded generator.
    Uniform {
        /// Seed of the generator.
        seed: u64,
    },
    /// The same action at every step.
    Fixed(Action),
}

/// Plays `policy` on each of `episodes` (track indices of `scenario`) from its start, for at
/// most `max_steps` steps each, and returns each episode's undiscounted return (sum of
/// Algorithm 2's rewards), in the order of `episodes`. The episodes run side by side so that
/// a greedy policy's network calls are batched.
pub fn episode_returns(
    scenario: &Arc<Scenario>,
    env_cfg: &EnvConfig,
    episodes: &[u32],
    max_steps: Option<u32>,
    mut policy: EvalPolicy<'_>,
) -> Result<Vec<f64>> {
    let n = episodes.len();
    let mut envs: Vec<Env> =
        (0..n).map(|_| Env::new(Arc::clone(scenario), env_cfg.clone())).collect();
    let mut obs: Vec<ContextGrid> = (0..n).map(|_| ContextGrid::new()).collect();
    for ((env, o), &ep) in envs.iter_mut().zip(obs.iter_mut()).zip(episodes) {
        env.reset(ep, o)?;
    }
    let mut returns = vec![0f64; n];
    let mut steps = vec![0u32; n];
    let mut active: Vec<usize> = (0..n).collect();
    let mut rng = match policy {
        EvalPolicy::Uniform { seed } => rand::rngs::StdRng::seed_from_u64(seed),
        _ => rand::rngs::StdRng::seed_from_u64(0),
    };
    let (mut emb, mut greedy) = (Vec::new(), Vec::new());
    let mut held = vec![Action::CRUISE; n];
    while !active.is_empty() {
        let actions: Vec<Action> = match &mut policy {
            EvalPolicy::Greedy(net, period) => {
                let period = (*period).max(1);
                net.embed_and_act(active.iter().map(|&i| &obs[i]), &mut emb, &mut greedy);
                for (&i, &a) in active.iter().zip(&greedy) {
                    if steps[i].is_multiple_of(period) {
                        held[i] = Action::from_index(a as usize).unwrap_or(Action::CRUISE);
                    }
                }
                active.iter().map(|&i| held[i]).collect()
            }
            EvalPolicy::Uniform { .. } => active
                .iter()
                .map(|_| {
                    Action::from_index(rng.random_range(0..Action::COUNT)).unwrap_or(Action::CRUISE)
                })
                .collect(),
            EvalPolicy::Fixed(a) => vec![*a; active.len()],
        };
        let mut still = Vec::with_capacity(active.len());
        for (&i, &a) in active.iter().zip(&actions) {
            let st = envs[i].step(a, &mut obs[i])?;
            returns[i] += st.reward.total;
            steps[i] += 1;
            if !st.done && max_steps.is_none_or(|m| steps[i] < m) {
                still.push(i);
            }
        }
        active = still;
    }
    Ok(returns)
}
