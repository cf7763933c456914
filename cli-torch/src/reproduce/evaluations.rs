//! The study's evaluations (stage 7): every policy (rule based, reactive, logged human,
//! imitation P/PP/PMP per seed, PMP-DRL per seed with and without the comfort margin, the
//! paper set-up) on the same episodes of each test window and the excerpt; evaluations of an
//! earlier run with the same key, episodes and margin are reused.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use pmp_common::env::{EnvConfig, Scenario};
use pmp_common::evaluate::evaluate_batched_with_progress;
use pmp_common::grid::GridMode;
use pmp_model::data::{DataSource, DatasetName};
use serde_json::{Value, json};

use super::super::evaluate::{metrics_json, spread};
use super::super::policies::Named;
use super::{Plan, ReproduceArgs, imitation_dir, read_json, write_json};
use pmp_cli::progress::Progress;

/// Evaluates (or reuses) every policy on every test window and the excerpt.
pub(super) fn evaluate_all(
    args: &ReproduceArgs,
    plan: &Plan,
    source: &DataSource,
    excerpt_sc: Option<&Arc<Scenario>>,
    runs: &[Value],
    paper_runs: &[Value],
) -> anyhow::Result<Vec<Value>> {
    let mut evaluations = Vec::new();
    let checkpoints = |runs: &[Value]| -> Vec<Run> {
        runs.iter()
            .filter_map(|r| {
                let ensemble = r["ensemble"].as_array().map_or_else(Vec::new, |a| {
                    a.iter().filter_map(|p| p.as_str().map(PathBuf::from)).collect()
                });
                Some((r["seed"].as_u64()?, PathBuf::from(r["checkpoint"].as_str()?), ensemble))
            })
            .collect()
    };
    let (ddqn_checkpoints, paper_checkpoints) = (checkpoints(&runs), checkpoints(&paper_runs));
    let mut targets: Vec<Target> = Vec::new();
    for n in &plan.test {
        let name = DatasetName::parse(n)?;
        let sc = source.scenario(&name)?;
        let eps = spread(&name.episodes(&sc), args.eval_episodes);
        let split = split_name(&name);
        targets.push((n.clone(), plan.provenance.clone(), sc, eps, split));
    }
    if let Some(sc) = excerpt_sc {
        // Its held-out vehicles when the DDQN trained on the others, else every vehicle.
        let name = DatasetName::parse(if plan.excerpt_phase {
            super::EXCERPT_TEST
        } else {
            super::EXCERPT_SOURCE
        })?;
        let eps = spread(&name.episodes(sc), args.eval_episodes);
        let split = split_name(&name);
        targets.push(("excerpt".into(), "ngsim-excerpt".into(), Arc::clone(sc), eps, split));
    }
    let eval_path = args.out.join("evaluations.json");
    let cached: Vec<Value> =
        if eval_path.exists() { read_json(&eval_path).unwrap_or_default() } else { Vec::new() };
    for (name, provenance, sc, eps, split) in &targets {
        for p in policy_list(args, &ddqn_checkpoints, &paper_checkpoints) {
            let weights = weights_hash(&p);
            if let Some(v) = cached.iter().find(|v| {
                v["dataset"] == json!(name)
                    && v["key"] == json!(p.key)
                    && v["episodes"] == json!(eps.len())
                    && cached_split(v) == *split
                    && cached_margin(v) == p.comfort_margin.unwrap_or(0.0)
                    && cached_guard(v) == p.road_guard.unwrap_or(false)
                    && cached_weights(v) == weights.as_deref()
            }) {
                evaluations.push(v.clone());
                continue;
            }
            let mut v = evaluate_one(args, &p, name, provenance, sc, eps)?;
            v["split"] = json!(split);
            v["weights_xxh3"] = json!(weights);
            evaluations.push(v);
            write_json(&eval_path, &evaluations)?;
        }
    }
    write_json(&eval_path, &evaluations)?;
    Ok(evaluations)
}

/// One DDQN run to evaluate: seed, final checkpoint and the snapshots deciding with it.
pub(super) type Run = (u64, PathBuf, Vec<PathBuf>);

/// One evaluation target: dataset key, provenance, scenario, episodes and their split.
type Target = (String, String, Arc<Scenario>, Vec<u32>, &'static str);

/// `test`, `train` or `all`: which of a window's vehicles a dataset name evaluates.
fn split_name(name: &DatasetName) -> &'static str {
    match name.test {
        Some(true) => "test",
        Some(false) => "train",
        None => "all",
    }
}

/// The split a cached evaluation ran on (evaluations from before splits were recorded ran
/// on the test windows' names and on every vehicle of the excerpt).
fn cached_split(v: &Value) -> &str {
    match v["split"].as_str() {
        Some(s) => s,
        None if v["dataset"] == "excerpt" => "all",
        None => v["dataset"]
            .as_str()
            .map_or("all", |d| DatasetName::parse(d).map_or("all", |n| split_name(&n))),
    }
}

