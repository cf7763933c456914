//! The report's figures: every metric as grouped bars per test window and subset, and the
//! training curves of every seed (loss, Q, TD error, returns, reward terms, ε, throughput,
//! policy lag).

use std::path::{Path, PathBuf};

use pmp_viz::{BarGroup, Series};
use serde_json::Value;

use super::cells::{STATS, entries, f, mean_of, short_label, test_windows};
use super::doc::Doc;

/// The metric bars: each policy's value with its interval (one run) or range (seeds).
pub(super) fn metric_figures(
    doc: &mut Doc,
    report: &Value,
    figs: &Path,
    written: &mut Vec<PathBuf>,
) -> anyhow::Result<()> {
    let tests = test_windows(report);
    // Figures: metric bars.
    doc.h(2, "Figures");
    let bar_rows = [
        "Rule based",
        "Reactive planner",
        "Car-follower (ego state)",
        "Imitation (P)",
        "Imitation (PP)",
        "Imitation (PMP)",
        "PMP-DRL",
        super::super::reproduce::ENSEMBLE_ROW,
        "Human (logged)",
    ];
    let mut datasets: Vec<(String, String)> =
        tests.iter().map(|d| (d.clone(), d.clone())).collect();
    if report["excerpt_tables"].is_object() {
        datasets.push(("excerpt".into(), "excerpt".into()));
    }
    for (stat, title, _) in &STATS {
        let mut groups: Vec<BarGroup> = Vec::new();
        for (d, label) in &datasets {
            for subset in ["consensus", "conflict"] {
                let mut bars = Vec::new();
                for row in bar_rows {
                    let es = entries(report, d, row);
                    if es.is_empty() {
                        continue;
                    }
                    let v = mean_of(&es, subset, stat);
                    let ci = if es.len() == 1 {
                        let c = &es[0]["metrics"][subset][stat]["ci95"];
                        Some((f(&c[0]), f(&c[1])))
                    } else {
                        let vals: Vec<f64> =
                            es.iter().map(|e| f(&e["metrics"][subset][*stat]["value"])).collect();
                        Some((
                            vals.iter().copied().fold(f64::INFINITY, f64::min),
                            vals.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                        ))
                    };
                    if v.is_finite() {
                        bars.push((
                            row.to_string(),
                            v,
                            ci.filter(|c| c.0.is_finite() && c.1.is_finite()),
                        ));
                    }
                }
                let sub = if subset == "consensus" { "cons." } else { "confl." };
                groups.push((format!("{} {sub}", short_label(label)), bars));
            }
        }
        let stem = figs.join(format!("metrics-{}", stat.replace('_', "-")));
        written
            .extend(pmp_viz::png_and_svg(&stem, |p| pmp_viz::bar_chart(&groups, title, title, p))?);
        doc.img(&format!("figures/metrics-{}.png", stat.replace('_', "-")), title);
    }
    doc.p("Whiskers: bootstrap 95 % interval over episodes for one run, the range over seeds for learned policies.");
    Ok(())
}

/// The training curves, one line per seed, for every curve with points.
pub(super) fn training_figures(
    doc: &mut Doc,
    report: &Value,
    figs: &Path,
    written: &mut Vec<PathBuf>,
) -> anyhow::Result<()> {
    // Training curves.
    let curves: [(&str, &str, &str, &str); 10] = [
        ("loss", "updates", "Huber loss (moving average)", "updates"),
        ("mean_q", "updates", "Mean Q of the sampled actions (moving average)", "updates"),
        ("td_error", "updates", "Mean absolute TD error (moving average)", "updates"),
        ("mean_return", "env_steps", "Episode return (moving average)", "environment steps"),
        (
            "r_dis",
            "env_steps",
            "r_dis per step, policy episodes (moving average)",
            "environment steps",
        ),
        (
            "r_imit",
            "env_steps",
            "r_imit per step, policy episodes (moving average)",
            "environment steps",
        ),
        (
            "r_off_road",
            "env_steps",
            "r_off_road per step, policy episodes (moving average)",
            "environment steps",
        ),
        ("epsilon", "env_steps", "Exploration ε (actors' mean)", "environment steps"),
        ("updates_per_s", "t_s", "Learner updates per second", "seconds"),
        ("policy_lag", "t_s", "Policy lag (updates behind the learner)", "seconds"),
    ];
    for (key, x, title, xl) in curves {
        let series: Vec<Series> = report["ddqn_runs"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|r| {
                let pts = r["curve"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(|p| (f(&p[x]), f(&p[key])))
                    .filter(|p| p.0.is_finite() && p.1.is_finite())
                    .collect();
                Series::new(format!("seed {}", r["seed"]), pts)
            })
            .collect();
        if series.iter().all(|s| s.points.is_empty()) {
            continue;
        }
        let stem = figs.join(format!("training-{}", key.replace('_', "-")));
        written.extend(pmp_viz::png_and_svg(&stem, |p| {
            pmp_viz::line_chart(&series, title, xl, title, p)
        })?);
        doc.img(&format!("figures/training-{}.png", key.replace('_', "-")), title);
    }
    Ok(())
}
