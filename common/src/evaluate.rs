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
    let lanes = |k: usize| crate::policy::Lanes((0..k).map(|_| make_policy()).collect());
    evaluate_batched_with_progress(scenario, cfg, episodes, lanes, on_episode)
}

/// Episodes an evaluation steps in lockstep: the batch a [`crate::policy::BatchPolicy`]'s
/// network sees (at most). Fixed, so that the groups, and with them every result, do not
/// depend on the number of threads.
pub const EVAL_LANES: usize = 32;

/// Runs a batch policy greedily on `episodes`: they are cut into groups of [`EVAL_LANES`]
/// consecutive episodes, the groups run in parallel (`make_policy(k)` gives the policy of a
/// group of `k` lanes, one episode per lane), and within a group every step asks the policy
/// for the actions of all episodes still running at once. The metrics are accumulated in
/// episode order; `on_episode` is called (from the worker threads) after each episode.
pub fn evaluate_batched_with_progress<B, F>(
    scenario: &std::sync::Arc<crate::env::Scenario>,
    cfg: &crate::env::EnvConfig,
    episodes: &[u32],
    make_policy: F,
    on_episode: &(dyn Fn() + Sync),
) -> crate::Result<crate::metrics::MetricsAccumulator>
where
    B: crate::policy::BatchPolicy,
    F: Fn(usize) -> B + Sync,
{
    evaluate_in_groups(scenario, cfg, episodes, EVAL_LANES, make_policy, on_episode)
}

/// [`evaluate_batched_with_progress`] with groups of `lanes` episodes (at least 1; 1 runs
/// every episode on its own, as the benchmark `evaluate` compares).
pub fn evaluate_in_groups<B, F>(
    scenario: &std::sync::Arc<crate::env::Scenario>,
    cfg: &crate::env::EnvConfig,
    episodes: &[u32],
    lanes: usize,
    make_policy: F,
    on_episode: &(dyn Fn() + Sync),
) -> crate::Result<crate::metrics::MetricsAccumulator>
where
    B: crate::policy::BatchPolicy,
    F: Fn(usize) -> B + Sync,
{
    use rayon::prelude::*;

    use crate::metrics::MetricsAccumulator;

    let groups: Vec<&[u32]> = episodes.chunks(lanes.max(1)).collect();
    let per_group: Vec<crate::Result<Vec<MetricsAccumulator>>> = groups
        .par_iter()
        .map(|group| run_lockstep(scenario, cfg, group, make_policy(group.len()), on_episode))
        .collect();
    let mut total = MetricsAccumulator::new();
    for accs in per_group {
        for acc in accs? {
            total.merge(&acc);
        }
    }
    Ok(total)
}

