//! The study's models before the DDQN: the MNN trajectory predictor and its RMSE on the test
//! windows (stage 3), the prediction caches (stage 4), and the imitation networks on P, PP and
//! PMP grids per seed with the linear probe of each PMP encoder (stage 5). Each reuses what an
//! earlier run of the same study left under `--out`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use pmp_common::env::Scenario;
use pmp_common::grid::GridMode;
use pmp_common::ngsim::Dataset;
use pmp_model::data::{DataSource, DatasetName};
use pmp_model::imitation::{self, ImitationConfig, ImitationModel};
use pmp_model::mnn::{self, MnnConfig, MnnModel};
use serde_json::{Value, json};

use super::super::train::fit_imitation;
use super::data::Windows;
use super::{Plan, ReproduceArgs, encoder_dir, imitation_dir};
use pmp_cli::progress::Progress;

/// Trains (or reuses) the predictor; returns its directory and its RMSE rows.
pub(super) fn predictor(
    args: &ReproduceArgs,
    plan: &Plan,
    windows: &Windows,
) -> anyhow::Result<(PathBuf, Vec<Value>)> {
    let predictor_dir = args.out.join("predictor");
    let predictor = if predictor_dir.join("report.json").exists() {
        println!("  reusing {}", predictor_dir.display());
        MnnModel::load(&predictor_dir)?
    } else {
        let cfg = MnnConfig { seed: 1, epochs: args.predictor_epochs, ..MnnConfig::default() };
        let train_sets: Vec<Dataset> = plan
            .train
            .iter()
            .map(|n| windows.dataset(n).cloned())
            .collect::<anyhow::Result<_>>()?;
        let pb = Progress::new(cfg.epochs as u64, "predictor epochs");
        let (model, report) = mnn::train(&cfg, &train_sets, &mut |p| {
            pb.set_position(p.epoch as u64);
            pb.set_message(format!("loss {:.4}", p.loss));
        })?;
        pb.finish();
        model.save(&predictor_dir, &report)?;
        model
    };
    let mut rmse = Vec::new();
    for n in &plan.test {
        let ds = windows.dataset(n)?;
        let r = mnn::evaluate(&predictor, ds, None)?;
        println!("  {}: MNN {:?} m, constant velocity {:?} m", ds.name, r.mnn_rmse_m, r.cv_rmse_m);
        rmse.push(json!({ "window": ds.name, "data": plan.provenance, "report": r }));
    }
    if let Some(ds) = &windows.excerpt {
        let r = mnn::evaluate(&predictor, ds, None)?;
        rmse.push(json!({ "window": ds.name, "data": "ngsim-excerpt", "report": r }));
    }
    Ok((predictor_dir, rmse))
}

/// Builds (or reuses) every prediction cache; returns the study's data source and the
/// excerpt's scenario.
pub(super) fn caches(
    args: &ReproduceArgs,
    plan: &Plan,
    predictor_dir: &std::path::Path,
) -> anyhow::Result<(Arc<DataSource>, Option<Arc<Scenario>>)> {
    let cache = args.out.join("cache");
    let source = Arc::new(
        DataSource::new(plan.files.clone(), Some(predictor_dir.to_path_buf()), cache.clone())
            .lenient(args.lenient),
    );
    for n in plan.train.iter().chain(&plan.test) {
        let t = Instant::now();
        let sc = source.scenario(&DatasetName::parse(n)?)?;
        println!("  {}: {} rows in {:.1} s", sc.ds.name, sc.ds.rows(), t.elapsed().as_secs_f64());
    }
    let excerpt_sc: Option<Arc<Scenario>> = match &plan.excerpt {
        Some(f) => {
            let s =
                DataSource::new(vec![f.clone()], Some(predictor_dir.to_path_buf()), cache.clone());
            Some(s.scenario(&DatasetName::parse("default")?)?)
        }
        None => None,
    };
    Ok((source, excerpt_sc))
}

