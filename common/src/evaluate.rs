//! Evaluations that need no learned model: the logged drivers' near-collision table.

use serde::Serialize;

use crate::action::ActionConfig;
use crate::labels::{LabelConfig, Labels};
use crate::ngsim::Dataset;
use crate::reward::{self, RewardConfig};
use crate::units::ft_to_m;

/// Near-collision shares of the logged drivers of one window.
#[derive(Debug, Clone, Serialize)]
pub struct HumanNearCollision {
    /// Window name.
    pub window: String,
    /// Steps evaluated: every row with a recorded next row.
    pub steps: u64,
    /// Of which consensus steps (human decision = rule-based decision).
    pub consensus_steps: u64,
    /// Near-collision share of consensus steps, percent.
    pub consensus_pct: f64,
    /// Near-collision share of conflict steps, percent.
    pub conflict_pct: f64,
}

/// The paper's Table "Near collision scenarios inside test dataset": (window, consensus %,
/// conflict %).
pub const HUMAN_NEAR_COLLISION_PAPER: [(&str, f64, f64); 2] =
    [("i-80:1700-1715", 7.312, 16.094), ("us-101:0805-0820", 2.099, 4.650)];

/// Takes each recorded vehicle as the ego in turn: a step is a near collision when, at its
/// logged position one step (0.1 s) ahead, some other vehicle is in a negative region of
/// Algorithm 2 — the same test the metrics apply to a policy's ego.
pub fn human_near_collision(
    ds: &Dataset,
    labels_cfg: &LabelConfig,
    actions: &ActionConfig,
    reward_cfg: &RewardConfig,
) -> HumanNearCollision {
    let labels = Labels::compute(ds, labels_cfg, actions);
    let reach = ft_to_m(reward_cfg.sensor_range_long_ft) as f32;
    let (mut n, mut nc, mut hit_c, mut hit_f) = (0u64, 0u64, 0u64, 0u64);
    let mut others = Vec::with_capacity(64);
    for (ti, t) in ds.tracks.iter().enumerate() {
        for k in 0..t.len.saturating_sub(1) {
            let row = (t.offset + k) as usize;
            let frame = t.first_frame + k + 1;
            let ego = (f64::from(ds.x[row + 1]), f64::from(ds.y[row + 1]));
            others.clear();
            for o in ds.near(frame, ego.1 as f32, reach) {
                if o.track as usize != ti {
                    others.push((f64::from(o.x), f64::from(o.y)));
                }
            }
            let near = reward::near_collision(reward_cfg, ego, &others);
            n += 1;
            if labels.consensus(row) {
                nc += 1;
                hit_c += u64::from(near);
            } else {
                hit_f += u64::from(near);
            }
        }
    }
    let pct = |a: u64, b: u64| if b == 0 { 0.0 } else { 100.0 * a as f64 / b as f64 };
    HumanNearCollision {
        window: ds.name.clone(),
        steps: n,
        consensus_steps: nc,
        consensus_pct: pct(hit_c, nc),
        conflict_pct: pct(hit_f, n - nc),
    }
}

/// Runs `make_policy()`'s policy greedily on every episode of `scenario` (in parallel over
/// episodes, one environment and policy per worker) and accumulates the metrics in episode
/// order, so the result does not depend on the number of threads.
pub fn evaluate_policy<P, F>(
    scenario: &std::sync::Arc<crate::env::Scenario>,
    cfg: &crate::env::EnvConfig,
    make_policy: F,
) -> crate::Result<crate::metrics::MetricsAccumulator>
where
    P: crate::policy::Policy,
    F: Fn() -> P + Sync,
{
    evaluate_policy_on(scenario, cfg, &scenario.episodes(), make_policy)
}

/// [`evaluate_policy`] on the given episodes (track indices) only.
pub fn evaluate_policy_on<P, F>(
    scenario: &std::sync::Arc<crate::env::Scenario>,
    cfg: &crate::env::EnvConfig,
    episodes: &[u32],
    make_policy: F,
) -> crate::Result<crate::metrics::MetricsAccumulator>
where
    P: crate::policy::Policy,
    F: Fn() -> P + Sync,
{
    evaluate_policy_with_progress(scenario, cfg, episodes, make_policy, &|| {})
}

/// [`evaluate_policy_on`] calling `on_episode` (from the worker threads) after each episode,
/// for progress bars. The result is the same.
pub fn evaluate_policy_with_progress<P, F>(
    scenario: &std::sync::Arc<crate::env::Scenario>,
    cfg: &crate::env::EnvConfig,
    episodes: &[u32],
    make_policy: F,
    on_episode: &(dyn Fn() + Sync),
) -> crate::Result<crate::metrics::MetricsAccumulator>
where
    P: crate::policy::Policy,
    F: Fn() -> P + Sync,
{
    use rayon::prelude::*;

    use crate::env::Env;
    use crate::grid::ContextGrid;
    use crate::metrics::MetricsAccumulator;

    let per_episode: Vec<crate::Result<MetricsAccumulator>> = episodes
        .par_iter()
        .map_init(
            || {
                (
                    Env::new(std::sync::Arc::clone(scenario), cfg.clone()),
                    make_policy(),
                    ContextGrid::new(),
                )
            },
            |(env, policy, obs), &ep| {
                let mut acc = MetricsAccumulator::new();
                env.reset(ep, obs)?;
                loop {
                    let action = policy.act(env);
                    let step = env.step(action, obs)?;
                    acc.add(&step.outcome);
                    if step.done {
                        break;
                    }
                }
                acc.end_episode();
                on_episode();
                Ok(acc)
            },
        )
        .collect();
    let mut total = MetricsAccumulator::new();
    for acc in per_episode {
        total.merge(&acc?);
    }
    Ok(total)
}
