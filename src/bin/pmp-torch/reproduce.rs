//! `pmp reproduce`: the paper's whole study in one command, from raw NGSIM files or from the
//! embedded synthetic default, ending in a report in the paper's layout.
//!
//! ```text
//! data ─► label, velocity and human near-collision tables (every window)
//!      ─► MNN predictor on the training windows ─► RMSE by horizon on the test windows
//!      ─► prediction caches ─► imitation P / PP / PMP (one per seed)
//!      ─► DDQN curriculum per seed (`pmp local`: replay, learner, actors as processes;
//!         evaluated on the test windows after every phase)
//!      ─► every policy on the test windows (bootstrap 95 % intervals) ─► report.{json,md,html}
//! ```
//!
//! Every stage writes its result under `--out` before the next starts, and a rerun with the
//! same settings reuses what is there, so an interrupted study resumes where it stopped
//! (`plan.json` records the settings; other settings need another `--out`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use pmp_common::action::ActionConfig;
use pmp_common::env::{EnvConfig, Scenario};
use pmp_common::evaluate::{evaluate_policy_with_progress, human_near_collision};
use pmp_common::grid::GridMode;
use pmp_common::labels::{Distribution, LabelConfig, Labels};
use pmp_common::ngsim::{self, Dataset, Location, ParseOptions, WindowSpec, stats};
use pmp_common::reward::RewardConfig;
use pmp_common::synth::{SynthConfig, SynthFormat, calibrate};
use pmp_learner::coordinator::{CurriculumConfig, PhaseConfig};
use pmp_model::data::{DataSource, DatasetName};
use pmp_model::imitation::{self, ImitationConfig, ImitationModel};
use pmp_model::mnn::{self, MnnConfig, MnnModel};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::evaluate::{metrics_json, spread};
use crate::policies::{Boxed, Named};
use crate::progress::Progress;
use crate::train::{embedded_data, fit_imitation};

/// Arguments of `pmp reproduce`.
#[derive(Debug, Args)]
pub struct ReproduceArgs {
    /// Directory of NGSIM files (export CSV or research .txt, plain or .gz). With all six of
    /// the paper's windows it runs the paper's curriculum; otherwise it trains on the train
    /// split of every window found and tests on their held-out vehicles. Default: six
    /// synthetic windows mirroring the paper's (the report says so on every table).
    #[arg(long, env = "PMP_REPRODUCE_DATA")]
    pub data: Option<PathBuf>,
    /// Seeds of the ablation that trains the paper's set-up (grid-only state, one-step
    /// target: `--ego-state false --n-step 1`, every other option as given) beside the
    /// default; its row in the report is "PMP-DRL (paper set-up)". 0 leaves it out.
    #[arg(long, env = "PMP_PAPER_SETUP_SEEDS", default_value_t = 2)]
    pub paper_setup_seeds: u64,
    /// Skip malformed rows and drop vehicles with frame gaps in `--data` (each reported)
    /// instead of failing on the first: public NGSIM releases have a few such vehicles.
    #[arg(long, env = "PMP_LENIENT")]
    pub lenient: bool,
    /// Output directory: data, checkpoints, caches, figures and the report.
    #[arg(long, env = "PMP_OUT", default_value = "runs/reproduce")]
    pub out: PathBuf,
    /// Minutes of traffic per synthetic window.
    #[arg(long, env = "PMP_SYNTH_MINUTES", default_value_t = 3.0)]
    pub synth_minutes: f64,
    /// Training seeds (imitation and DDQN are trained once per seed). Default 5: one seed in
    /// five left the road on 15–30 % of the test steps in the checked-in study, which three
    /// seeds could miss.
    #[arg(long, env = "PMP_SEEDS", default_value_t = 5)]
    pub seeds: u64,
    /// Predictor (MNN) training epochs.
    #[arg(long, env = "PMP_PREDICTOR_EPOCHS", default_value_t = 8)]
    pub predictor_epochs: usize,
    /// Imitation training epochs.
    #[arg(long, env = "PMP_IMITATION_EPOCHS", default_value_t = 3)]
    pub imitation_epochs: usize,
    /// Imitation training samples at most (a seeded subset of all windows' samples).
    #[arg(long, env = "PMP_IMITATION_SAMPLES", default_value_t = 40_000)]
    pub imitation_samples: usize,
    /// DDQN updates per curriculum phase (40,000 over the four phases: where the held-out
    /// returns flatten, README "Learning").
    #[arg(long, env = "PMP_UPDATES_PER_PHASE", default_value_t = 10_000)]
    pub updates_per_phase: u64,
    /// Episodes driven per curriculum phase at most.
    #[arg(long, env = "PMP_MAX_EPISODES", default_value_t = 160)]
    pub max_episodes: usize,
    /// Actor processes of the DDQN runs.
    #[arg(long, env = "PMP_ACTORS", default_value_t = 2)]
    pub actors: usize,
    /// Episodes evaluated per test window and policy (evenly spread).
    #[arg(long, env = "PMP_EVAL_EPISODES", default_value_t = 60)]
    pub eval_episodes: usize,
    /// The DDQN's options, handed on to `pmp local`.
    #[command(flatten)]
    pub ddqn: crate::ddqn_args::DdqnArgs,
    /// Bootstrap resamples of the confidence intervals.
    #[arg(long, default_value_t = 1000)]
    pub resamples: usize,
    /// Leave out the section on the real NGSIM excerpt shipped with pmp (default data only).
    #[arg(long)]
    pub no_excerpt: bool,
}

