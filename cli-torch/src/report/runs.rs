//! The report's last sections: the imitation networks' accuracies, the frozen encoder's
//! probe (in `sections`) and the DDQN runs' budgets, throughput and final checkpoints.

use std::path::Path;

use serde_json::Value;

use super::cells::f;
use super::doc::Doc;
use super::sections::encoder_probe_section;

/// The imitation, encoder-probe and DDQN-run tables.
pub(super) fn run_sections(doc: &mut Doc, report: &Value) {
    // Imitation.
    doc.h(2, "Imitation networks");
    {
        let head = [
            "Grid",
            "Seed",
            "Lateral accuracy",
            "Longitudinal accuracy",
            "Joint accuracy",
            "Train samples",
            "Seconds",
        ]
        .map(String::from)
        .to_vec();
        let rows = report["imitation"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|r| {
                vec![
                    r["grid"].as_str().unwrap_or("").to_uppercase(),
                    r["seed"].to_string(),
                    format!("{:.3}", f(&r["lateral_accuracy"])),
                    format!("{:.3}", f(&r["longitudinal_accuracy"])),
                    format!("{:.3}", f(&r["joint_accuracy"])),
                    r["train_samples"].to_string(),
                    format!("{:.0}", f(&r["seconds"])),
                ]
            })
            .collect();
        doc.table(head, rows);
    }
    encoder_probe_section(doc, report);
    doc.h(2, "DDQN runs");
    {
        let head = [
            "Seed",
            "Updates",
            "Env steps",
            "Env steps/s",
            "Updates/s",
            "Policy lag",
            "Seconds",
            "Evaluated checkpoint",
        ]
        .map(String::from)
        .to_vec();
        let rows = report["ddqn_runs"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|r| {
                let s = &r["summary"];
                vec![
                    r["seed"].to_string(),
                    s["updates"].to_string(),
                    s["env_steps"].to_string(),
                    format!("{:.0}", f(&s["train_env_steps_per_s"])),
                    format!("{:.0}", f(&s["train_updates_per_s"])),
                    format!("{:.1}", f(&s["policy_lag_mean"])),
                    format!("{:.0}", f(&s["seconds"])),
                    format!(
                        "`{}`",
                        Path::new(r["checkpoint"].as_str().unwrap_or(""))
                            .file_name()
                            .map(|n| n.to_string_lossy().into_owned())
                            .unwrap_or_default()
                    ),
                ]
            })
            .collect();
        doc.table(head, rows);
        let chosen: Vec<&Value> = report["ddqn_runs"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|r| r["selection"].is_object())
            .collect();
        if !chosen.is_empty() {
            let scores: Vec<String> = chosen
                .iter()
                .map(|r| {
                    let sel = &r["selection"];
                    let last = sel["candidates"]
                        .as_array()
                        .and_then(|c| c.last())
                        .map_or(f64::NAN, |c| f(&c["score"]));
                    format!(
                        "seed {}: {:.3} against {:.3} for the last",
                        r["seed"],
                        f(&sel["selected_score"]),
                        last
                    )
                })
                .collect();
            doc.p(format!(
                "Each run's evaluated checkpoint is the best of its last phase's checkpoints by mean reward per step on the held-out vehicles of the synthetic training windows (`--select-checkpoint validation`; the synthetic phases trained on the other vehicles): {}.",
                scores.join("; ")
            ));
        }
    }
}
