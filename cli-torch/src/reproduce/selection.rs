//! The choice of a DDQN run's checkpoint on validation (`--select-checkpoint validation`):
//! each candidate of the last phase drives the held-out vehicles (one in five, `WINDOW@test`)
//! of every synthetic training window, deciding as the study's evaluation does (its comfort
//! margin and road guard), and the candidate with the highest mean reward per step, averaged
//! over the windows, is the run's checkpoint. The synthetic phases then train on the other
//! vehicles (`WINDOW@train`), and nothing of the test windows or the excerpt is read.
//!
//! The scores are written to `selection.json` in the run's directory and reused while the
//! candidates and the settings are the same.

use std::path::Path;
use std::time::Instant;

use pmp_common::env::EnvConfig;
use pmp_common::evaluate::evaluate_batched_with_progress;
use pmp_common::grid::GridMode;
use pmp_model::data::{DataSource, DatasetName};
use serde_json::{Value, json};

use super::super::evaluate::spread;
use super::super::policies::Named;
use super::{Plan, ReproduceArgs, read_json, write_json};
use pmp_cli::progress::Progress;

/// File of the scores in a run's directory.
pub(super) const SELECTION_FILE: &str = "selection.json";

/// Scores `candidates` (checkpoint directories, the last one the curriculum's end) on the
/// validation vehicles and returns the best with the record of every score. Ties go to the
/// later candidate.
pub(super) fn select(
    args: &ReproduceArgs,
    ddqn: &pmp_cli::args::DdqnArgs,
    plan: &Plan,
    source: &DataSource,
    dir: &Path,
    candidates: &[String],
) -> anyhow::Result<(String, Value)> {
    let windows: Vec<String> = plan.train.iter().map(|w| format!("{w}@test")).collect();
    let settings = json!({
        "windows": windows,
        "episodes": args.eval_episodes,
        "comfort_margin": ddqn.comfort_margin,
        "road_guard": ddqn.road_guard,
    });
    let path = dir.join(SELECTION_FILE);
    if path.exists() {
        let cached: Value = read_json(&path)?;
        let same_candidates = cached["candidates"]
            .as_array()
            .map(|c| {
                c.iter()
                    .map(|v| v["checkpoint"].as_str())
                    .eq(candidates.iter().map(|c| Some(c.as_str())))
            })
            .unwrap_or(false);
        if same_candidates
            && cached["settings"] == settings
            && let Some(best) = cached["selected"].as_str()
        {
            println!("  reusing {}", path.display());
            return Ok((best.to_string(), cached));
        }
    }
    let mut targets = Vec::new();
    for w in &windows {
        let name = DatasetName::parse(w)?;
        let sc = source.scenario(&name)?;
        let eps = spread(&name.episodes(&sc), args.eval_episodes);
        targets.push((w.clone(), sc, eps));
    }
    let env = EnvConfig { mode: GridMode::PMP, ..EnvConfig::default() };
    let t = Instant::now();
    let pb = Progress::new(
        (candidates.len() * targets.len()) as u64,
        "checkpoints on the validation vehicles",
    );
    let mut scored = Vec::new();
    let mut best: Option<(f64, usize)> = None;
    for (i, ck) in candidates.iter().enumerate() {
        let policy = Named::load("ddqn", Some(Path::new(ck)))?
            .with_comfort_margin(Some(ddqn.comfort_margin))
            .with_road_guard(Some(ddqn.road_guard));
        let mut per_window = serde_json::Map::new();
        let mut sum = 0.0;
        for (w, sc, eps) in &targets {
            let m =
                evaluate_batched_with_progress(sc, &env, eps, |k| policy.make_lanes(k), &|| {})?
                    .finish();
            per_window.insert(w.clone(), json!(m.all.mean_reward));
            sum += m.all.mean_reward;
            pb.inc(1);
        }
        let score = sum / targets.len().max(1) as f64;
        if best.is_none_or(|(b, _)| score >= b) {
            best = Some((score, i));
        }
        scored.push(json!({ "checkpoint": ck, "score": score, "windows": per_window }));
    }
    pb.finish();
    let (score, i) = best.ok_or_else(|| anyhow::anyhow!("no checkpoint to choose from"))?;
    let selected = candidates[i].clone();
    println!(
        "  checkpoint chosen on validation ({} candidates, {} windows' held-out vehicles, {:.0} s): {} ({score:.3} per step; the last: {:.3})",
        candidates.len(),
        targets.len(),
        t.elapsed().as_secs_f64(),
        Path::new(&selected)
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
        scored.last().and_then(|v| v["score"].as_f64()).unwrap_or(f64::NAN),
    );
    let record = json!({
        "settings": settings,
        "candidates": scored,
        "selected": selected,
        "selected_score": score,
    });
    write_json(&path, &record)?;
    Ok((selected, record))
}