/// The comfort margin a cached evaluation ran with (evaluations from before the margin existed
/// decided by the plain argmax).
pub(super) fn cached_margin(v: &Value) -> f32 {
    v["comfort_margin"].as_f64().unwrap_or(0.0) as f32
}

/// The XXH3 of a learned policy's weights as its checkpoint's manifest records it (`None`
/// for the fixed baselines and for checkpoints without one): a cached evaluation stands only
/// for the weights it evaluated, so a model retrained in the same directory is evaluated anew.
pub(super) fn weights_hash(p: &PolicySpec) -> Option<String> {
    let hash = |dir: &PathBuf| -> Option<String> {
        let m: Value = read_json(&dir.join("manifest.json")).ok()?;
        m["weights_xxh3"].as_str().map(str::to_string)
    };
    // An ensemble stands for all of its members' weights.
    std::iter::once(p.checkpoint.as_ref()?)
        .chain(&p.ensemble)
        .map(hash)
        .collect::<Option<Vec<_>>>()
        .map(|h| h.join("+"))
}

/// The weights a cached evaluation evaluated (`None`: a baseline, or an evaluation from
/// before the hash was recorded, which matches a checkpoint without one only).
pub(super) fn cached_weights(v: &Value) -> Option<&str> {
    v["weights_xxh3"].as_str()
}

/// Whether a cached evaluation's decisions were road-guarded (evaluations from before the
/// guard existed were not).
pub(super) fn cached_guard(v: &Value) -> bool {
    v["road_guard"].as_bool().unwrap_or(false)
}

/// One policy to evaluate.
pub(super) struct PolicySpec {
    /// Unique key, e.g. `imitation-pmp-seed-2`.
    pub(super) key: String,
    /// Row name in the tables, e.g. `Imitation (PMP)`.
    pub(super) row: String,
    /// `rule`, `reactive`, `human`, `imitation` or `ddqn`.
    pub(super) kind: &'static str,
    /// The grid the policy sees.
    pub(super) grid: GridMode,
    /// The training seed of a learned policy.
    pub(super) seed: Option<u64>,
    /// A learned policy's checkpoint (or imitation directory).
    pub(super) checkpoint: Option<PathBuf>,
    /// A DDQN's snapshots whose Q values are averaged with its checkpoint's (none: the
    /// checkpoint alone).
    pub(super) ensemble: Vec<PathBuf>,
    /// A DDQN's comfort margin for this evaluation (the study's, not the checkpoint's).
    pub(super) comfort_margin: Option<f32>,
    /// Whether a DDQN's decisions are guarded against leaving the road in this evaluation
    /// (the study's, not the checkpoint's).
    pub(super) road_guard: Option<bool>,
}

