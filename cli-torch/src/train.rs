//! `pmp train …`, `pmp eval predictor`, `pmp local`: the learning commands.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use pmp_cli::args::{
    DataArgs, EvalEncoderArgs, EvalPredictorArgs, ImitationArgs, LocalArgs, PredictorArgs,
};
use pmp_cli::progress::Progress;
use pmp_common::action::ActionConfig;
use pmp_common::env::Scenario;
use pmp_common::grid::GridMode;
use pmp_common::labels::LabelConfig;
use pmp_common::ngsim::Dataset;
use pmp_common::predict::{ConstantVelocity, PredictionCache, Predictor};
use pmp_learner::local::{self, EncoderSource, LocalConfig};
use pmp_model::imitation::{self, ImitationConfig, ImitationModel, LabelSource};
use pmp_model::mnn::{self, MnnConfig, MnnModel};

/// A scenario source over `data`'s files, parsing as `--lenient` says.
pub fn data_source(
    data: &DataArgs,
    predictor: Option<PathBuf>,
    cache: PathBuf,
) -> pmp_model::data::DataSource {
    pmp_model::data::DataSource::new(data.files(), predictor, cache).lenient(data.lenient)
}

/// `pmp eval encoder`: the linear probe of an imitation network's encoder.
pub fn eval_encoder(args: &EvalEncoderArgs) -> anyhow::Result<()> {
    let model = ImitationModel::load(&args.model)?;
    let src = &args.source;
    let sc = scenario(src.data.load()?, src.predictor.as_deref(), &src.cache)?;
    let report = imitation::probe(&model, &sc, args.samples, args.seed)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

/// Trains the MNN predictor and writes its checkpoint and report.
pub fn train_predictor(args: &PredictorArgs) -> anyhow::Result<PathBuf> {
    let ds = args.data.load()?;
    let mut cfg = MnnConfig { seed: args.seed, ..MnnConfig::default() };
    if let Some(e) = args.epochs {
        cfg.epochs = e;
    }
    let pb = Progress::new(cfg.epochs as u64, "predictor");
    let (model, report) = mnn::train(&cfg, std::slice::from_ref(&ds), &mut |p| {
        pb.set_position(p.epoch as u64);
        pb.set_message(format!("batch {}/{} loss {:.4}", p.batch, p.batches, p.loss));
    })?;
    pb.finish();
    let path = model.save(&args.out, &report)?;
    match &report.validation {
        Some(v) => println!("{v}"),
        None => println!("(no held-out vehicles to validate on)"),
    }
    println!(
        "predictor checkpoint: {}  (report: {})",
        path.display(),
        path.join("report.json").display()
    );
    Ok(path)
}

/// `pmp eval predictor`: MNN against constant velocity at 1, 2 and 3 s.
pub fn eval_predictor(args: &EvalPredictorArgs) -> anyhow::Result<()> {
    let model = MnnModel::load(&args.model)?;
    let ds = args.data.load()?;
    let report = mnn::evaluate(&model, &ds, None)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("{report}");
    }
    Ok(())
}

/// The predictor of a run: the MNN checkpoint if given, else constant velocity.
fn predictor(path: Option<&Path>) -> anyhow::Result<Box<dyn Predictor>> {
    Ok(match path {
        Some(p) => Box::new(
            MnnModel::load(p)
                .with_context(|| format!("loading predictor {}", p.display()))?
                .predictor()?,
        ),
        None => Box::new(ConstantVelocity::default()),
    })
}

/// A scenario with cached predictions.
pub fn scenario(
    ds: Dataset,
    predictor_path: Option<&Path>,
    cache: &Path,
) -> anyhow::Result<Scenario> {
    let p = predictor(predictor_path)?;
    std::fs::create_dir_all(cache).with_context(|| format!("creating {}", cache.display()))?;
    let t = std::time::Instant::now();
    let preds = PredictionCache::load_or_build(cache, &ds, p.as_ref())?;
    eprintln!(
        "predictions ({}) for {} rows ready in {:.1} s",
        p.id(),
        preds.len(),
        t.elapsed().as_secs_f64()
    );
    Ok(Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())?)
}

/// Trains the imitation network.
pub fn train_imitation(args: &ImitationArgs) -> anyhow::Result<PathBuf> {
    let grid: GridMode = args.grid.parse()?;
    let labels: LabelSource = args.labels.parse()?;
    let sc = scenario(args.data.load()?, args.predictor.as_deref(), &args.cache)?;
    let mut cfg = ImitationConfig { seed: args.seed, ..ImitationConfig::default() };
    cfg.grid_mode = grid;
    cfg.label_source = labels;
    if let Some(e) = args.epochs {
        cfg.epochs = e;
    }
    let (train, val) = imitation::prepare(&cfg, &[&sc])?;
    eprintln!("imitation samples: {} training, {} held-out", train.len(), val.len());
    let (model, report) = fit_imitation(&cfg, &train, &val, "imitation")?;
    let path = model.save(&args.out, &report)?;
    println!("{}", imitation::confusion_table(&report));
    println!(
        "imitation checkpoint: {}  (report: {})",
        path.display(),
        path.join("report.json").display()
    );
    Ok(path)
}