/// What a study runs on and with which settings; `plan.json` under `--out`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// `synthetic` (the embedded default) or `ngsim` (files given with `--data`).
    pub provenance: String,
    /// One line on where the data came from.
    pub data_note: String,
    /// The NGSIM files of the study.
    pub files: Vec<PathBuf>,
    /// Curriculum phases, in order (dataset names).
    pub train: Vec<String>,
    /// Test datasets.
    pub test: Vec<String>,
    /// The synthetic congestion level of each window (synthetic studies only).
    pub congestion: Vec<(String, String)>,
    /// The real excerpt evaluated besides (synthetic studies only).
    pub excerpt: Option<PathBuf>,
    /// Seeds, epochs, budgets: every argument that changes a result.
    pub settings: Value,
}

/// The paper's six windows as the synthetic default mirrors them: (site, start HHMM, role),
/// each simulated with the traffic calibrated for it (`TrafficParams::for_window`). The
/// order is the paper's curriculum; the tests are the paper's two test windows.
const SYNTHETIC_WINDOWS: [(&str, u32, bool); 6] = [
    ("us-101", 750, true),
    ("i-80", 1715, true),
    ("i-80", 1600, true),
    ("us-101", 820, true),
    ("i-80", 1700, false),
    ("us-101", 805, false),
];

/// Prints a stage's header, and adds the time since the previous header to the study's
/// `timing.json` (seconds per stage, summed over every invocation, so a resumed study still
/// reports what it cost in all).
struct Stages {
    path: PathBuf,
    seconds: std::collections::BTreeMap<String, f64>,
    current: Option<(String, Instant)>,
}

impl Stages {
    fn new(out: &Path) -> Stages {
        let path = out.join("timing.json");
        let seconds = read_json(&path).unwrap_or_default();
        Stages { path, seconds, current: None }
    }

    fn step(&mut self, n: usize, total: usize, what: &str) -> anyhow::Result<()> {
        self.finish()?;
        println!("\n== {n}/{total} {what}");
        self.current = Some((format!("{n} {what}"), Instant::now()));
        Ok(())
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        if let Some((k, t)) = self.current.take() {
            *self.seconds.entry(k).or_default() += t.elapsed().as_secs_f64();
            write_json(&self.path, &self.seconds)?;
        }
        Ok(())
    }

    fn total(&self) -> f64 {
        self.seconds.values().sum()
    }
}

