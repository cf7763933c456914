//! The study's DDQN runs (stage 6): one `pmp local` per seed (replay, learner and actors as
//! processes) over the curriculum, and the paper set-up's runs beside them; each reused when
//! its summary exists.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail};
use pmp_learner::coordinator::{CurriculumConfig, PhaseConfig};
use pmp_model::data::DataSource;
use serde_json::{Value, json};

use super::{Plan, ReproduceArgs, encoder_dir, read_json, write_json};

/// Runs (or reuses) every seed's curriculum; returns the runs of the default set-up and of
/// the paper set-up (seed, summary, final checkpoint, and the default's training curve).
pub(super) fn curriculum_runs(
    args: &ReproduceArgs,
    plan: &Plan,
    source: &DataSource,
    predictor_dir: &Path,
) -> anyhow::Result<(Vec<Value>, Vec<Value>)> {
    let phase = |d: &str, updates: u64| PhaseConfig {
        dataset: d.to_string(),
        passes: 1,
        updates,
        max_episodes: (args.max_episodes > 0).then_some(args.max_episodes),
    };
    // With validation, the synthetic phases keep their windows' held-out vehicles for it.
    let validating = args.select_checkpoint == "validation";
    if validating {
        validation_possible(plan)?;
    }
    let snapshots = args.snapshots.max(1);
    if validating && snapshots > 1 {
        bail!(
            "--snapshots {snapshots} needs --select-checkpoint last: the snapshots are the checkpoints before the last one"
        );
    }
    let mut phases: Vec<PhaseConfig> = plan
        .train
        .iter()
        .map(|d| {
            let d = if validating { format!("{d}@train") } else { d.clone() };
            phase(&d, args.updates_per_phase)
        })
        .collect();
    if plan.excerpt_phase {
        phases.push(phase(super::EXCERPT_PHASE, excerpt_updates(args)));
    }
    let curriculum = CurriculumConfig {
        phases,
        test: plan.test.clone(),
        eval_episodes: args.phase_eval_episodes,
        reset_replay: args.reset_replay,
        ..CurriculumConfig::default()
    };
    let curriculum_path = args.out.join("curriculum.json");
    write_json(&curriculum_path, &curriculum)?;
    // One `pmp local` run per seed, reused when its summary exists: (summary, checkpoint).
    let last_phase_updates = curriculum.phases.last().map_or(0, |p| p.updates);
    let total_updates: u64 = curriculum.phases.iter().map(|p| p.updates).sum();
    // With validation the learner keeps every periodic checkpoint of the last phase for the
    // choice (one per `PMP_CHECKPOINT_EVERY` updates, which the learner inherits too).
    // With snapshots the learner writes a checkpoint every `--snapshot-every` updates and keeps
    // the last `--snapshots` of them.
    let keep_checkpoints = if validating {
        let period = std::env::var("PMP_CHECKPOINT_EVERY")
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(pmp_learner::service::LearnerConfig::default().checkpoint_every)
            .max(1);
        Some((last_phase_updates / period + 2, None))
    } else if snapshots > 1 {
        Some((snapshots, Some(args.snapshot_every)))
    } else {
        None
    };
    // Snapshots are taken from runs whose default set-up decides with them (not the paper's).
    let ddqn_run = |ddqn: &pmp_cli::args::DdqnArgs, dir: &Path, seed: u64, members: u64| {
        let summary_path = dir.join("summary.json");
        let checkpoints = dir.join("learner/checkpoints");
        let have_snapshots = || {
            let last = final_checkpoint(&checkpoints).ok()?;
            snapshot_members(&checkpoints, &last, members, args.snapshot_every).ok()
        };
        if summary_path.exists() && (members <= 1 || have_snapshots().is_some()) {
            println!("  reusing {}", dir.display());
        } else {
            if summary_path.exists() {
                println!(
                    "  {} lacks {members} snapshots {} updates apart: training it again",
                    dir.display(),
                    args.snapshot_every
                );
            }
            let _ = std::fs::remove_dir_all(dir);
            let mut cmd =
                local_command(args, ddqn, plan, predictor_dir, &curriculum_path, seed, dir)?;
            if let Some((keep, every)) = keep_checkpoints {
                // `pmp learner --keep-checkpoints` (and `--checkpoint-every`), through the
                // learner's environment.
                cmd.env("PMP_KEEP_CHECKPOINTS", keep.to_string());
                if let Some(every) = every {
                    cmd.env("PMP_CHECKPOINT_EVERY", every.to_string());
                }
            }
            run_local(cmd, seed, dir)?;
        }
        let summary: Value = read_json(&summary_path)?;
        let last = final_checkpoint(&checkpoints)?;
        let ensemble = if members > 1 {
            snapshot_members(&checkpoints, &last, members, args.snapshot_every)?
        } else {
            Vec::new()
        };
        let (checkpoint, selection) = if validating {
            let from = total_updates.saturating_sub(last_phase_updates);
            let candidates = selection_candidates(&checkpoints, &last, from, args.select_every)?;
            super::selection::select(args, ddqn, plan, source, dir, &candidates)?
        } else {
            (last, Value::Null)
        };
        anyhow::Ok((summary, checkpoint, selection, ensemble))
    };
    let mut runs = Vec::new();
    for seed in 1..=args.seeds {
        let dir = args.out.join(format!("ddqn/seed-{seed}"));
        let (summary, checkpoint, selection, ensemble) =
            ddqn_run(&args.ddqn, &dir, seed, snapshots)?;
        let curve =
            read_training_log(&dir.join("learner").join(pmp_learner::service::TRAINING_LOG));
        runs.push(json!({
            "seed": seed,
            "summary": summary,
            "checkpoint": checkpoint,
            "selection": selection,
            "ensemble": ensemble,
            "curve": curve,
        }));
    }
    // The ablation: the paper's state and target, the same curriculum and budget.
    let paper_ddqn = args.ddqn.paper_setup();
    let mut paper_runs = Vec::new();
    for seed in 1..=args.paper_setup_seeds {
        println!("  paper set-up (--ego-state false --n-step 1), seed {seed}:");
        let dir = args.out.join(format!("ddqn-paper-setup/seed-{seed}"));
        let (summary, checkpoint, selection, _) = ddqn_run(&paper_ddqn, &dir, seed, 1)?;
        paper_runs.push(json!({
            "seed": seed, "summary": summary, "checkpoint": checkpoint, "selection": selection,
        }));
    }
    Ok((runs, paper_runs))
}