/// Trains an imitation network on prepared samples behind a progress bar labelled `what`.
pub fn fit_imitation(
    cfg: &ImitationConfig,
    train: &imitation::SampleSet,
    val: &imitation::SampleSet,
    what: &str,
) -> anyhow::Result<(ImitationModel, imitation::ImitationReport)> {
    let pb = Progress::new(cfg.epochs as u64, what);
    let out = imitation::train(cfg, train, val, &mut |p| {
        if let imitation::TrainProgress::Batch { epoch, batch, batches, loss, .. } = p {
            pb.set_position(*epoch as u64);
            pb.set_message(format!("batch {batch}/{batches} loss {loss:.4}"));
        }
    })?;
    pb.finish();
    Ok(out)
}

/// `pmp local`: the single-process DDQN trainer (actors, replay and learner on threads).
pub fn run_local(args: &LocalArgs) -> anyhow::Result<PathBuf> {
    let sc = Arc::new(scenario(args.data.load()?, args.predictor.as_deref(), &args.cache)?);
    let sc_data = sc.ds.clone();
    let mut cfg = LocalConfig {
        actors: args.actors,
        max_env_steps: Some(args.env_steps),
        ..LocalConfig::default()
    };
    cfg.ddqn.seed = args.seed;
    cfg.ddqn.epsilon.decay_steps = args.epsilon_decay_steps;
    cfg.ddqn.min_replay = args.min_replay;
    let encoder = match &args.imitation {
        Some(p) => EncoderSource::Checkpoint(p.clone()),
        None => EncoderSource::Random { seed: args.seed },
    };
    let tb_dir = args.tensorboard.clone().unwrap_or_else(|| {
        args.out.parent().unwrap_or(std::path::Path::new(".")).join("tensorboard")
    });
    let mut tb = pmp_learner::tensorboard::EventWriter::create(&tb_dir)
        .map_err(|e| eprintln!("no TensorBoard events in {}: {e}", tb_dir.display()))
        .ok();
    let pb = Progress::new(args.env_steps, "ddqn");
    let report = local::run(&cfg, sc, encoder, &mut |p| {
        pb.set_position(p.env_steps);
        pb.set_message(format!("{} updates", p.updates));
        if let Some(w) = tb.as_mut() {
            let scalars = local_scalars(p);
            let values: Vec<(&str, f64)> = scalars.iter().map(|(t, v)| (*t, *v)).collect();
            if let Err(e) = w.scalars(p.updates as i64, &values) {
                eprintln!("TensorBoard events stopped: {e}");
                tb = None;
            }
        }
    })?;
    pb.finish();
    if tb.is_some() {
        println!("TensorBoard events: {}", tb_dir.display());
    }
    let data = vec![pmp_model::checkpoint::DataFingerprint::of(&sc_data)];
    let path = report.ddqn.save(&args.out, data, serde_json::to_value(&report.stats)?)?;
    print_local_stats(&report.stats);
    println!("ddqn checkpoint: {}", path.display());
    Ok(path)
}

/// The in-process trainer's progress as TensorBoard scalars (the learner service's tags where
/// the quantity is the same).
fn local_scalars(p: &local::LocalProgress) -> Vec<(&'static str, f64)> {
    let mut v = vec![
        ("system/updates_per_s", p.updates_per_s),
        ("system/env_steps_per_s", p.steps_per_s),
        ("system/env_steps", p.env_steps as f64),
        ("system/episodes", p.episodes as f64),
        ("system/replay_size", p.replay_size as f64),
        ("system/policy_lag", p.policy_lag.mean),
    ];
    if let Some(l) = &p.loss {
        v.push(("train/loss", l.mean_loss));
        v.push(("train/mean_q", l.mean_q));
    }
    if let Some(r) = &p.returns {
        v.push(("train/mean_return", r.mean_return));
        v.push(("train/r_dis", r.terms[0]));
        v.push(("train/r_imit", r.terms[1]));
        v.push(("train/r_off_road", r.terms[2]));
    }
    if !p.epsilon.is_empty() {
        v.push(("train/epsilon", p.epsilon.iter().sum::<f64>() / p.epsilon.len() as f64));
    }
    v
}

/// Prints a trainer run's throughput, loss and return by window, exploration and policy lag.
pub fn print_local_stats(s: &local::LocalStats) {
    println!(
        "collected {} env steps ({:.0}/s), {} transitions kept ({} cruise dropped), {} updates ({:.0}/s), {} episodes, in {:.1} s",
        s.env_steps,
        s.steps_per_s,
        s.transitions,
        s.cruise_dropped,
        s.updates,
        s.updates_per_s,
        s.episodes,
        s.elapsed_s
    );
    println!(
        "policy lag: mean {:.1} updates, max {}; replay {} items",
        s.policy_lag.mean, s.policy_lag.max, s.replay_size
    );
    println!("{:>12} {:>12} {:>10}", "update", "mean loss", "mean Q");
    for w in &s.loss_windows {
        println!("{:>12} {:>12.4} {:>10.3}", w.end_update, w.mean_loss, w.mean_q);
    }
    println!("{:>12} {:>10} {:>12}", "env steps", "episodes", "mean return");
    for w in &s.return_windows {
        println!("{:>12} {:>10} {:>12.2}", w.end_env_steps, w.episodes, w.mean_return);
    }
}