/// Trains (or reuses) the imitation networks; returns their reports and the encoder probes.
pub(super) fn imitation_networks(
    args: &ReproduceArgs,
    plan: &Plan,
    source: &DataSource,
) -> anyhow::Result<(Vec<Value>, Vec<Value>)> {
    let train_scs: Vec<Arc<Scenario>> = plan
        .train
        .iter()
        .map(|n| source.scenario(&DatasetName::parse(n)?).map_err(anyhow::Error::from))
        .collect::<anyhow::Result<_>>()?;
    let refs: Vec<&Scenario> = train_scs.iter().map(|s| s.as_ref()).collect();
    // Trains the network of `cfg` into `dir`, or reads the report of one trained before.
    let fit_or_reuse = |dir: &Path, cfg: ImitationConfig, what: &str| {
        if dir.join("report.json").exists() {
            println!("  reusing {}", dir.display());
            return Ok(ImitationModel::load_report(dir)?);
        }
        let (train, val) = imitation::prepare(&cfg, &refs)?;
        let (model, report) = fit_imitation(&cfg, &train, &val, what)?;
        model.save(dir, &report)?;
        anyhow::Ok(report)
    };
    let config = |seed: u64, grid_mode: GridMode| ImitationConfig {
        seed,
        grid_mode,
        epochs: args.imitation_epochs,
        max_samples: Some(args.imitation_samples),
        max_val_samples: Some(args.imitation_samples / 4),
        ..ImitationConfig::default()
    };
    let mut imitation_reports = Vec::new();
    for mode in [GridMode::P, GridMode::PP, GridMode::PMP] {
        for seed in 1..=args.seeds {
            let dir = imitation_dir(args, mode, seed);
            let report =
                fit_or_reuse(&dir, config(seed, mode), &format!("imitation {mode} seed {seed}"))?;
            println!(
                "  {mode} seed {seed}: held-out accuracy lateral {:.3}, longitudinal {:.3}, joint {:.3}",
                report.lateral.accuracy, report.longitudinal.accuracy, report.joint_accuracy
            );
            imitation_reports.push(json!({
                "grid": mode.to_string(), "seed": seed,
                "lateral_accuracy": report.lateral.accuracy,
                "longitudinal_accuracy": report.longitudinal.accuracy,
                "joint_accuracy": report.joint_accuracy,
                "train_samples": report.train_samples, "val_samples": report.val_samples,
                "seconds": report.seconds,
            }));
        }
    }
    if args.encoder_training == "plain" {
        // The DDQN's encoders: PMP networks of the same seeds and samples, trained on every
        // sample in every epoch (no pruning, every cruise sample).
        for seed in 1..=args.seeds {
            let cfg = ImitationConfig {
                prune_correct: false,
                cruise_keep_every: 1,
                ..config(seed, GridMode::PMP)
            };
            let report =
                fit_or_reuse(&encoder_dir(args, seed), cfg, &format!("DDQN encoder seed {seed}"))?;
            println!(
                "  DDQN encoder (PMP, no pruning) seed {seed}: held-out accuracy lateral {:.3}, longitudinal {:.3}, joint {:.3}",
                report.lateral.accuracy, report.longitudinal.accuracy, report.joint_accuracy
            );
        }
    }
    drop(refs);
    drop(train_scs);
    // What the DDQN's frozen encoder carries: a linear probe of each seed's encoder (the PMP
    // imitation network's, or the plain one with `--encoder-training plain`) on the first
    // test window, which no imitation network trained on.
    let mut probes = Vec::new();
    if let Some(first_test) = plan.test.first() {
        let sc = source.scenario(&DatasetName::parse(first_test)?)?;
        for seed in 1..=args.seeds {
            let model = ImitationModel::load(&encoder_dir(args, seed))?;
            let r = imitation::probe(&model, &sc, 20_000, seed)?;
            if seed == 1 {
                print!("{}", r.table());
            }
            probes.push(json!({ "seed": seed, "report": r }));
        }
    }
    Ok((imitation_reports, probes))
}