/// One group of [`evaluate_batched_with_progress`]: the metrics of each of `episodes`.
fn run_lockstep<B: crate::policy::BatchPolicy>(
    scenario: &std::sync::Arc<crate::env::Scenario>,
    cfg: &crate::env::EnvConfig,
    episodes: &[u32],
    mut policy: B,
    on_episode: &(dyn Fn() + Sync),
) -> crate::Result<Vec<crate::metrics::MetricsAccumulator>> {
    use crate::env::Env;
    use crate::grid::ContextGrid;
    use crate::metrics::MetricsAccumulator;

    let k = episodes.len();
    let mut envs: Vec<Env> =
        (0..k).map(|_| Env::new(std::sync::Arc::clone(scenario), cfg.clone())).collect();
    let mut obs: Vec<ContextGrid> = (0..k).map(|_| ContextGrid::new()).collect();
    let mut accs: Vec<MetricsAccumulator> = (0..k).map(|_| MetricsAccumulator::new()).collect();
    for ((env, o), &ep) in envs.iter_mut().zip(&mut obs).zip(episodes) {
        env.reset(ep, o)?;
    }
    let mut live: Vec<usize> = (0..k).collect();
    let mut actions = Vec::with_capacity(k);
    while !live.is_empty() {
        let active: Vec<(usize, &Env)> = live.iter().map(|&i| (i, &envs[i])).collect();
        policy.act_lanes(&active, &mut actions);
        if actions.len() != active.len() {
            return Err(crate::Error::invalid(
                "batch policy",
                format!("{} actions for {} environments", actions.len(), active.len()),
            ));
        }
        drop(active);
        let mut still = Vec::with_capacity(live.len());
        for (&i, &action) in live.iter().zip(&actions) {
            let step = envs[i].step(action, &mut obs[i])?;
            accs[i].add(&step.outcome);
            if step.done {
                accs[i].end_episode();
                on_episode();
            } else {
                still.push(i);
            }
        }
        live = still;
    }
    Ok(accs)
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;
    use std::sync::{Arc, Mutex};

    use super::*;
    use crate::env::{Env, EnvConfig, Scenario};
    use crate::grid::ContextGrid;
    use crate::metrics::MetricsAccumulator;
    use crate::ngsim::ParseOptions;
    use crate::policy::{BatchPolicy, Policy, Reactive};

    /// The real excerpt, predicted at constant velocity: tracks of many lengths.
    fn excerpt() -> Arc<Scenario> {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
        let (mut sets, _) = crate::ngsim::load(&[path], &ParseOptions::default()).unwrap();
        Arc::new(Scenario::constant_velocity(sets.remove(0)).unwrap())
    }

    /// Each episode alone, one after the other: what the lockstep groups must reproduce.
    fn one_at_a_time(sc: &Arc<Scenario>, cfg: &EnvConfig, episodes: &[u32]) -> MetricsAccumulator {
        let mut total = MetricsAccumulator::new();
        let mut obs = ContextGrid::new();
        for &ep in episodes {
            let (mut env, mut policy) =
                (Env::new(Arc::clone(sc), cfg.clone()), Reactive::default());
            let mut acc = MetricsAccumulator::new();
            env.reset(ep, &mut obs).unwrap();
            loop {
                let step = env.step(policy.act(&env), &mut obs).unwrap();
                acc.add(&step.outcome);
                if step.done {
                    break;
                }
            }
            acc.end_episode();
            total.merge(&acc);
        }
        total
    }

    #[test]
    fn lockstep_groups_give_each_episode_alone_at_any_thread_count() {
        let sc = excerpt();
        let cfg = EnvConfig::default();
        // Three groups, the last one short, of tracks that end at different steps.
        let episodes: Vec<u32> = sc.episodes().into_iter().take(2 * EVAL_LANES + 5).collect();
        let expect = one_at_a_time(&sc, &cfg, &episodes);
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let count = std::sync::atomic::AtomicUsize::new(0);
            let got = pool
                .install(|| {
                    evaluate_policy_with_progress(&sc, &cfg, &episodes, Reactive::default, &|| {
                        count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    })
                })
                .unwrap();
            assert_eq!(got.episodes(), expect.episodes(), "{threads} threads");
            assert_eq!(count.into_inner(), episodes.len());
        }
    }

    /// Records which episode each lane drives, and answers for `short` fewer lanes when set.
    struct Recorder {
        seen: Arc<Mutex<Vec<(usize, u32, usize)>>>,
        short: usize,
    }

    impl BatchPolicy for Recorder {
        fn act_lanes(
            &mut self,
            active: &[(usize, &Env)],
            actions: &mut Vec<crate::action::Action>,
        ) {
            let mut seen = self.seen.lock().unwrap();
            for &(lane, env) in active {
                seen.push((lane, env.episode().unwrap(), active.len()));
            }
            actions.clear();
            actions.resize(active.len().saturating_sub(self.short), crate::action::Action::CRUISE);
        }
    }

    #[test]
    fn a_lane_keeps_its_episode_and_a_wrong_answer_is_an_error() {
        let sc = excerpt();
        let cfg = EnvConfig::default();
        let episodes: Vec<u32> = sc.episodes().into_iter().take(EVAL_LANES + 3).collect();
        let seen = Arc::new(Mutex::new(Vec::new()));
        let make = |_| Recorder { seen: Arc::clone(&seen), short: 0 };
        evaluate_batched_with_progress(&sc, &cfg, &episodes, make, &|| {}).unwrap();
        let seen = seen.lock().unwrap();
        let mut lane_of = std::collections::HashMap::new();
        for &(lane, ep, batch) in seen.iter() {
            assert!(batch <= EVAL_LANES, "a batch of {batch}");
            // Each (group, lane) drives one episode: the lane's episode is fixed per group.
            let group = episodes.iter().position(|&e| e == ep).unwrap() / EVAL_LANES;
            assert_eq!(*lane_of.entry((group, lane)).or_insert(ep), ep, "lane {lane} switched");
        }
        assert_eq!(lane_of.len(), episodes.len(), "every episode driven");
        assert!(seen.iter().any(|&(_, _, b)| b == EVAL_LANES), "full batches");

        let make = |_| Recorder { seen: Arc::new(Mutex::new(Vec::new())), short: 1 };
        let err = evaluate_batched_with_progress(&sc, &cfg, &episodes, make, &|| {}).unwrap_err();
        assert!(err.to_string().contains("actions for"), "{err}");
    }
}