fn write_json(path: &Path, v: &impl Serialize) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(v)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Runs the study.
pub fn run(args: &ReproduceArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    if args.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    const STEPS: usize = 8;
    let mut stages = Stages::new(&args.out);

    stages.step(1, STEPS, "data")?;
    let plan = make_plan(args)?;
    let plan_path = args.out.join("plan.json");
    if plan_path.exists() {
        let old: Plan = read_json(&plan_path)?;
        if old != plan {
            bail!(
                "{} holds a study with other data or settings; choose another --out (or delete it)",
                args.out.display()
            );
        }
        println!("resuming the study in {} (finished stages are reused)", args.out.display());
    }
    write_json(&plan_path, &plan)?;
    println!("{}", plan.data_note);
    println!("curriculum: {}", plan.train.join(" → "));
    println!("test: {}", plan.test.join(", "));

    stages.step(2, STEPS, "label, velocity and near-collision tables")?;
    let windows: Vec<String> = {
        let mut w: Vec<String> = Vec::new();
        for n in plan.train.iter().chain(&plan.test) {
            let name = DatasetName::parse(n)?;
            let key = name.window.unwrap_or_else(|| "default".into());
            if !w.contains(&key) {
                w.push(key);
            }
        }
        w
    };
    let mut data_tables = Vec::new();
    let mut datasets: Vec<(String, Dataset)> = Vec::new();
    for w in &windows {
        let ds = load_window(&plan.files, w, args.lenient)?;
        data_tables.push(window_tables(&ds, &plan));
        println!("  {w}: {} rows, {} vehicles", ds.rows(), ds.tracks.len());
        datasets.push((w.clone(), ds));
    }
    let dataset = |name: &str| -> anyhow::Result<&Dataset> {
        let w = DatasetName::parse(name)?.window.unwrap_or_else(|| "default".into());
        datasets.iter().find(|d| d.0 == w).map(|d| &d.1).with_context(|| format!("window {w}"))
    };
    let excerpt_ds = match &plan.excerpt {
        Some(f) => Some(ngsim::load_one(std::slice::from_ref(f), &ParseOptions::default())?.0),
        None => None,
    };
    let excerpt_tables = excerpt_ds.as_ref().map(|ds| window_tables(ds, &plan));
    // The synthetic window named after the excerpt's, beside it.
    let synthetic_vs_real = match &excerpt_ds {
        Some(real) if plan.provenance == "synthetic" => {
            datasets.iter().find(|d| d.1.name == real.name).map(|(_, synth)| {
                let c = calibrate::compare(synth, real);
                println!(
                    "  {} synthetic against real: KS speed {:.3}, acceleration {:.3}, time headway {:.3}",
                    real.name, c.ks.speed, c.ks.accel, c.ks.time_headway
                );
                c
            })
        }
        _ => None,
    };

    stages.step(3, STEPS, "trajectory predictor (Memory Neuron Network)")?;
    let predictor_dir = args.out.join("predictor");
    let predictor = if predictor_dir.join("report.json").exists() {
        println!("  reusing {}", predictor_dir.display());
        MnnModel::load(&predictor_dir)?
    } else {
        let cfg = MnnConfig { seed: 1, epochs: args.predictor_epochs, ..MnnConfig::default() };
        let train_sets: Vec<Dataset> =
            plan.train.iter().map(|n| dataset(n).cloned()).collect::<anyhow::Result<_>>()?;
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
        let ds = dataset(n)?;
        let r = mnn::evaluate(&predictor, ds, None)?;
        println!("  {}: MNN {:?} m, constant velocity {:?} m", ds.name, r.mnn_rmse_m, r.cv_rmse_m);
        rmse.push(json!({ "window": ds.name, "data": plan.provenance, "report": r }));
    }
    if let Some(ds) = &excerpt_ds {
        let r = mnn::evaluate(&predictor, ds, None)?;
        rmse.push(json!({ "window": ds.name, "data": "ngsim-excerpt", "report": r }));
    }
    drop(datasets);

    stages.step(4, STEPS, "prediction caches")?;
    let cache = args.out.join("cache");
    let source = Arc::new(
        DataSource::new(plan.files.clone(), Some(predictor_dir.clone()), cache.clone())
            .lenient(args.lenient),
    );
    for n in plan.train.iter().chain(&plan.test) {
        let t = Instant::now();
        let sc = source.scenario(&DatasetName::parse(n)?)?;
        println!("  {}: {} rows in {:.1} s", sc.ds.name, sc.ds.rows(), t.elapsed().as_secs_f64());
    }
    let excerpt_sc: Option<Arc<Scenario>> = match &plan.excerpt {
        Some(f) => {
            let s = DataSource::new(vec![f.clone()], Some(predictor_dir.clone()), cache.clone());
            Some(s.scenario(&DatasetName::parse("default")?)?)
        }
        None => None,
    };

    stages.step(5, STEPS, "imitation networks: P, PP and PMP grids, one per seed")?;
    let train_scs: Vec<Arc<Scenario>> = plan
        .train
        .iter()
        .map(|n| source.scenario(&DatasetName::parse(n)?).map_err(anyhow::Error::from))
        .collect::<anyhow::Result<_>>()?;
    let mut imitation_reports = Vec::new();
    for mode in [GridMode::P, GridMode::PP, GridMode::PMP] {
        for seed in 1..=args.seeds {
            let dir = imitation_dir(args, mode, seed);
            let report = if dir.join("report.json").exists() {
                println!("  reusing {}", dir.display());
                ImitationModel::load_report(&dir)?
            } else {
                let cfg = ImitationConfig {
                    seed,
                    grid_mode: mode,
                    epochs: args.imitation_epochs,
                    max_samples: Some(args.imitation_samples),
                    max_val_samples: Some(args.imitation_samples / 4),
                    ..ImitationConfig::default()
                };
                let refs: Vec<&Scenario> = train_scs.iter().map(|s| s.as_ref()).collect();
                let (train, val) = imitation::prepare(&cfg, &refs)?;
                let (model, report) =
                    fit_imitation(&cfg, &train, &val, &format!("imitation {mode} seed {seed}"))?;
                model.save(&dir, &report)?;
                report
            };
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
    drop(train_scs);
    // What the DDQN's frozen encoder carries: a linear probe of each PMP seed's encoder on
    // the first test window, which no imitation network trained on.
    let mut probes = Vec::new();
    if let Some(first_test) = plan.test.first() {
        let sc = source.scenario(&DatasetName::parse(first_test)?)?;
        for seed in 1..=args.seeds {
            let model = ImitationModel::load(&imitation_dir(args, GridMode::PMP, seed))?;
            let r = imitation::probe(&model, &sc, 20_000, seed)?;
            if seed == 1 {
                print!("{}", r.table());
            }
            probes.push(json!({ "seed": seed, "report": r }));
        }
    }

    stages.step(
        6,
        STEPS,
        "DDQN curriculum (pmp local: replay, learner and actors as processes)",
    )?;
    let curriculum = CurriculumConfig {
        phases: plan
            .train
            .iter()
            .map(|d| PhaseConfig {
                dataset: d.clone(),
                passes: 1,
                updates: args.updates_per_phase,
                max_episodes: Some(args.max_episodes),
            })
            .collect(),
        test: plan.test.clone(),
        eval_episodes: args.eval_episodes,
        ..CurriculumConfig::default()
    };
    let curriculum_path = args.out.join("curriculum.json");
    write_json(&curriculum_path, &curriculum)?;
    // One `pmp local` run per seed, reused when its summary exists: (summary, checkpoint).
    let ddqn_run = |ddqn: &crate::ddqn_args::DdqnArgs, dir: &Path, seed: u64| {
        let summary_path = dir.join("summary.json");
        if summary_path.exists() {
            println!("  reusing {}", dir.display());
        } else {
            let _ = std::fs::remove_dir_all(dir);
            run_local(args, ddqn, &plan, &predictor_dir, &curriculum_path, seed, dir)?;
        }
        let summary: Value = read_json(&summary_path)?;
        let checkpoint = final_checkpoint(&dir.join("learner/checkpoints"))?;
        anyhow::Ok((summary, checkpoint))
    };
    let mut runs = Vec::new();
    for seed in 1..=args.seeds {
        let dir = args.out.join(format!("ddqn/seed-{seed}"));
        let (summary, checkpoint) = ddqn_run(&args.ddqn, &dir, seed)?;
        let curve =
            read_training_log(&dir.join("learner").join(pmp_learner::service::TRAINING_LOG));
        runs.push(json!({
            "seed": seed,
            "summary": summary,
            "checkpoint": checkpoint,
            "curve": curve,
        }));
    }
    // The ablation: the paper's state and target, the same curriculum and budget.
    let paper_ddqn = args.ddqn.paper_setup();
    let mut paper_runs = Vec::new();
    for seed in 1..=args.paper_setup_seeds {
        println!("  paper set-up (--ego-state false --n-step 1), seed {seed}:");
        let dir = args.out.join(format!("ddqn-paper-setup/seed-{seed}"));
        let (summary, checkpoint) = ddqn_run(&paper_ddqn, &dir, seed)?;
        paper_runs.push(json!({ "seed": seed, "summary": summary, "checkpoint": checkpoint }));
    }

    stages.step(7, STEPS, "every policy on the test windows")?;
    let mut evaluations = Vec::new();
    let checkpoints = |runs: &[Value]| -> Vec<(u64, PathBuf)> {
        runs.iter()
            .filter_map(|r| Some((r["seed"].as_u64()?, PathBuf::from(r["checkpoint"].as_str()?))))
            .collect()
    };
    let (ddqn_checkpoints, paper_checkpoints) = (checkpoints(&runs), checkpoints(&paper_runs));
    let mut targets: Vec<(String, String, Arc<Scenario>, Vec<u32>)> = Vec::new();
    for n in &plan.test {
        let name = DatasetName::parse(n)?;
        let sc = source.scenario(&name)?;
        let eps = spread(&name.episodes(&sc), args.eval_episodes);
        targets.push((n.clone(), plan.provenance.clone(), sc, eps));
    }
    if let Some(sc) = &excerpt_sc {
        let eps = spread(&sc.episodes(), args.eval_episodes);
        targets.push(("excerpt".into(), "ngsim-excerpt".into(), Arc::clone(sc), eps));
    }
    let eval_path = args.out.join("evaluations.json");
    let cached: Vec<Value> =
        if eval_path.exists() { read_json(&eval_path).unwrap_or_default() } else { Vec::new() };
    for (name, provenance, sc, eps) in &targets {
        for p in policy_list(args, &ddqn_checkpoints, &paper_checkpoints) {
            if let Some(v) = cached.iter().find(|v| {
                v["dataset"] == json!(name)
                    && v["key"] == json!(p.key)
                    && v["episodes"] == json!(eps.len())
                    && cached_margin(v) == p.comfort_margin.unwrap_or(0.0)
            }) {
                evaluations.push(v.clone());
                continue;
            }
            let v = evaluate_one(args, &p, name, provenance, sc, eps)?;
            evaluations.push(v);
            write_json(&eval_path, &evaluations)?;
        }
    }
    write_json(&eval_path, &evaluations)?;

    stages.step(8, STEPS, "report")?;
    let report = json!({
        "generated_by": format!("pmp {} reproduce", env!("CARGO_PKG_VERSION")),
        "command": std::iter::once("pmp".to_string())
            .chain(std::env::args().skip(1))
            .collect::<Vec<_>>()
            .join(" "),
        "seconds": stages.total() + stages.current.as_ref().map_or(0.0, |c| c.1.elapsed().as_secs_f64()),
        "stage_seconds": stages.seconds,
        "plan": plan,
        "data_tables": data_tables,
        "excerpt_tables": excerpt_tables,
        "synthetic_vs_real": synthetic_vs_real,
        "prediction_rmse": rmse,
        "imitation": imitation_reports,
        "encoder_probe": probes,
        "ddqn_runs": runs,
        "paper_setup_runs": paper_runs,
        "evaluations": evaluations,
    });
    write_json(&args.out.join("report.json"), &report)?;
    let files = crate::report::write(&report, &args.out)?;
    for f in files {
        println!("  {}", f.display());
    }
    stages.finish()?;
    println!(
        "\nstudy done in {:.0} s ({:.0} s in all its runs): {}",
        t0.elapsed().as_secs_f64(),
        stages.total(),
        args.out.join("report.md").display()
    );
    Ok(())
}

/// The comfort margin a cached evaluation ran with (evaluations from before the margin existed
/// decided by the plain argmax).
fn cached_margin(v: &Value) -> f32 {
    v["comfort_margin"].as_f64().unwrap_or(0.0) as f32
}

fn load_window(files: &[PathBuf], window: &str, lenient: bool) -> anyhow::Result<Dataset> {
    let window = match window {
        "default" => None,
        w => Some(WindowSpec::parse(w)?),
    };
    let opts = ParseOptions { window, lenient, ..ParseOptions::default() };
    let (ds, report) = ngsim::load_one(files, &opts)?;
    if let Some(d) = report.drops() {
        println!("  {}: {d}", ds.name);
    }
    Ok(ds)
}

fn imitation_dir(args: &ReproduceArgs, mode: GridMode, seed: u64) -> PathBuf {
    args.out.join(format!("imitation/{mode}-seed-{seed}"))
}

fn make_plan(args: &ReproduceArgs) -> anyhow::Result<Plan> {
    let mut settings = json!({
        "synth_minutes": args.synth_minutes, "seeds": args.seeds,
        "predictor_epochs": args.predictor_epochs, "imitation_epochs": args.imitation_epochs,
        "imitation_samples": args.imitation_samples, "updates_per_phase": args.updates_per_phase,
        "max_episodes": args.max_episodes, "actors": args.actors,
        "eval_episodes": args.eval_episodes, "resamples": args.resamples,
        "n_step": args.ddqn.n_step, "ego_state": args.ddqn.ego_state,
        "gamma": args.ddqn.gamma, "decision_period": args.ddqn.decision_period,
        "demonstrations": args.ddqn.demonstrations,
        "off_road_terminal": args.ddqn.off_road_terminal,
        "lr": args.ddqn.lr, "target_update_period": args.ddqn.target_update_period,
        "paper_setup_seeds": args.paper_setup_seeds,
    });
    // Only when set, so that the plans of earlier studies still match theirs.
    if args.ddqn.off_road_recover {
        settings["off_road_recover"] = json!(true);
    }
    if args.ddqn.jerk_price != 0.0 {
        settings["jerk_price"] = json!(args.ddqn.jerk_price);
    }
    if args.ddqn.comfort_margin != 0.0 {
        settings["comfort_margin"] = json!(args.ddqn.comfort_margin);
    }
    if args.lenient {
        settings["lenient"] = json!(true);
    }
    let Some(dir) = &args.data else {
        let data = args.out.join("data");
        std::fs::create_dir_all(&data).with_context(|| format!("creating {}", data.display()))?;
        let mut files = Vec::new();
        let (mut train, mut test, mut congestion) = (Vec::new(), Vec::new(), Vec::new());
        for (i, (site, hhmm, is_train)) in SYNTHETIC_WINDOWS.iter().enumerate() {
            let location = Location::parse(site).context("site")?;
            let start = (hhmm / 100) * 60 + hhmm % 100;
            let window = format!("{site}:{hhmm:04}-{:04}", {
                let end = start + 15;
                (end / 60) * 100 + end % 60
            });
            let cfg = SynthConfig {
                location,
                minutes: args.synth_minutes,
                seed: 100 + i as u64,
                window_start_minutes: Some(start),
                ..SynthConfig::default()
            };
            let level = cfg.traffic();
            let path = data.join(format!("synthetic-{site}-{hhmm:04}-{level}.csv.gz"));
            if !path.exists() {
                let tmp = path.with_extension("tmp.gz");
                let s = pmp_common::synth::write_file(&cfg, SynthFormat::Export, &tmp)?;
                std::fs::rename(&tmp, &path)?;
                println!(
                    "  synthesised {window} ({level}): {} rows, {} vehicles",
                    s.rows, s.vehicles
                );
            }
            files.push(path);
            congestion.push((window.clone(), level.to_string()));
            if *is_train { train.push(window) } else { test.push(window) }
        }
        return Ok(Plan {
            provenance: "synthetic".into(),
            data_note: format!(
                "DATA: SYNTHETIC. Six windows of simulated traffic (IDM car following with \
                 reaction times, MOBIL lane changes, NGSIM-like recording errors; `pmp data \
                 synth`), {} min each, on the US-101 and I-80 geometries, named after the \
                 paper's NGSIM windows and each calibrated to the paper's tables for its window \
                 (section 3b). These are not NGSIM measurements: no number below computed on \
                 them is an NGSIM result. The real NGSIM excerpt shipped with pmp is evaluated \
                 in its own section.",
                args.synth_minutes
            ),
            files,
            train,
            test,
            congestion,
            excerpt: (!args.no_excerpt).then(embedded_data),
            settings,
        });
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading --data {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().map(|n| n.to_string_lossy().to_lowercase()).unwrap_or_default();
            [".csv", ".csv.gz", ".txt", ".txt.gz"].iter().any(|s| n.ends_with(s))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("--data {}: no NGSIM files (*.csv, *.txt, optionally .gz) in it", dir.display());
    }
    println!("  scanning {} file(s) for windows…", files.len());
    let opts = ParseOptions { lenient: args.lenient, ..ParseOptions::default() };
    let (sets, report) = ngsim::load(&files, &opts)?;
    if let Some(d) = report.drops() {
        println!("  {d}");
    }
    let found: Vec<String> = sets.iter().map(|d| d.name.clone()).collect();
    drop(sets);
    let paper = CurriculumConfig::paper(args.updates_per_phase);
    let paper_windows: Vec<String> =
        paper.phases.iter().map(|p| p.dataset.clone()).chain(paper.test.clone()).collect();
    let (train, test, how) = if paper_windows.iter().all(|w| found.contains(w)) {
        (
            paper.phases.iter().map(|p| p.dataset.clone()).collect(),
            paper.test.clone(),
            "the paper's curriculum and test windows".to_string(),
        )
    } else {
        (
            found.iter().map(|w| format!("{w}@train")).collect(),
            found.iter().map(|w| format!("{w}@test")).collect(),
            format!(
                "not all of the paper's six windows are present ({} found), so every window's \
                 train split in time order, tested on the held-out vehicles (1 in 5) of each",
                found.join(", ")
            ),
        )
    };
    Ok(Plan {
        provenance: "ngsim".into(),
        data_note: format!(
            "DATA: NGSIM trajectories from {} ({} file(s)); {how}.",
            dir.display(),
            files.len()
        ),
        files,
        train,
        test,
        congestion: Vec::new(),
        excerpt: None,
        settings,
    })
}

/// Labels, velocities and the logged drivers' near collisions of one window.
fn window_tables(ds: &Dataset, plan: &Plan) -> Value {
    let labels = Labels::compute(ds, &LabelConfig::default(), &ActionConfig::default());
    let consensus = (0..ds.rows()).filter(|&r| labels.consensus(r)).count();
    let summary = stats::summarize(ds);
    let near = human_near_collision(
        ds,
        &LabelConfig::default(),
        &ActionConfig::default(),
        &RewardConfig::default(),
    );
    let congestion = plan.congestion.iter().find(|(w, _)| *w == ds.name).map(|(_, c)| c.clone());
    let stats = calibrate::WindowStats::measure(ds);
    json!({
        "calibration": calibrate::checks(&stats),
        "lane_changes_per_km": stats.lane_changes_per_km,
        "window": ds.name,
        "congestion": congestion,
        "rows": ds.rows(),
        "vehicles": ds.tracks.len(),
        "rule": Distribution::of(&labels.rule),
        "human": Distribution::of(&labels.human),
        "consensus_pct": 100.0 * consensus as f64 / ds.rows().max(1) as f64,
        "velocity": summary.velocity,
        "human_near_collision": near,
    })
}

fn run_local(
    args: &ReproduceArgs,
    ddqn: &crate::ddqn_args::DdqnArgs,
    plan: &Plan,
    predictor: &Path,
    curriculum: &Path,
    seed: u64,
    dir: &Path,
) -> anyhow::Result<()> {
    let pmp = std::env::current_exe()?.with_file_name("pmp");
    let pmp = if pmp.exists() { pmp } else { PathBuf::from("pmp") };
    let imitation = imitation_dir(args, GridMode::PMP, seed);
    let data: Vec<String> = plan.files.iter().map(|p| p.display().to_string()).collect();
    let mut cmd = Command::new(&pmp);
    cmd.arg("local")
        .arg("--out")
        .arg(dir)
        .arg("--data")
        .arg(data.join(","))
        .arg("--predictor")
        .arg(predictor)
        .arg("--imitation")
        .arg(&imitation)
        .arg("--curriculum")
        .arg(curriculum)
        .arg("--updates-per-phase")
        .arg(args.updates_per_phase.to_string())
        .arg("--max-episodes")
        .arg(args.max_episodes.to_string())
        .arg("--eval-episodes")
        .arg(args.eval_episodes.to_string())
        .arg("--actors")
        .arg(args.actors.to_string())
        .args(ddqn.to_args())
        .arg("--seed")
        .arg(seed.to_string())
        .arg("--progress-every")
        .arg("10");
    if args.lenient {
        cmd.arg("--lenient");
    }
    println!("  seed {seed}: {}", describe(&cmd));
    let status = cmd.status().with_context(|| format!("starting {}", pmp.display()))?;
    if !status.success() {
        bail!(
            "the DDQN run of seed {seed} failed ({status}); its logs are above, its files in {}",
            dir.display()
        );
    }
    Ok(())
}

fn describe(cmd: &Command) -> String {
    std::iter::once(cmd.get_program())
        .chain(cmd.get_args())
        .map(|a| a.to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join(" ")
}

/// The checkpoint of the last curriculum phase (`ddqn-p{phase}-{updates}`, highest phase).
fn final_checkpoint(dir: &Path) -> anyhow::Result<String> {
    let mut best: Option<(u64, String)> = None;
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix("ddqn-p") else { continue };
        let Some(phase) = rest.split('-').next().and_then(|p| p.parse::<u64>().ok()) else {
            continue;
        };
        if best.as_ref().is_none_or(|(b, _)| phase > *b) {
            best = Some((phase, e.path().display().to_string()));
        }
    }
    best.map(|b| b.1).with_context(|| format!("no phase checkpoint in {}", dir.display()))
}

/// The learner's training log, thinned to at most 400 points.
fn read_training_log(path: &Path) -> Vec<Value> {
    let Ok(text) = std::fs::read_to_string(path) else { return Vec::new() };
    let lines: Vec<Value> = text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let every = lines.len().div_ceil(400).max(1);
    let last = lines.len().saturating_sub(1);
    lines
        .into_iter()
        .enumerate()
        .filter(|(i, _)| i % every == 0 || *i == last)
        .map(|(_, v)| v)
        .collect()
}

/// One policy to evaluate.
struct PolicySpec {
    /// Unique key, e.g. `imitation-pmp-seed-2`.
    key: String,
    /// Row name in the tables, e.g. `Imitation (PMP)`.
    row: String,
    /// `rule`, `reactive`, `human`, `imitation` or `ddqn`.
    kind: &'static str,
    grid: GridMode,
    seed: Option<u64>,
    checkpoint: Option<PathBuf>,
    /// A DDQN's comfort margin for this evaluation (the study's, not the checkpoint's).
    comfort_margin: Option<f32>,
}

fn policy_list(
    args: &ReproduceArgs,
    ddqn: &[(u64, PathBuf)],
    paper_setup: &[(u64, PathBuf)],
) -> Vec<PolicySpec> {
    let fixed = |key: &str, row: &str, kind: &'static str| PolicySpec {
        key: key.into(),
        row: row.into(),
        kind,
        grid: GridMode::PMP,
        seed: None,
        checkpoint: None,
        comfort_margin: None,
    };
    let mut v = vec![
        fixed("rule", "Rule based", "rule"),
        fixed("reactive", "Reactive planner", "reactive"),
        fixed("human", "Human (logged)", "human"),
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
                comfort_margin: None,
            });
        }
    }
    for (seed, ck) in ddqn {
        v.push(PolicySpec {
            key: format!("ddqn-seed-{seed}"),
            row: "PMP-DRL".into(),
            kind: "ddqn",
            grid: GridMode::PMP,
            seed: Some(*seed),
            checkpoint: Some(ck.clone()),
            comfort_margin: Some(args.ddqn.comfort_margin),
        });
    }
    // The same checkpoints deciding by the plain argmax: what the comfort tie-break buys.
    if args.ddqn.comfort_margin > 0.0 {
        for (seed, ck) in ddqn {
            v.push(PolicySpec {
                key: format!("ddqn-argmax-seed-{seed}"),
                row: ARGMAX_ROW.into(),
                kind: "ddqn",
                grid: GridMode::PMP,
                seed: Some(*seed),
                checkpoint: Some(ck.clone()),
                comfort_margin: Some(0.0),
            });
        }
    }
    for (seed, ck) in paper_setup {
        v.push(PolicySpec {
            key: format!("ddqn-paper-setup-seed-{seed}"),
            row: PAPER_SETUP_ROW.into(),
            kind: "ddqn",
            grid: GridMode::PMP,
            seed: Some(*seed),
            checkpoint: Some(ck.clone()),
            comfort_margin: Some(0.0),
        });
    }
    v
}

/// The report's row of the ablation with the paper's state and target.
pub const PAPER_SETUP_ROW: &str = "PMP-DRL (paper set-up)";

/// The report's row of the study's DDQN checkpoints deciding by the plain argmax.
pub const ARGMAX_ROW: &str = "PMP-DRL (plain argmax)";

fn evaluate_one(
    args: &ReproduceArgs,
    p: &PolicySpec,
    dataset: &str,
    provenance: &str,
    sc: &Arc<Scenario>,
    eps: &[u32],
) -> anyhow::Result<Value> {
    let env = EnvConfig { mode: p.grid, ..EnvConfig::default() };
    let policy = Named::load(p.kind, p.checkpoint.as_deref())?.with_comfort_margin(p.comfort_margin);
    let pb = Progress::new(eps.len() as u64, &format!("{} on {dataset}", p.key));
    let t = Instant::now();
    let acc = evaluate_policy_with_progress(sc, &env, eps, || Boxed(policy.make()), &|| pb.inc(1))?;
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
        "comfort_margin": p.comfort_margin,
        "episodes": eps.len(),
        "metrics": subsets,
    }))
}
