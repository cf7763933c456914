//! `pmp demo`: the main job on the embedded default (the real US-101 excerpt shipped in
//! `data/ngsim`): data summary, decision labels, the logged drivers' near collisions,
//! constant-velocity predictions cached on disk, and the non-learned policies driving every
//! episode, with the paper's metrics. Writes `report.json` into the output directory.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use pmp_common::action::{Action, ActionConfig};
use pmp_common::env::{EnvConfig, Scenario, VecEnv};
use pmp_common::evaluate::{evaluate_policy, human_near_collision};
use pmp_common::labels::LabelConfig;
use pmp_common::metrics::{Metrics, table};
use pmp_common::ngsim::{self, ParseOptions, stats};
use pmp_common::policy::{HumanDecisions, Reactive, RuleBased};
use pmp_common::predict::{ConstantVelocity, PredictionCache, rmse_by_horizon};
use pmp_common::reward::RewardConfig;

/// Arguments of `pmp demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Directory for the run's outputs (report, prediction cache).
    #[arg(long, env = "PMP_OUT", default_value = "runs/default")]
    pub out: PathBuf,
    /// NGSIM data to run on (one window); defaults to the embedded real US-101 excerpt.
    #[arg(long, env = "PMP_DATA", value_delimiter = ',')]
    pub data: Vec<PathBuf>,
}

/// Runs the demo.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let files = if args.data.is_empty() { vec![crate::embedded_data()] } else { args.data.clone() };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let t0 = Instant::now();
    let (ds, report) = ngsim::load_one(&files, &ParseOptions::default())?;
    let summary = stats::summarize(&ds);
    println!(
        "== data: {} ({} rows, {} vehicles, {:.0} s) from {}",
        ds.name,
        summary.rows,
        summary.vehicles,
        summary.duration_s,
        files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", ")
    );
    let v = &summary.velocity;
    println!(
        "   velocity m/s: mean {:.3}  std {:.3}  p25 {:.3}  p50 {:.3}  p75 {:.3}",
        v.mean, v.std, v.p25, v.p50, v.p75
    );

    let input =
        super::data::Input { files: files.clone(), window: None, location: None, lenient: false };
    println!("\n== decision labels");
    super::data::labels(&input, false)?;

    let labels_cfg = LabelConfig::default();
    let actions = ActionConfig::default();
    let hnc = human_near_collision(&ds, &labels_cfg, &actions, &RewardConfig::default());
    println!(
        "\n== logged drivers: near collision {:.3}% of consensus steps, {:.3}% of conflict steps",
        hnc.consensus_pct, hnc.conflict_pct
    );

    let cache_dir = args.out.join("cache");
    std::fs::create_dir_all(&cache_dir)?;
    let predictor = ConstantVelocity::default();
    let t = Instant::now();
    let preds = PredictionCache::load_or_build(&cache_dir, &ds, &predictor)?;
    let rmse = rmse_by_horizon(&ds, &preds, &[10, 20, 30]);
    println!(
        "\n== predictions: constant velocity for {} (vehicle, frame) pairs in {:.2} s; RMSE 1/2/3 s = {:.2} / {:.2} / {:.2} m",
        preds.len(),
        t.elapsed().as_secs_f64(),
        rmse[0],
        rmse[1],
        rmse[2]
    );

    let scenario = Arc::new(Scenario::new(ds, preds, &labels_cfg, &actions)?);
    let cfg = EnvConfig::default();
    let mut rows: Vec<(String, Metrics)> = Vec::new();
    let t = Instant::now();
    rows.push(("Rule based".into(), evaluate_policy(&scenario, &cfg, || RuleBased)?.finish()));
    rows.push((
        "Reactive planner".into(),
        evaluate_policy(&scenario, &cfg, Reactive::default)?.finish(),
    ));
    rows.push((
        "Human decisions".into(),
        evaluate_policy(&scenario, &cfg, || HumanDecisions)?.finish(),
    ));
    let steps: u64 = rows.iter().map(|r| r.1.all.steps).sum();
    println!(
        "\n== policies on every episode ({} episodes, {} steps in {:.2} s)",
        rows[0].1.episodes,
        steps,
        t.elapsed().as_secs_f64()
    );
    print!("{}", table(&rows));

    // Environment throughput on one core, PMP grids, no network.
    let mut venv = VecEnv::new(Arc::clone(&scenario), cfg.clone(), 32, 1)?;
    let mut out = Vec::new();
    let acts = vec![Action::CRUISE; venv.len()];
    let t = Instant::now();
    let mut n = 0u64;
    while t.elapsed().as_secs_f64() < 1.0 {
        venv.step(&acts, &mut out)?;
        n += venv.len() as u64;
    }
    let sps = n as f64 / t.elapsed().as_secs_f64();
    println!("\n== environment: {sps:.0} steps/s on one core (PMP grid built every step)");

    let report_path = args.out.join("report.json");
    let json = serde_json::json!({
        "data": files,
        "window": summary,
        "parse": report,
        "human_near_collision": hnc,
        "prediction_rmse_m": { "1s": rmse[0], "2s": rmse[1], "3s": rmse[2] },
        "policies": rows.iter().map(|(n, m)| serde_json::json!({ "policy": n, "metrics": m })).collect::<Vec<_>>(),
        "env_steps_per_s": sps,
    });
    std::fs::write(&report_path, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", report_path.display()))?;
    let status = crate::torch_process(["doctor"])?.status()?;
    anyhow::ensure!(status.success(), "pmp-torch doctor failed");
    println!("\nreport: {}   (total {:.1} s)", report_path.display(), t0.elapsed().as_secs_f64());
    Ok(())
}
