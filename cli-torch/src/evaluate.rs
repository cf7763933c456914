//! `pmp evaluate`: one policy driven greedily on every episode of a window (in parallel, with a
//! progress bar), reported with the paper's metrics for consensus and conflict steps, each with
//! a bootstrap confidence interval over episodes.

use std::sync::Arc;

use anyhow::bail;
use pmp_cli::progress::Progress;
use pmp_common::env::EnvConfig;
use pmp_common::evaluate::evaluate_batched_with_progress;
use pmp_common::grid::GridMode;
use pmp_common::metrics::{MetricsAccumulator, Stat, Subset, bootstrap_ci};
use pmp_model::data::DatasetName;

use super::policies::Named;
use pmp_cli::args::EvaluateArgs;

/// `count` episodes of `all`, evenly spread (all of them when `count` is 0 or not smaller).
pub fn spread(all: &[u32], count: usize) -> Vec<u32> {
    if count == 0 || count >= all.len() {
        return all.to_vec();
    }
    let step = all.len() as f64 / count as f64;
    (0..count).map(|i| all[(i as f64 * step) as usize]).collect()
}

/// The paper's metrics of an evaluation as JSON: for `consensus`, `conflict` and `all`
/// steps, `steps`, `mean_reward`, `detail` (per-step means of Algorithm 2's terms and of the
/// ego against its recorded vehicle, [`pmp_common::metrics::Detail`]), and `avg_accel`, `uncomfortable_pct`,
/// `near_collision_pct`, `off_road_pct`, each `{value, ci95: [lo, hi]}` with a bootstrap
/// interval over episodes (`resamples` draws seeded by `seed`).
pub fn metrics_json(acc: &MetricsAccumulator, resamples: usize, seed: u64) -> serde_json::Value {
    let m = acc.finish();
    let eps = acc.episodes();
    let mut subsets = serde_json::Map::new();
    for (key, subset, set) in [
        ("consensus", Subset::Consensus, m.consensus),
        ("conflict", Subset::Conflict, m.conflict),
        ("all", Subset::All, m.all),
    ] {
        let mut o = serde_json::Map::new();
        o.insert("steps".into(), serde_json::json!(set.steps));
        o.insert("mean_reward".into(), serde_json::json!(set.mean_reward));
        o.insert("detail".into(), serde_json::json!(set.detail));
        for (name, stat) in [
            ("avg_accel", Stat::AvgAccel),
            ("uncomfortable_pct", Stat::UncomfortablePct),
            ("near_collision_pct", Stat::NearCollisionPct),
            ("off_road_pct", Stat::OffRoadPct),
        ] {
            let (lo, hi) = bootstrap_ci(eps, stat, subset, resamples, seed, 0.95);
            o.insert(name.into(), serde_json::json!({ "value": stat.of(&set), "ci95": [lo, hi] }));
        }
        subsets.insert(key.into(), serde_json::Value::Object(o));
    }
    serde_json::Value::Object(subsets)
}

