//! The report's sections on the data, the encoder and the reward: the calibration checks of
//! every window, the synthetic window beside the real excerpt, the linear probe of the frozen
//! encoder, and every policy's reward term by term.

use std::path::{Path, PathBuf};

use serde_json::Value;

use super::cells::{entries, f, spread_cell};
use super::doc::Doc;

/// The calibration checks of every window against the paper's tables, and the synthetic
/// window beside the real excerpt (distances and distribution functions).
pub(super) fn synthetic_traffic_section(
    doc: &mut Doc,
    report: &Value,
    tables: &[&Value],
    col_name: &dyn Fn(&Value) -> String,
    figs: &Path,
    written: &mut Vec<PathBuf>,
) -> anyhow::Result<()> {
    doc.h(2, "3b. Traffic against NGSIM: the paper's per-window statistics");
    doc.p("Each window's speeds, rule-based decision shares, logged drivers' near collisions and sample count (scaled to 15 minutes) against the paper's value for the window of the same name, with the calibration's tolerance (docs/design.md, \"Synthetic traffic\"; `pmp data calibrate` prints the same checks). US-101 07:50's mean speed is the real excerpt's, the paper's being a misprint.");
    let mut rows = Vec::new();
    let (mut pass, mut total) = (0, 0);
    for t in tables {
        for c in t["calibration"].as_array().into_iter().flatten() {
            let ok = c["pass"].as_bool().unwrap_or(false);
            pass += usize::from(ok);
            total += 1;
            let tol: Option<pmp_common::synth::calibrate::Tolerance> =
                serde_json::from_value(c["tolerance"].clone()).ok();
            rows.push(vec![
                col_name(t),
                c["quantity"].as_str().unwrap_or("").to_string(),
                format!("{:.3}", f(&c["value"])),
                format!("{:.3}", f(&c["target"])),
                tol.map_or("–".into(), |t| t.describe()),
                if ok { "yes".into() } else { "**no**".into() },
            ]);
        }
    }
    if rows.is_empty() {
        return Ok(());
    }
    doc.p(format!("{pass} of {total} checks within tolerance."));
    doc.table(
        ["Window", "Quantity", "Measured", "Paper", "Tolerance", "Within"]
            .map(String::from)
            .to_vec(),
        rows,
    );
    let c = &report["synthetic_vs_real"];
    if !c.is_object() {
        return Ok(());
    }
    doc.h(
        2,
        "3c. Synthetic against real: the synthetic US-101 07:50 window beside the real excerpt",
    );
    doc.p("Two-sample Kolmogorov–Smirnov distance (the largest gap between the two distribution functions; 0 is identical, 1 disjoint) per distribution; the figures draw both distribution functions from the 1st to the 99th percentile. Acceleration is the speed difference over ±0.5 s in both; time headway is the gap to the nearest vehicle ahead within half a lane, for moving vehicles. The excerpt is a selection of about a fifth of the vehicles, so its headways are longer than the full traffic's: that row compares in kind only.");
    let names = ["speed (m/s)", "acceleration (m/s²)", "time headway (s)"];
    let keys = ["speed", "accel", "time_headway"];
    let mut rows = Vec::new();
    for (i, (name, key)) in names.iter().zip(keys).enumerate() {
        let q = &c["quantiles"][i];
        let med = |k: usize| q[k].as_array().and_then(|a| a.get(50)).map_or(f64::NAN, f);
        rows.push(vec![
            name.to_string(),
            format!("{:.3}", f(&c["ks"][key])),
            format!("{:.2}", med(0)),
            format!("{:.2}", med(1)),
            format!("{} / {}", c["samples"][i][0], c["samples"][i][1]),
        ]);
    }
    rows.push(vec![
        "lane changes per vehicle-km".into(),
        "–".into(),
        format!("{:.2}", f(&c["lane_changes_per_km"][0])),
        format!("{:.2}", f(&c["lane_changes_per_km"][1])),
        "–".into(),
    ]);
    doc.table(
        [
            "Distribution",
            "KS distance",
            "synthetic median",
            "real median",
            "samples (synthetic / real)",
        ]
        .map(String::from)
        .to_vec(),
        rows,
    );
    for (i, (name, key)) in names.iter().zip(keys).enumerate() {
        let series: Vec<pmp_viz::Series> = ["synthetic", "real NGSIM excerpt"]
            .iter()
            .enumerate()
            .map(|(k, label)| {
                // The 1st to the 99th percentile: NGSIM's speed series has jumps whose
                // differences (±25 m/s²) would squeeze the rest of the curve into a line.
                let pts = c["quantiles"][i][k]
                    .as_array()
                    .map(|a| {
                        let n = a.len().max(2) - 1;
                        let (lo, hi) = (n / 100, n - n / 100);
                        a.iter()
                            .enumerate()
                            .filter(|(j, _)| (lo..=hi).contains(j))
                            .map(|(j, v)| (f(v), j as f64 / n as f64))
                            .collect()
                    })
                    .unwrap_or_default();
                pmp_viz::Series::new(*label, pts)
            })
            .collect();
        let slug = key.replace('_', "-");
        let stem = figs.join(format!("synthetic-vs-real-{slug}"));
        let title = format!("Distribution of {name}");
        written.extend(pmp_viz::png_and_svg(&stem, |p| {
            pmp_viz::line_chart(&series, &title, name, "share of samples ≤ x", p)
        })?);
        doc.img(&format!("figures/synthetic-vs-real-{slug}.png"), &title);
    }
    Ok(())
}

