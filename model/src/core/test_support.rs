//! Test helpers of the actor–learner core: a small straight-road scenario, a small Q network,
//! a rollout configuration, and one episode driven to its end.

use std::sync::Arc;

use pmp_common::env::{EnvConfig, Scenario};

use super::{EpisodeEnd, Item, Rollout, RolloutConfig};
use crate::ddqn::{Ddqn, DdqnConfig, EpsilonConfig, QNetwork};
use crate::encoder::EncoderConfig;

/// Three straight vehicles at 10 m/s, `frames` long.
pub(crate) fn scenario(frames: u32) -> Arc<Scenario> {
    let tracks: [(u32, f32, &dyn Fn(u32) -> f32); 3] = [
        (1, 5.49, &|k| k as f32),
        (2, 9.15, &|k| 20.0 + k as f32),
        (3, 1.83, &|k| k as f32 - 15.0),
    ];
    Arc::new(Scenario::straight(&tracks, frames).unwrap())
}

pub(crate) fn network() -> QNetwork {
    let enc = EncoderConfig { embedding: 8, ..EncoderConfig::default() };
    let cfg = DdqnConfig { hidden: [16, 16], ..DdqnConfig::default() };
    let d = Ddqn::new(&cfg, &enc, 3).unwrap();
    QNetwork::from_weights(d.encoder_config(), cfg.hidden, cfg.ego_state, &d.weights()).unwrap()
}

pub(crate) fn config(n_step: usize, seed: u64) -> RolloutConfig {
    RolloutConfig {
        n_step,
        gamma: 0.9,
        cruise_keep_every: 1,
        epsilon: EpsilonConfig {
            decay_steps: 1_000,
            demonstrations: 0.0,
            ..EpsilonConfig::default()
        },
        actor: 0,
        actors: 1,
        seed,
        decision_period: 1,
        episode_steps: None,
        off_road_terminal: false,
        off_road_recover: false,
        jerk_price: 0.0,
        road_guard: false,
    }
}

/// Drives episode `ep` of `sc` to its end on one slot; returns every item and the end.
pub(crate) fn drive(
    net: &mut QNetwork,
    sc: &Arc<Scenario>,
    cfg: RolloutConfig,
    ep: u32,
) -> (Vec<Item>, EpisodeEnd, Vec<f32>) {
    drive_on(net, sc, cfg, EnvConfig::default(), ep)
}

pub(crate) fn drive_on(
    net: &mut QNetwork,
    sc: &Arc<Scenario>,
    cfg: RolloutConfig,
    env: EnvConfig,
    ep: u32,
) -> (Vec<Item>, EpisodeEnd, Vec<f32>) {
    let mut r = Rollout::new(cfg, env, 1);
    r.start(0, sc, ep).unwrap();
    let mut items = Vec::new();
    let mut clock = 0;
    loop {
        let out = r.step(net, clock).unwrap();
        clock += out.stepped.len() as u64;
        items.extend(out.items.drain(..).map(|(_, it)| it));
        if let Some(end) = out.ended.first().copied() {
            let (mut emb, mut greedy) = (Vec::new(), Vec::new());
            let obs = r.observation(0).unwrap();
            net.embed_and_act(std::iter::once(obs), &mut emb, &mut greedy);
            return (items, end, emb);
        }
    }
}
