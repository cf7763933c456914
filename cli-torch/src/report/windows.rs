//! The report's sections on the data: decision shares (1), velocities (2), the logged
//! drivers' near collisions (3), the traffic against NGSIM (3b, 3c, in `sections`) and the
//! trajectory predictor's RMSE (4).

use std::path::{Path, PathBuf};

use pmp_common::paper;
use pmp_viz::Series;
use serde_json::Value;

use super::cells::{f, pct, window_label};
use super::doc::Doc;
use super::sections::synthetic_traffic_section;

/// Sections 1–3c: every window's decision shares, velocities and logged near collisions,
/// training windows first, each column beside the paper's window of the same name.
pub(super) fn window_sections(
    doc: &mut Doc,
    report: &Value,
    figs: &Path,
    written: &mut Vec<PathBuf>,
) -> anyhow::Result<()> {
    let plan = &report["plan"];
    // 1. Labels.
    doc.h(2, "1. Decision distribution (Table \"Details of NGSIM traffic dataset\")");
    doc.p("Rule-based decisions of every (vehicle, frame), in percent of samples: the training windows, then the test windows.");
    let mut tables: Vec<&Value> =
        report["data_tables"].as_array().map(|a| a.iter().collect()).unwrap_or_default();
    if let Some(x) = report["excerpt_tables"].as_object().map(|_| &report["excerpt_tables"]) {
        tables.push(x);
    }
    let is_excerpt = |t: &Value| {
        report["excerpt_tables"].is_object() && std::ptr::eq(t, &report["excerpt_tables"])
    };
    let col_name = |t: &Value| {
        let w = t["window"].as_str().unwrap_or("");
        if is_excerpt(t) { format!("{w} (real NGSIM excerpt)") } else { window_label(report, w) }
    };
    let in_train = |t: &Value| {
        plan["train"]
            .as_array()
            .into_iter()
            .flatten()
            .any(|d| d.as_str().and_then(|d| d.split('@').next()) == t["window"].as_str())
            && !is_excerpt(t)
    };
    let groups: Vec<Vec<&Value>> = vec![
        tables.iter().copied().filter(|t| in_train(t)).collect(),
        tables.iter().copied().filter(|t| !in_train(t)).collect(),
    ];
    let groups: Vec<Vec<&Value>> = groups.into_iter().filter(|g| !g.is_empty()).collect();
    for tables in &groups {
        {
            let mut head = vec!["Decision".to_string()];
            for t in tables.iter() {
                head.push(col_name(t));
                head.push("paper".into());
            }
            let names = pmp_common::labels::Distribution::default().rows().map(|r| r.0);
            let mut rows = Vec::new();
            for (i, name) in names.iter().enumerate() {
                let mut r = vec![name.to_string()];
                for t in tables.iter() {
                    let d: pmp_common::labels::Distribution =
                        serde_json::from_value(t["rule"].clone()).unwrap_or_default();
                    r.push(pct(d.rows()[i].1));
                    let w = t["window"].as_str().unwrap_or("");
                    r.push(
                        paper::lookup(&paper::LABELS, w)
                            .map_or("–".into(), |p| pct(p.rows()[i].1)),
                    );
                }
                rows.push(r);
            }
            let mut r = vec!["Total samples".to_string()];
            for t in tables.iter() {
                r.push(t["rows"].to_string());
                let w = t["window"].as_str().unwrap_or("");
                r.push(
                    paper::lookup(&paper::LABELS, w)
                        .map_or("–".into(), |p| p.samples.to_string()),
                );
            }
            rows.push(r);
            let mut r = vec!["Consensus (human = rule)".to_string()];
            for t in tables.iter() {
                r.push(pct(f(&t["consensus_pct"])));
                r.push("–".into());
            }
            rows.push(r);
            doc.table(head, rows);
        }
    }

    // 2. Velocities.
    doc.h(2, "2. Vehicle velocities (Table \"Details of vehicle velocities for NGSIM dataset\")");
    for tables in &groups {
        {
            let mut head = vec!["m/s".to_string()];
            for t in tables.iter() {
                head.push(col_name(t));
                head.push("paper".into());
            }
            let mut rows = Vec::new();
            for (i, (name, key)) in [
                ("Mean", "mean"),
                ("Std", "std"),
                ("25 percentile", "p25"),
                ("50 percentile", "p50"),
                ("75 percentile", "p75"),
            ]
            .iter()
            .enumerate()
            {
                let mut r = vec![name.to_string()];
                for t in tables.iter() {
                    r.push(format!("{:.3}", f(&t["velocity"][key])));
                    let w = t["window"].as_str().unwrap_or("");
                    r.push(
                        paper::lookup(&paper::VELOCITY, w)
                            .map_or("–".into(), |p| format!("{:.3}", p[i])),
                    );
                }
                rows.push(r);
            }
            doc.table(head, rows);
        }
    }

    // 3. Human near collisions.
    doc.h(2, "3. Near collisions of the logged drivers (Table \"Near collision scenarios inside test dataset\")");
    {
        let head = ["Window", "Consensus (%)", "paper", "Conflict (%)", "paper", "Steps"]
            .map(String::from)
            .to_vec();
        let mut rows = Vec::new();
        for t in &tables {
            let n = &t["human_near_collision"];
            let w = t["window"].as_str().unwrap_or("");
            let p = paper::HUMAN_NEAR_COLLISION.iter().find(|r| r.0 == w);
            rows.push(vec![
                col_name(t),
                format!("{:.3}", f(&n["consensus_pct"])),
                p.map_or("–".into(), |p| format!("{:.3}", p.1)),
                format!("{:.3}", f(&n["conflict_pct"])),
                p.map_or("–".into(), |p| format!("{:.3}", p.2)),
                n["steps"].to_string(),
            ]);
        }
        doc.table(head, rows);
    }

    // 3b. How close the windows are to NGSIM.
    synthetic_traffic_section(doc, report, &tables, &col_name, figs, written)?;
    Ok(())
}