/// The budget of the phase on the excerpt's training vehicles.
pub(super) fn excerpt_updates(args: &ReproduceArgs) -> u64 {
    args.excerpt_updates.unwrap_or(2 * args.updates_per_phase)
}

/// The `pmp local` command of one seed's run.
fn local_command(
    args: &ReproduceArgs,
    ddqn: &pmp_cli::args::DdqnArgs,
    plan: &Plan,
    predictor: &Path,
    curriculum: &Path,
    seed: u64,
    dir: &Path,
) -> anyhow::Result<Command> {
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
        .arg(args.phase_eval_episodes.to_string())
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
    Ok(cmd)
}

/// Runs one seed's `pmp local` to its end.
fn run_local(mut cmd: Command, seed: u64, dir: &Path) -> anyhow::Result<()> {
    println!("  seed {seed}: {}", describe(&cmd));
    let status = cmd
        .status()
        .with_context(|| format!("starting {}", cmd.get_program().to_string_lossy()))?;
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

/// The snapshots that decide with the checkpoint `last` (the one that ends the curriculum, at
/// `T` updates): the periodic checkpoints `ddqn-u{T - i·every}` for `i` in `1..count`, newest
/// first. Errors when one is missing (a run trained with another checkpoint period or fewer
/// kept).
pub(super) fn snapshot_members(
    dir: &Path,
    last: &str,
    count: u64,
    every: u64,
) -> anyhow::Result<Vec<String>> {
    let updates = Path::new(last)
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.rsplit('-').next())
        .and_then(|u| u.parse::<u64>().ok())
        .with_context(|| format!("no update count in the checkpoint name {last}"))?;
    let mut out = Vec::new();
    for i in 1..count {
        let at = updates.checked_sub(i * every).filter(|&u| u > 0).with_context(|| {
            format!("{count} snapshots {every} updates apart need more than {updates} updates")
        })?;
        let path = dir.join(format!("ddqn-u{at:09}"));
        if !path.join("manifest.json").exists() {
            bail!("snapshot {} is missing", path.display());
        }
        out.push(path.display().to_string());
    }
    Ok(out)
}

/// Refuses the choice on validation when the training windows are split already: their
/// held-out vehicles are then the study's test set.
pub(super) fn validation_possible(plan: &Plan) -> anyhow::Result<()> {
    if let Some(split) = plan.train.iter().find(|d| d.contains('@')) {
        bail!(
            "--select-checkpoint validation needs whole training windows, whose held-out vehicles it keeps for the choice; this study trains on `{split}` and tests on the same windows' held-out vehicles, so the choice would read the test set"
        );
    }
    Ok(())
}

/// The candidates of the checkpoint choice: the periodic checkpoints (`ddqn-u{updates}`) past
/// `from` updates whose count is a multiple of `every`, in order, then `last` (the checkpoint
/// that ends the curriculum).
pub(super) fn selection_candidates(
    dir: &Path,
    last: &str,
    from: u64,
    every: u64,
) -> anyhow::Result<Vec<String>> {
    let mut periodic: Vec<(u64, String)> = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(updates) = name.strip_prefix("ddqn-u").and_then(|u| u.parse::<u64>().ok()) else {
            continue;
        };
        if updates > from && updates.is_multiple_of(every.max(1)) {
            periodic.push((updates, e.path().display().to_string()));
        }
    }
    periodic.sort();
    let mut out: Vec<String> = periodic.into_iter().map(|(_, p)| p).collect();
    out.push(last.to_string());
    Ok(out)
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