/// The linear probe of the DDQN's frozen encoders (the PMP imitation networks', or the plain
/// PMP networks of `--encoder-training plain`): per quantity, the mean over seeds with its
/// range, trained against untrained.
pub(super) fn encoder_probe_section(doc: &mut Doc, report: &Value) {
    let probes: Vec<&Value> = report["encoder_probe"].as_array().into_iter().flatten().collect();
    let Some(first) = probes.first() else { return };
    let encoder = match report["plan"]["settings"]["encoder_training"].as_str() {
        Some("plain") => {
            "the DDQN's encoder (a PMP network trained without the pruning, `--encoder-training plain`)"
        }
        _ => "the PMP imitation encoder (the DDQN's)",
    };
    doc.h(2, "What the frozen encoder carries: a linear probe");
    doc.p(format!(
        "Ridge regressions from the embedding of {encoder}, fitted on 80 % of the vehicles of {} (a test window: no imitation network trained on it) and scored on the other 20 % (`pmp eval encoder`). Decisions are read by the argmax of a one-hot regression (accuracy; the baseline is the majority class), continuous quantities by R² (the baseline, the training mean, scores 0). The untrained column is an encoder of the same shape with its initial weights: what the training added is the difference. Mean over {} seeds, range in brackets.",
        first["report"]["window"].as_str().unwrap_or(""),
        probes.len()
    ));
    let rows_of = |p: &Value| p["report"]["rows"].as_array().cloned().unwrap_or_default();
    let n = rows_of(first).len();
    let mut rows = Vec::new();
    for i in 0..n {
        let col = |key: &str| -> Vec<f64> {
            probes
                .iter()
                .map(|p| f(&rows_of(p).get(i).map_or(Value::Null, |r| r[key].clone())))
                .collect()
        };
        let r0 = &rows_of(first)[i];
        rows.push(vec![
            r0["quantity"].as_str().unwrap_or("").to_string(),
            r0["metric"].as_str().unwrap_or("").to_string(),
            spread_cell(&col("trained"), 3, ""),
            spread_cell(&col("untrained"), 3, ""),
            format!("{:.3}", f(&r0["baseline"])),
        ]);
    }
    doc.table(
        ["Quantity", "Metric", "Trained encoder", "Untrained encoder", "Baseline"]
            .map(String::from)
            .to_vec(),
        rows,
    );
    let scale = |key: &str| -> Vec<f64> {
        probes.iter().map(|p| f(&p["report"]["embedding"][key])).collect()
    };
    if probes.iter().all(|p| p["report"]["embedding"].is_object()) {
        doc.p(format!(
            "The embedding's scale on the same samples (the head reads it beside the ego state, whose values are of order 1): mean norm {}, unit standard deviation {} on the mean, units constant over the samples (dead) {}.",
            spread_cell(&scale("mean_norm"), 2, ""),
            spread_cell(&scale("mean_unit_std"), 3, ""),
            spread_cell(&scale("constant_units"), 0, ""),
        ));
    }
}

