//! `pmp pipeline`: the whole learning job in one process on one window: MNN predictor →
//! prediction cache → imitation network → DDQN (single-process trainer), then every policy
//! evaluated with the paper's metrics. `make run` runs it on the embedded default.

use std::sync::{Arc, Mutex};

use pmp_common::env::EnvConfig;
use pmp_common::evaluate::{evaluate_batched_with_progress, evaluate_policy_on};
use pmp_common::metrics::{Metrics, table};
use pmp_common::policy::{Follower, Reactive, RuleBased};
use pmp_model::ddqn::{Ddqn, GreedyBatch};
use pmp_model::imitation::ImitationModel;

use super::policies::SharedImitation;
use super::train;
use pmp_cli::args::{ImitationArgs, LocalArgs, PipelineArgs, PredictorArgs};

/// Runs the pipeline.
pub fn run(args: &PipelineArgs) -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    let cache = args.out.join("cache");
    println!("== 1/4 predictor (Memory Neuron Network)");
    let predictor = train::train_predictor(&PredictorArgs {
        data: args.data.clone(),
        out: args.out.join("predictor"),
        epochs: Some(args.predictor_epochs),
        seed: args.seed,
    })?;
    println!("\n== 2/4 imitation network (PMP grids, rule-based labels)");
    let imitation = train::train_imitation(&ImitationArgs {
        data: args.data.clone(),
        predictor: Some(predictor.clone()),
        grid: "pmp".into(),
        labels: "rule".into(),
        out: args.out.join("imitation"),
        epochs: Some(args.imitation_epochs),
        seed: args.seed,
        cache: cache.clone(),
    })?;
    println!("\n== 3/4 double DQN (single-process trainer, frozen imitation encoder)");
    let ddqn_dir = train::run_local(&LocalArgs {
        data: args.data.clone(),
        imitation: Some(imitation.clone()),
        predictor: Some(predictor.clone()),
        actors: 2,
        env_steps: args.env_steps,
        epsilon_decay_steps: pmp_cli::args::EPSILON_DECAY_STEPS,
        min_replay: pmp_cli::args::MIN_REPLAY,
        out: args.out.join("ddqn"),
        tensorboard: Some(args.out.join("tensorboard")),
        cache: cache.clone(),
        seed: args.seed,
    })?;

    println!("\n== 4/4 evaluation");
    let sc = Arc::new(train::scenario(args.data.load()?, Some(&predictor), &cache)?);
    let cfg = EnvConfig::default();
    let all = sc.episodes();
    let step = (all.len() / args.eval_episodes.max(1)).max(1);
    let episodes: Vec<u32> = all.iter().copied().step_by(step).collect();
    let imitation_model = Arc::new(Mutex::new(ImitationModel::load(&imitation)?));
    let ddqn = Ddqn::load(&ddqn_dir)?;
    let ddqn_cfg = ddqn.config().clone();
    let ddqn = Arc::new(Mutex::new(ddqn.inference_network()?));
    let mut rows: Vec<(String, Metrics)> = Vec::new();
    rows.push((
        "Rule based".into(),
        evaluate_policy_on(&sc, &cfg, &episodes, || RuleBased)?.finish(),
    ));
    rows.push((
        "Reactive planner".into(),
        evaluate_policy_on(&sc, &cfg, &episodes, Reactive::default)?.finish(),
    ));
    rows.push((
        "Car-follower".into(),
        evaluate_policy_on(&sc, &cfg, &episodes, Follower::default)?.finish(),
    ));
    rows.push((
        "Imitation".into(),
        evaluate_batched_with_progress(
            &sc,
            &cfg,
            &episodes,
            |k| SharedImitation::new(&imitation_model, k),
            &|| {},
        )?
        .finish(),
    ));
    rows.push((
        "PMP-DRL (DDQN)".into(),
        evaluate_batched_with_progress(
            &sc,
            &cfg,
            &episodes,
            |k| GreedyBatch::for_config(&ddqn, &ddqn_cfg, k),
            &|| {},
        )?
        .finish(),
    ));
    println!(
        "{} of {} episodes of {} (the window the models were trained on: the embedded default has one)",
        episodes.len(),
        all.len(),
        sc.ds.name
    );
    print!("{}", table(&rows));
    let report = args.out.join("pipeline.json");
    let json = serde_json::json!({
        "window": sc.ds.name,
        "episodes": episodes.len(),
        "checkpoints": { "predictor": predictor, "imitation": imitation, "ddqn": ddqn_dir },
        "policies": rows.iter().map(|(n, m)| serde_json::json!({ "policy": n, "metrics": m })).collect::<Vec<_>>(),
    });
    std::fs::write(&report, serde_json::to_string_pretty(&json)?)?;
    println!(
        "\ncheckpoints: {}, {}, {}",
        predictor.display(),
        imitation.display(),
        ddqn_dir.display()
    );
    println!("report: {}   (pipeline {:.0} s)", report.display(), t0.elapsed().as_secs_f64());
    Ok(())
}
