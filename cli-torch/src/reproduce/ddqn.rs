//! The study's DDQN runs (stage 6): one `pmp local` per seed (replay, learner and actors as
//! processes) over the curriculum, and the paper set-up's runs beside them; each reused when
//! its summary exists.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail};
use pmp_learner::coordinator::{CurriculumConfig, PhaseConfig};
use serde_json::{Value, json};

use super::{Plan, ReproduceArgs, encoder_dir, read_json, write_json};

/// Runs (or reuses) every seed's curriculum; returns the runs of the default set-up and of
/// the paper set-up (seed, summary, final checkpoint, and the default's training curve).
pub(super) fn curriculum_runs(
    args: &ReproduceArgs,
    plan: &Plan,
    predictor_dir: &Path,
) -> anyhow::Result<(Vec<Value>, Vec<Value>)> {
    let phase = |d: &str, updates: u64| PhaseConfig {
        dataset: d.to_string(),
        passes: 1,
        updates,
        max_episodes: Some(args.max_episodes),
    };
    let mut phases: Vec<PhaseConfig> =
        plan.train.iter().map(|d| phase(d, args.updates_per_phase)).collect();
    if plan.excerpt_phase {
        phases.push(phase(super::EXCERPT_PHASE, excerpt_updates(args)));
    }
    let curriculum = CurriculumConfig {
        phases,
        test: plan.test.clone(),
        eval_episodes: args.eval_episodes,
        reset_replay: args.reset_replay,
        ..CurriculumConfig::default()
    };
    let curriculum_path = args.out.join("curriculum.json");
    write_json(&curriculum_path, &curriculum)?;
    // One `pmp local` run per seed, reused when its summary exists: (summary, checkpoint).
    let ddqn_run = |ddqn: &pmp_cli::args::DdqnArgs, dir: &Path, seed: u64| {
        let summary_path = dir.join("summary.json");
        if summary_path.exists() {
            println!("  reusing {}", dir.display());
        } else {
            let _ = std::fs::remove_dir_all(dir);
            run_local(args, ddqn, plan, predictor_dir, &curriculum_path, seed, dir)?;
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
    Ok((runs, paper_runs))
}

/// The budget of the phase on the excerpt's training vehicles.
pub(super) fn excerpt_updates(args: &ReproduceArgs) -> u64 {
    args.excerpt_updates.unwrap_or(2 * args.updates_per_phase)
}

fn run_local(
    args: &ReproduceArgs,
    ddqn: &pmp_cli::args::DdqnArgs,
    plan: &Plan,
    predictor: &Path,
    curriculum: &Path,
    seed: u64,
    dir: &Path,
) -> anyhow::Result<()> {
    let pmp = std::env::current_exe()?.with_file_name("pmp");
    let pmp = if pmp.exists() { pmp } else { PathBuf::from("pmp") };
    let imitation = encoder_dir(args, seed);
    let mut data: Vec<String> = plan.files.iter().map(|p| p.display().to_string()).collect();
    if let (true, Some(excerpt)) = (plan.excerpt_phase, &plan.excerpt) {
        data.push(format!("{}={}", super::EXCERPT_SOURCE, excerpt.display()));
    }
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
        .arg("--max-episodes")
        .arg(args.max_episodes.to_string())
        .arg("--eval-episodes")
        .arg(args.eval_episodes.to_string())
        .arg("--actors")
        .arg(args.actors.to_string())
        .arg("--replay-capacity")
        .arg(args.replay_capacity.to_string())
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
pub(super) fn final_checkpoint(dir: &Path) -> anyhow::Result<String> {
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
pub(super) fn read_training_log(path: &Path) -> Vec<Value> {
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