/// Every policy's mean reward per step split into Algorithm 2's terms, beside how far it drives
/// from its recorded vehicle and how much faster: one table per dataset (`(key, label)`), the
/// mean over seeds with the range for learned policies. Evaluations written before the terms
/// were recorded have none; the section is left out then.
pub(super) fn reward_terms_section(
    doc: &mut Doc,
    report: &Value,
    datasets: &[(String, String)],
    rows: &[&str],
) {
    let has = |e: &&Value| e["metrics"]["all"]["detail"].is_object();
    if !report["evaluations"].as_array().into_iter().flatten().any(|e| has(&e)) {
        return;
    }
    doc.h(2, "9. Where the reward comes from: Algorithm 2 term by term");
    doc.p("All steps of the same evaluations as above: mean per step of the reward and of its three terms (distance to the other vehicles `r_dis`, imitation `r_imit`, which grows with the distance from the recorded vehicle, and off road `r_off_road`), the mean distance from the ego to its recorded vehicle at the same frame and the mean speed difference from it. The logged drivers replay the human decisions through the ego's unicycle, so they too drift from the recorded positions.");
    let mut cols =
        vec![("r_dis", 3), ("r_imit", 3), ("r_off_road", 3), ("log_gap_m", 1), ("speed_diff", 2)];
    let mut headers = vec![
        "Policy",
        "Reward",
        "r_dis",
        "r_imit",
        "r_off_road",
        "From recorded (m)",
        "Speed − recorded (m/s)",
    ];
    // Reports of runs from before the jerk's axes were measured leave those columns out.
    let axes = |e: &Value| e["metrics"]["all"]["detail"]["jerk_lateral_pct"].is_number();
    if report["evaluations"].as_array().into_iter().flatten().any(axes) {
        cols.extend([("jerk_lateral_pct", 1), ("jerk_longitudinal_pct", 1)]);
        headers.extend(["Jerk, lateral (% of steps)", "Jerk, longitudinal (% of steps)"]);
        doc.p("The last two columns split the uncomfortable steps by axis: a step whose lateral index moved by more than one place from the step before (same lane → hard left, soft left → soft right), and one whose longitudinal index did (accelerate → decelerate, cruise → brake); a step can count on both.");
    }
    // Reports from before the rear share was measured leave its column out.
    let rear = |e: &Value| e["metrics"]["all"]["detail"]["near_collision_rear_pct"].is_number();
    if report["evaluations"].as_array().into_iter().flatten().any(rear) {
        cols.push(("near_collision_rear_pct", 1));
        headers.push("Near collision from behind only (% of steps)");
        doc.p("The near-collision column of the paper's metric counts vehicles behind the ego as well as ahead; the last column is the share of steps whose near collision has vehicles behind only. The replayed traffic does not react, so these are mostly recorded followers that an ego lagging its recorded vehicle has fallen back onto.");
    }
    for (key, label) in datasets {
        let mut out = Vec::new();
        for row in rows {
            let es: Vec<&Value> = entries(report, key, row).into_iter().filter(has).collect();
            if es.is_empty() {
                continue;
            }
            // One value alone for a single run (spread_cell leaves the suffix out then); a value
            // an evaluation does not have (measured by a later version) is left out, "–" if none.
            let cell = |at: &dyn Fn(&Value) -> &Value, d: usize| {
                let v: Vec<f64> = es
                    .iter()
                    .map(|e| f(at(&e["metrics"]["all"])))
                    .filter(|x| x.is_finite())
                    .collect();
                spread_cell(&v, d, &format!(", {} seeds", v.len()))
            };
            let mut r = vec![row.to_string(), cell(&|m| &m["mean_reward"], 2)];
            for &(name, d) in &cols {
                r.push(cell(&|m| &m["detail"][name], d));
            }
            out.push(r);
        }
        if out.is_empty() {
            continue;
        }
        doc.h(3, label.clone());
        doc.table(headers.iter().map(|h| h.to_string()).collect(), out);
    }
}