/// Section 4: the MNN's and constant velocity's displacement RMSE by horizon, with a figure.
pub(super) fn predictor_section(
    doc: &mut Doc,
    report: &Value,
    figs: &Path,
    written: &mut Vec<PathBuf>,
) -> anyhow::Result<()> {
    // 4. Predictor.
    doc.h(2, "4. Trajectory prediction RMSE by horizon (MNN against constant velocity)");
    doc.p("Displacement RMSE in metres of the Memory Neuron Network trained on the curriculum's windows, on every vehicle of the test windows, next to constant velocity on the same rows. The paper prints no RMSE; the reference rows are the NGSIM numbers docs/design.md cites.");
    let mut rmse_series = Vec::new();
    {
        let head = ["Data", "MNN 1 s", "MNN 2 s", "MNN 3 s", "CV 1 s", "CV 2 s", "CV 3 s"]
            .map(String::from)
            .to_vec();
        let mut rows = Vec::new();
        for r in report["prediction_rmse"].as_array().into_iter().flatten() {
            let w = r["window"].as_str().unwrap_or("");
            let label = if r["data"] == "ngsim-excerpt" {
                format!("{w} (real NGSIM excerpt)")
            } else {
                window_label(report, w)
            };
            let m = &r["report"]["mnn_rmse_m"];
            let c = &r["report"]["cv_rmse_m"];
            let mut row = vec![label.clone()];
            for i in 0..3 {
                row.push(format!("{:.2}", f(&m[i])));
            }
            for i in 0..3 {
                row.push(format!("{:.2}", f(&c[i])));
            }
            rows.push(row);
            let pts = |a: &Value| {
                (0..3)
                    .map(|i| ((i + 1) as f64, f(&a[i])))
                    .filter(|p| p.1.is_finite())
                    .collect::<Vec<_>>()
            };
            rmse_series.push(Series::new(format!("MNN, {label}"), pts(m)));
            rmse_series.push(Series::new(format!("CV, {label}"), pts(c)));
        }
        for (name, v) in paper::PREDICTION_RMSE {
            rows.push(vec![
                format!("{name}, NGSIM"),
                format!("{:.2}", v[0]),
                format!("{:.2}", v[1]),
                format!("{:.2}", v[2]),
                "–".into(),
                "–".into(),
                "–".into(),
            ]);
            rmse_series.push(Series::new(name, (0..3).map(|i| ((i + 1) as f64, v[i])).collect()));
        }
        doc.table(head, rows);
    }
    if rmse_series.iter().any(|s| !s.points.is_empty()) {
        let stem = figs.join("prediction-rmse");
        written.extend(pmp_viz::png_and_svg(&stem, |p| {
            pmp_viz::line_chart(
                &rmse_series,
                "Trajectory prediction RMSE by horizon",
                "horizon (s)",
                "RMSE (m)",
                p,
            )
        })?);
        doc.img("figures/prediction-rmse.png", "RMSE by horizon");
    }
    Ok(())
}
