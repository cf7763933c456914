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
//!
//! The rooms follow the stages: `data` (the plan and every window's tables), `models`
//! (predictor, caches, imitation networks), `ddqn` (the curriculum runs), `evaluations`
//! (every policy on the test windows); the report itself is `super::report`.

mod data;
mod ddqn;
mod evaluations;
mod models;
mod selection;
#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
pub use pmp_cli::args::ReproduceArgs;
use pmp_common::grid::GridMode;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use data::Windows;

/// The name of the real excerpt among a study's data (`excerpt=FILE`, see
/// `pmp_common::ngsim::split_entry`).
pub const EXCERPT_SOURCE: &str = "excerpt";
/// The DDQN's curriculum phase on the excerpt's training vehicles.
pub const EXCERPT_PHASE: &str = "excerpt@train";
/// The excerpt's held-out vehicles: its split in the study's evaluations.
pub const EXCERPT_TEST: &str = "excerpt@test";
pub use evaluations::{ARGMAX_ROW, ENSEMBLE_ROW, PAPER_SETUP_ROW, SINGLE_ROW, UNGUARDED_ROW};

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
    /// Whether the DDQN curriculum ends with a phase on the excerpt's training vehicles
    /// ([`EXCERPT_PHASE`]; the excerpt's section then evaluates its held-out vehicles).
    #[serde(default)]
    pub excerpt_phase: bool,
    /// Seeds, epochs, budgets: every argument that changes a result.
    pub settings: Value,
}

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
    if args.render_only {
        let path = args.out.join("report.json");
        if !path.exists() {
            bail!("--render-only: {} does not exist (run the study first)", path.display());
        }
        let report: Value = read_json(&path)?;
        for f in super::report::write(&report, &args.out)? {
            println!("  {}", f.display());
        }
        return Ok(());
    }
    if args.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    const STEPS: usize = 8;
    let mut stages = Stages::new(&args.out);

    stages.step(1, STEPS, "data")?;
    let plan = data::make_plan(args)?;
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
    let windows = data::load_windows(args, &plan)?;

    stages.step(3, STEPS, "trajectory predictor (Memory Neuron Network)")?;
    let (predictor_dir, rmse) = models::predictor(args, &plan, &windows)?;
    let Windows { data_tables, excerpt_tables, synthetic_vs_real, .. } = windows;

    stages.step(4, STEPS, "prediction caches")?;
    let (source, excerpt_sc) = models::caches(args, &plan, &predictor_dir)?;

    stages.step(5, STEPS, "imitation networks: P, PP and PMP grids, one per seed")?;
    let (imitation_reports, probes) = models::imitation_networks(args, &plan, &source)?;

    stages.step(
        6,
        STEPS,
        "DDQN curriculum (pmp local: replay, learner and actors as processes)",
    )?;
    let (runs, paper_runs) = ddqn::curriculum_runs(args, &plan, &source, &predictor_dir)?;

    stages.step(7, STEPS, "every policy on the test windows")?;
    let evaluations =
        evaluations::evaluate_all(args, &plan, &source, excerpt_sc.as_ref(), &runs, &paper_runs)?;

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
    let files = super::report::write(&report, &args.out)?;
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

fn imitation_dir(args: &ReproduceArgs, mode: GridMode, seed: u64) -> PathBuf {
    args.out.join(format!("imitation/{mode}-seed-{seed}"))
}

/// The checkpoint whose encoder the DDQN of `seed` freezes (`--encoder-training`).
fn encoder_dir(args: &ReproduceArgs, seed: u64) -> PathBuf {
    if args.encoder_training == "plain" {
        args.out.join(format!("imitation/encoder-seed-{seed}"))
    } else {
        imitation_dir(args, GridMode::PMP, seed)
    }
}