/// One JSON line per evaluated episode, worst reward per step first. `episodes` are the track
/// indices in the order evaluated (the accumulator keeps its episodes in that order).
fn write_episodes(
    path: &std::path::Path,
    sc: &pmp_common::env::Scenario,
    episodes: &[u32],
    acc: &MetricsAccumulator,
) -> anyhow::Result<()> {
    use anyhow::Context;
    use std::io::Write;
    let per = acc.episodes();
    anyhow::ensure!(
        per.len() == episodes.len(),
        "{} episodes evaluated but {} recorded (an episode without steps?)",
        episodes.len(),
        per.len()
    );
    let mut rows: Vec<(f64, serde_json::Value)> = episodes
        .iter()
        .zip(per)
        .map(|(&ep, m)| {
            let c = m.subset(Subset::All);
            let n = c.steps.max(1) as f64;
            let d = c.detail_sum;
            let row = serde_json::json!({
                "vehicle": sc.ds.tracks[ep as usize].vehicle,
                "steps": c.steps,
                "off_road_steps": c.off_road,
                "jerk_steps": c.jerks,
                "near_collision_steps": c.near_collisions,
                "near_collision_rear_steps": (d.near_collision_rear_pct / 100.0).round() as u64,
                "mean_reward": c.reward_sum / n,
                "r_dis": d.r_dis / n,
                "r_imit": d.r_imit / n,
                "r_off_road": d.r_off_road / n,
                "log_gap_m": d.log_gap_m / n,
                "lateral_gap_m": d.lateral_gap_m / n,
                "longitudinal_gap_m": d.longitudinal_gap_m / n,
            });
            (c.reward_sum / n, row)
        })
        .collect();
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    for (_, row) in rows {
        writeln!(w, "{row}").with_context(|| format!("writing {}", path.display()))?;
    }
    w.flush().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Runs the evaluation.
pub fn run(args: &EvaluateArgs) -> anyhow::Result<()> {
    let policy = Named::load(&args.policy, args.checkpoint.as_deref())?
        .with_ensemble(&args.ensemble)?
        .with_comfort_margin(args.comfort_margin)
        .with_road_guard(args.road_guard);
    let mut env = EnvConfig::default();
    env.mode = match (&args.grid, policy.grid_mode()) {
        (Some(g), trained) => {
            let g: GridMode = g.parse()?;
            if let Some(t) = trained
                && t != g
            {
                bail!("--grid {g} differs from the imitation checkpoint's grid mode {t}");
            }
            g
        }
        (None, Some(t)) => t,
        (None, None) => GridMode::PMP,
    };
    let split = match args.split.as_str() {
        "all" => String::new(),
        "train" => "@train".into(),
        "test" => "@test".into(),
        other => bail!("--split {other}: expected all, train or test"),
    };
    let name = DatasetName::parse(&format!(
        "{}{split}",
        args.source.data.window.as_deref().unwrap_or("default")
    ))?;
    let source = super::serve::source(&args.source);
    let sc = source.scenario(&name)?;
    let all = name.episodes(&sc);
    let episodes = spread(&all, args.episodes);
    if episodes.is_empty() {
        bail!("no episodes to evaluate in {} ({})", sc.ds.name, args.split);
    }
    let pb = if args.json {
        Progress::hidden()
    } else {
        Progress::new(episodes.len() as u64, "evaluate")
    };
    let t0 = std::time::Instant::now();
    let acc = evaluate_batched_with_progress(
        &Arc::clone(&sc),
        &env,
        &episodes,
        |lanes| policy.make_lanes(lanes),
        &|| pb.inc(1),
    )?;
    pb.finish();
    if let Some(path) = &args.episodes_out {
        write_episodes(path, &sc, &episodes, &acc)?;
    }
    let subsets = metrics_json(&acc, args.resamples, args.seed);
    let report = serde_json::json!({
        "policy": args.policy,
        "checkpoint": args.checkpoint,
        "ensemble": args.ensemble,
        "window": sc.ds.name,
        "split": args.split,
        "grid": env.mode.to_string(),
        "predictor": args.source.predictor,
        "episodes": episodes.len(),
        "episodes_available": all.len(),
        "seconds": t0.elapsed().as_secs_f64(),
        "seed": args.seed,
        "metrics": subsets,
    });
    if args.json {
        println!("{report}");
        return Ok(());
    }
    println!(
        "{} on {} ({} split: {} of {} episodes), grid {}, predictor {}, {:.1} s",
        args.policy,
        sc.ds.name,
        args.split,
        episodes.len(),
        all.len(),
        env.mode,
        args.source
            .predictor
            .as_ref()
            .map_or_else(|| "constant velocity".to_string(), |p| p.display().to_string()),
        t0.elapsed().as_secs_f64()
    );
    println!(
        "{:<10} {:>8}  {:>26}  {:>24}  {:>24}  {:>18}",
        "",
        "steps",
        "avg accel m/s² [95% CI]",
        "uncomfortable % [CI]",
        "near collision % [CI]",
        "off road % [CI]"
    );
    for key in ["consensus", "conflict", "all"] {
        let v = &report["metrics"][key];
        let cell = |k: &str, d: usize| {
            let x = &v[k];
            format!(
                "{:.d$} [{:.d$}, {:.d$}]",
                x["value"].as_f64().unwrap_or(f64::NAN),
                x["ci95"][0].as_f64().unwrap_or(f64::NAN),
                x["ci95"][1].as_f64().unwrap_or(f64::NAN),
            )
        };
        println!(
            "{:<10} {:>8}  {:>26}  {:>24}  {:>24}  {:>18}",
            key,
            v["steps"],
            cell("avg_accel", 3),
            cell("uncomfortable_pct", 1),
            cell("near_collision_pct", 1),
            cell("off_road_pct", 1)
        );
    }
    println!(
        "{:<10} {:>10} {:>10} {:>12} {:>10} {:>22} {:>24} {:>14} {:>14} {:>18}",
        "",
        "reward",
        "r_dis",
        "r_imit",
        "r_off_road",
        "from recorded (m)",
        "speed − recorded (m/s)",
        "jerk lateral %",
        "jerk long. %",
        "near coll. rear %"
    );
    for key in ["consensus", "conflict", "all"] {
        let v = &report["metrics"][key];
        let g = |k: &str| v["detail"][k].as_f64().unwrap_or(f64::NAN);
        println!(
            "{:<10} {:>10.3} {:>10.3} {:>12.3} {:>10.3} {:>22.2} {:>24.2} {:>14.1} {:>14.1} {:>18.1}",
            key,
            v["mean_reward"].as_f64().unwrap_or(f64::NAN),
            g("r_dis"),
            g("r_imit"),
            g("r_off_road"),
            g("log_gap_m"),
            g("speed_diff"),
            g("jerk_lateral_pct"),
            g("jerk_longitudinal_pct"),
            g("near_collision_rear_pct")
        );
    }
    Ok(())
}