/// Every policy the study evaluates, in the report's order.
pub(super) fn policy_list(
    args: &ReproduceArgs,
    ddqn: &[Run],
    paper_setup: &[Run],
) -> Vec<PolicySpec> {
    let fixed = |key: &str, row: &str, kind: &'static str| PolicySpec {
        key: key.into(),
        row: row.into(),
        kind,
        grid: GridMode::PMP,
        seed: None,
        checkpoint: None,
        ensemble: Vec::new(),
        comfort_margin: None,
        road_guard: None,
    };
    let mut v = vec![
        fixed("rule", "Rule based", "rule"),
        fixed("reactive", "Reactive planner", "reactive"),
        fixed("human", "Human (logged)", "human"),
        fixed("follower", "Car-follower (ego state)", "follower"),
    ];
    for mode in [GridMode::P, GridMode::PP, GridMode::PMP] {
        for seed in 1..=args.seeds {
            v.push(PolicySpec {
                key: format!("imitation-{mode}-seed-{seed}"),
                row: format!("Imitation ({})", mode.to_string().to_uppercase()),
                kind: "imitation",
                grid: mode,
                seed: Some(seed),
                checkpoint: Some(imitation_dir(args, mode, seed)),
                ensemble: Vec::new(),
                comfort_margin: None,
                road_guard: None,
            });
        }
    }
    // The study's DDQN runs `list`, keyed `{stem}-seed-{seed}`, deciding with `margin` and
    // `guard`, with their snapshots when `snapshots`: PMP-DRL, then the same runs by the plain
    // argmax (what the comfort tie-break buys), without the road guard (what the guard buys at
    // decision time) and by their last checkpoint alone (what the snapshots buy), then the
    // paper set-up.
    let ddqn_rows = |v: &mut Vec<PolicySpec>,
                     list: &[Run],
                     stem: &str,
                     row: &str,
                     (margin, guard, snapshots): (f32, bool, bool)| {
        v.extend(list.iter().map(|(seed, ck, ensemble)| PolicySpec {
            key: format!("{stem}-seed-{seed}"),
            row: row.into(),
            kind: "ddqn",
            grid: GridMode::PMP,
            seed: Some(*seed),
            checkpoint: Some(ck.clone()),
            ensemble: if snapshots { ensemble.clone() } else { Vec::new() },
            comfort_margin: Some(margin),
            road_guard: Some(guard),
        }));
    };
    let (margin, guard) = (args.ddqn.comfort_margin, args.ddqn.road_guard);
    ddqn_rows(&mut v, ddqn, "ddqn", "PMP-DRL", (margin, guard, true));
    // One planner of every seed's run: the mean Q values of their last checkpoints.
    if let [(_, first, _), rest @ ..] = ddqn
        && !rest.is_empty()
    {
        v.push(PolicySpec {
            key: "ddqn-ensemble".into(),
            row: ENSEMBLE_ROW.into(),
            kind: "ddqn",
            grid: GridMode::PMP,
            seed: None,
            checkpoint: Some(first.clone()),
            ensemble: rest.iter().map(|(_, ck, _)| ck.clone()).collect(),
            comfort_margin: Some(margin),
            road_guard: Some(guard),
        });
    }
    if margin > 0.0 {
        ddqn_rows(&mut v, ddqn, "ddqn-argmax", ARGMAX_ROW, (0.0, guard, true));
    }
    if guard {
        ddqn_rows(&mut v, ddqn, "ddqn-unguarded", UNGUARDED_ROW, (margin, false, true));
    }
    if ddqn.iter().any(|(_, _, e)| !e.is_empty()) {
        ddqn_rows(&mut v, ddqn, "ddqn-single", SINGLE_ROW, (margin, guard, false));
    }
    ddqn_rows(&mut v, paper_setup, "ddqn-paper-setup", PAPER_SETUP_ROW, (0.0, false, false));
    v
}

/// The report's row of the ablation with the paper's state and target.
pub const PAPER_SETUP_ROW: &str = "PMP-DRL (paper set-up)";

/// The report's row of the study's DDQN checkpoints deciding by the plain argmax.
pub const ARGMAX_ROW: &str = "PMP-DRL (plain argmax)";

/// The report's row of one planner made of every seed's run: greedy on the mean Q values of
/// their last checkpoints, deciding as PMP-DRL does.
pub const ENSEMBLE_ROW: &str = "PMP-DRL (ensemble of the seeds)";

/// The report's row of the study's DDQN runs deciding by their last checkpoint alone (beside
/// PMP-DRL's snapshot ensemble).
pub const SINGLE_ROW: &str = "PMP-DRL (last checkpoint only)";

/// The report's row of the study's DDQN checkpoints deciding without the road guard.
pub const UNGUARDED_ROW: &str = "PMP-DRL (no road guard)";

fn evaluate_one(
    args: &ReproduceArgs,
    p: &PolicySpec,
    dataset: &str,
    provenance: &str,
    sc: &Arc<Scenario>,
    eps: &[u32],
) -> anyhow::Result<Value> {
    let env = EnvConfig { mode: p.grid, ..EnvConfig::default() };
    let policy = Named::load(p.kind, p.checkpoint.as_deref())?
        .with_ensemble(&p.ensemble)?
        .with_comfort_margin(p.comfort_margin)
        .with_road_guard(p.road_guard);
    let pb = Progress::new(eps.len() as u64, &format!("{} on {dataset}", p.key));
    let t = Instant::now();
    let acc =
        evaluate_batched_with_progress(sc, &env, eps, |k| policy.make_lanes(k), &|| pb.inc(1))?;
    pb.finish();
    let m = acc.finish();
    let subsets = metrics_json(&acc, args.resamples, 1);
    println!(
        "  {:<24} {:<22} uncomfortable {:5.1} %  near collision {:5.1} %  off road {:5.1} %  ({:.1} s)",
        p.key,
        dataset,
        m.all.uncomfortable_pct,
        m.all.near_collision_pct,
        m.all.off_road_pct,
        t.elapsed().as_secs_f64()
    );
    Ok(json!({
        "dataset": dataset,
        "window": sc.ds.name,
        "data": provenance,
        "key": p.key,
        "policy": p.row,
        "kind": p.kind,
        "grid": p.grid.to_string(),
        "seed": p.seed,
        "checkpoint": p.checkpoint,
        "ensemble": p.ensemble,
        "comfort_margin": p.comfort_margin,
        "road_guard": p.road_guard,
        "episodes": eps.len(),
        "metrics": subsets,
    }))
}
