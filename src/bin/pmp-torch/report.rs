//! The report of `pmp reproduce`: `report.md` and `report.html` in the paper's table layout,
//! each of our numbers next to the paper's, and the figures under `figures/` (PNG and SVG),
//! all drawn from `report.json`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use pmp_common::paper::{self, MetricsRow};
use pmp_viz::{BarGroup, Series};
use serde_json::Value;

mod sections;
use sections::{encoder_probe_section, reward_terms_section, synthetic_traffic_section};

/// Every policy row of the report's whole-study tables, in their order.
const POLICY_ROWS: [&str; 9] = [
    "Rule based",
    "Reactive planner",
    "Human (logged)",
    "Imitation (P)",
    "Imitation (PP)",
    "Imitation (PMP)",
    "PMP-DRL",
    crate::reproduce::ARGMAX_ROW,
    crate::reproduce::PAPER_SETUP_ROW,
];

/// One block of the document.
enum Block {
    Heading(usize, String),
    Para(String),
    Table(Vec<String>, Vec<Vec<String>>),
    Image(String, String),
}

#[derive(Default)]
struct Doc {
    blocks: Vec<Block>,
}

impl Doc {
    fn h(&mut self, level: usize, text: impl Into<String>) {
        self.blocks.push(Block::Heading(level, text.into()));
    }
    fn p(&mut self, text: impl Into<String>) {
        self.blocks.push(Block::Para(text.into()));
    }
    fn table(&mut self, head: Vec<String>, rows: Vec<Vec<String>>) {
        self.blocks.push(Block::Table(head, rows));
    }
    fn img(&mut self, path: &str, alt: &str) {
        self.blocks.push(Block::Image(path.into(), alt.into()));
    }

    fn markdown(&self) -> String {
        let mut s = String::new();
        for b in &self.blocks {
            match b {
                Block::Heading(l, t) => {
                    let _ = writeln!(s, "{} {t}\n", "#".repeat(*l));
                }
                Block::Para(t) => {
                    let _ = writeln!(s, "{t}\n");
                }
                Block::Table(head, rows) => {
                    let _ = writeln!(s, "| {} |", head.join(" | "));
                    let _ = writeln!(
                        s,
                        "|{}|",
                        head.iter().map(|_| "---").collect::<Vec<_>>().join("|")
                    );
                    for r in rows {
                        let _ = writeln!(s, "| {} |", r.join(" | "));
                    }
                    s.push('\n');
                }
                Block::Image(p, alt) => {
                    let _ = writeln!(s, "![{alt}]({p})\n");
                }
            }
        }
        s
    }

    fn html(&self, title: &str) -> String {
        let mut s = format!(
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title>\n<style>\
             body{{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.45;color:#222}}\
             table{{border-collapse:collapse;margin:1em 0;font-size:0.9em}}\
             th,td{{border:1px solid #ccc;padding:3px 8px;text-align:right}}\
             th{{background:#f3f3f3}} td:first-child,th:first-child{{text-align:left}}\
             img{{max-width:100%}} code{{background:#f5f5f5;padding:1px 3px}}\
             </style></head><body>\n",
            esc(title)
        );
        for b in &self.blocks {
            match b {
                Block::Heading(l, t) => {
                    let _ = writeln!(s, "<h{l}>{}</h{l}>", inline(t));
                }
                Block::Para(t) => {
                    let _ = writeln!(s, "<p>{}</p>", inline(t));
                }
                Block::Table(head, rows) => {
                    s.push_str("<table><thead><tr>");
                    for h in head {
                        let _ = write!(s, "<th>{}</th>", inline(h));
                    }
                    s.push_str("</tr></thead><tbody>\n");
                    for r in rows {
                        s.push_str("<tr>");
                        for c in r {
                            let _ = write!(s, "<td>{}</td>", inline(c));
                        }
                        s.push_str("</tr>\n");
                    }
                    s.push_str("</tbody></table>\n");
                }
                Block::Image(p, alt) => {
                    let _ = writeln!(s, "<p><img src=\"{}\" alt=\"{}\"></p>", esc(p), esc(alt));
                }
            }
        }
        s.push_str("</body></html>\n");
        s
    }
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// Escapes and turns Markdown's `**bold**` and `` `code` `` into HTML.
fn inline(s: &str) -> String {
    let e = esc(s);
    let mut out = String::new();
    for (i, part) in e.split("**").enumerate() {
        if i % 2 == 1 {
            let _ = write!(out, "<b>{part}</b>");
        } else {
            out.push_str(part);
        }
    }
    let mut o2 = String::new();
    for (i, part) in out.split('`').enumerate() {
        if i % 2 == 1 {
            let _ = write!(o2, "<code>{part}</code>");
        } else {
            o2.push_str(part);
        }
    }
    o2
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn pct(v: f64) -> String {
    if v.is_finite() { format!("{v:.2}%") } else { "–".into() }
}

const STATS: [(&str, &str, usize); 4] = [
    ("avg_accel", "Avg accel (m/s²)", 3),
    ("uncomfortable_pct", "Uncomfortable (%)", 1),
    ("near_collision_pct", "Near collision (%)", 1),
    ("off_road_pct", "Off road (%)", 1),
];

fn paper_value(r: &MetricsRow, stat: &str) -> Option<f64> {
    match stat {
        "avg_accel" => Some(r.avg_accel),
        "uncomfortable_pct" => Some(r.uncomfortable_pct),
        "near_collision_pct" => Some(r.near_collision_pct),
        _ => None,
    }
}

/// The evaluations of one row (several seeds for learned policies) on one dataset.
fn entries<'a>(report: &'a Value, dataset: &str, row: &str) -> Vec<&'a Value> {
    report["evaluations"]
        .as_array()
        .map(|a| {
            a.iter().filter(|v| v["dataset"] == dataset && v["policy"] == row).collect::<Vec<_>>()
        })
        .unwrap_or_default()
}

/// `value [lo, hi]` for one run, `mean (min–max, n seeds)` for several.
fn cell(es: &[&Value], subset: &str, stat: &str, d: usize) -> String {
    let vals: Vec<f64> = es.iter().map(|e| f(&e["metrics"][subset][stat]["value"])).collect();
    match vals.len() {
        0 => "–".into(),
        1 => {
            let ci = &es[0]["metrics"][subset][stat]["ci95"];
            format!("{:.d$} [{:.d$}, {:.d$}]", vals[0], f(&ci[0]), f(&ci[1]))
        }
        n => spread_cell(&vals, d, &format!(", {n} seeds")),
    }
}

fn mean_of(es: &[&Value], subset: &str, stat: &str) -> f64 {
    let v: Vec<f64> = es.iter().map(|e| f(&e["metrics"][subset][stat]["value"])).collect();
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

fn window_label(report: &Value, w: &str) -> String {
    let cong = report["plan"]["congestion"]
        .as_array()
        .and_then(|a| a.iter().find(|c| c[0] == w))
        .and_then(|c| c[1].as_str());
    match cong {
        Some(c) => format!("{w} (synthetic, {c})"),
        None => w.to_string(),
    }
}

/// A comparison table on one dataset: rows × (consensus, conflict) × stats, ours next to
/// the paper's where it has one.
fn comparison(
    doc: &mut Doc,
    report: &Value,
    dataset: &str,
    window: &str,
    rows: &[(&str, Option<&str>)],
    paper_table: &[(&str, &str, MetricsRow, MetricsRow)],
) {
    for (si, subset) in ["consensus", "conflict"].iter().enumerate() {
        let mut head = vec![format!("{} cases", capital(subset))];
        for (_, name, _) in STATS {
            head.push(name.to_string());
            if name != "Off road (%)" {
                head.push("paper".into());
            }
        }
        let mut out = Vec::new();
        for (row, paper_row) in rows {
            let es = entries(report, dataset, row);
            if es.is_empty() {
                continue;
            }
            let p = paper_row.and_then(|pr| {
                paper_table
                    .iter()
                    .find(|(w, n, _, _)| *w == window && *n == pr)
                    .map(|t| if si == 0 { t.2 } else { t.3 })
            });
            let mut r = vec![row.to_string()];
            for (stat, _, d) in STATS {
                r.push(cell(&es, subset, stat, d));
                if stat != "off_road_pct" {
                    r.push(
                        p.as_ref()
                            .and_then(|p| paper_value(p, stat))
                            .map_or_else(|| "–".into(), |v| format!("{v:.3}")),
                    );
                }
            }
            out.push(r);
        }
        doc.table(head, out);
    }
}

fn capital(s: &str) -> String {
    let mut c = s.chars();
    c.next().map(|f| f.to_uppercase().collect::<String>() + c.as_str()).unwrap_or_default()
}

/// Writes `report.md`, `report.html` and the figures under `out`; returns their paths.
pub fn write(report: &Value, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let figs = out.join("figures");
    std::fs::create_dir_all(&figs).with_context(|| format!("creating {}", figs.display()))?;
    let mut written = Vec::new();
    let mut doc = Doc::default();
    let plan = &report["plan"];
    let synthetic = plan["provenance"] == "synthetic";
    doc.h(1, "PMP-DRL: reproduction of the paper's study");
    doc.p(format!("**{}**", plan["data_note"].as_str().unwrap_or("")));
    doc.p(format!(
        "Command: `{}`. Finished in {:.0} s on this machine. Settings: `{}`.",
        report["command"].as_str().unwrap_or(""),
        f(&report["seconds"]),
        plan["settings"]
    ));
    doc.p(format!(
        "Curriculum: {}. Test: {}. Learned policies are trained {} time(s) with different \
         seeds; their rows give the mean over seeds with the range. Rows of one run give the \
         value with a bootstrap 95 % interval over episodes. \"paper\" columns are the \
         published numbers, as printed, for the window of the same name{}.",
        plan["train"]
            .as_array()
            .map(|a| a.iter().filter_map(|v| v.as_str()).collect::<Vec<_>>().join(" → "))
            .unwrap_or_default(),
        plan["test"]
            .as_array()
            .map(|a| a.iter().filter_map(|v| v.as_str()).collect::<Vec<_>>().join(", "))
            .unwrap_or_default(),
        plan["settings"]["seeds"],
        if synthetic {
            " (measured on NGSIM; ours on synthetic traffic, so they compare only in kind)"
        } else {
            ""
        }
    ));

    // Headline.
    doc.h(2, "Headline: every policy on the test windows, all steps");
    doc.p("Mean over seeds for learned policies (their range over seeds in the detailed tables below). Mean reward is Algorithm 2's per step; higher is better.");
    {
        let tests: Vec<String> = plan["test"]
            .as_array()
            .map(|a| a.iter().filter_map(|v| v.as_str().map(String::from)).collect())
            .unwrap_or_default();
        let mut datasets: Vec<(String, String)> =
            tests.iter().map(|d| (d.clone(), window_label(report, d))).collect();
        if report["excerpt_tables"].is_object() {
            datasets.push(("excerpt".into(), "real NGSIM excerpt".into()));
        }
        let mut head = vec!["Policy".to_string()];
        for (_, label) in &datasets {
            for what in ["uncomfortable %", "near collision %", "off road %", "mean reward"] {
                head.push(format!("{label}: {what}"));
            }
        }
        let mut rows = Vec::new();
        for row in POLICY_ROWS {
            let mut r = vec![row.to_string()];
            let mut any = false;
            for (d, _) in &datasets {
                let es = entries(report, d, row);
                any |= !es.is_empty();
                for stat in ["uncomfortable_pct", "near_collision_pct", "off_road_pct"] {
                    r.push(format!("{:.1}", mean_of(&es, "all", stat)));
                }
                let rw: Vec<f64> = es
                    .iter()
                    .map(|e| f(&e["metrics"]["all"]["mean_reward"]))
                    .filter(|x| x.is_finite())
                    .collect();
                r.push(if rw.is_empty() {
                    "–".into()
                } else {
                    format!("{:.2}", rw.iter().sum::<f64>() / rw.len() as f64)
                });
            }
            if any {
                rows.push(r);
            }
        }
        doc.table(head, rows);
    }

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
    synthetic_traffic_section(&mut doc, report, &tables, &col_name, &figs, &mut written)?;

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

    // 5. Training sequence.
    doc.h(2, "5. PMP-DRL after each curriculum phase (Table \"PMP-DRL performance during training sequence\")");
    doc.p("The learner evaluates the greedy DDQN on the test windows after every phase; each value is the mean over the test windows, then over seeds (range over seeds in brackets).");
    {
        let runs: Vec<&Value> =
            report["ddqn_runs"].as_array().map(|a| a.iter().collect()).unwrap_or_default();
        let phases =
            runs.first().and_then(|r| r["summary"]["phases"].as_array()).map_or(0, |a| a.len());
        for (si, subset) in ["consensus", "conflict"].iter().enumerate() {
            let mut head = vec![format!("{} cases: after", capital(subset))];
            for (stat, name, _) in &STATS {
                head.push(name.to_string());
                if *stat != "off_road_pct" {
                    head.push("paper".into());
                }
            }
            let mut rows = Vec::new();
            for k in 0..phases {
                let dataset =
                    runs[0]["summary"]["phases"][k]["dataset"].as_str().unwrap_or("").to_string();
                let paper_row = paper::TRAINING_SEQUENCE
                    .get(k)
                    .filter(|t| dataset.starts_with(t.0))
                    .map(|t| if si == 0 { t.1 } else { t.2 });
                let mut r = vec![format!("phase {}: {}", k + 1, window_label(report, &dataset))];
                for (stat, _, d) in &STATS {
                    let per_seed: Vec<f64> = runs
                        .iter()
                        .filter_map(|run| {
                            let ev = run["summary"]["phases"][k]["evaluation"].as_object()?;
                            let v: Vec<f64> = ev
                                .values()
                                .map(|e| f(&e["metrics"][*subset][*stat]))
                                .filter(|x| x.is_finite())
                                .collect();
                            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
                        })
                        .collect();
                    r.push(spread_cell(&per_seed, *d, ""));
                    if *stat != "off_road_pct" {
                        r.push(
                            paper_row
                                .and_then(|p| paper_value(&p, stat))
                                .map_or("–".into(), |v| format!("{v:.3}")),
                        );
                    }
                }
                rows.push(r);
            }
            doc.table(head, rows);
        }
    }

    // 6. Comparative.
    doc.h(2, "6. Comparative results (Table \"Comparative results\")");
    doc.p("Every policy drives the same episodes of each test window greedily. The reactive planner (present only, keeps gaps, changes lanes into safe gaps) and the logged human decisions are not in the paper; the rule-based policy plays the labels, which look 4–5 s into the recorded future.");
    let tests: Vec<String> = plan["test"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_str().map(String::from)).collect())
        .unwrap_or_default();
    let comp_rows: [(&str, Option<&str>); 5] = [
        ("Rule based", Some("Rule based")),
        ("Reactive planner", None),
        ("Imitation (PMP)", Some("Imitation")),
        ("PMP-DRL", Some("PMP-DRL")),
        ("Human (logged)", None),
    ];
    for d in &tests {
        let w = d.split('@').next().unwrap_or(d);
        doc.h(3, window_label(report, d));
        comparison(&mut doc, report, d, w, &comp_rows, &paper::COMPARATIVE);
    }

    // 7. Ablation.
    doc.h(2, "7. Ablation: what the predicted future adds (Table \"Comparisons of the effectiveness of prediction\")");
    doc.p("Imitation networks trained on present-only (P), past + present (PP) and past + predicted future (PMP) grids, against PMP-DRL; and PMP-DRL with the paper's state and target (grid embedding only, one-step target: `--ego-state false --n-step 1`, everything else as the default), which shows what those two departures from the paper buy.");
    let abl_rows: [(&str, Option<&str>); 5] = [
        ("Imitation (P)", Some("Imitation (P)")),
        ("Imitation (PP)", Some("Imitation (PP)")),
        ("Imitation (PMP)", None),
        ("PMP-DRL", Some("PMP-DRL")),
        (crate::reproduce::PAPER_SETUP_ROW, None),
    ];
    for d in &tests {
        let w = d.split('@').next().unwrap_or(d);
        doc.h(3, window_label(report, d));
        comparison(&mut doc, report, d, w, &abl_rows, &paper::ABLATION);
    }

    // 8. Real excerpt.
    if report["excerpt_tables"].is_object() {
        doc.h(2, "8. Every policy on the real NGSIM excerpt");
        doc.p(format!(
            "The US-101 07:50–08:05 excerpt shipped with pmp (real NGSIM, {} vehicles). No model above saw it in training. The paper has no numbers for this exact set (07:50 is one of its training windows).",
            report["excerpt_tables"]["vehicles"]
        ));
        let rows: Vec<(&str, Option<&str>)> = comp_rows
            .iter()
            .chain(abl_rows.iter().take(2))
            .chain(abl_rows.iter().skip(4))
            .copied()
            .map(|(r, _)| (r, None))
            .collect();
        comparison(&mut doc, report, "excerpt", "", &rows, &[]);
    }

    {
        let mut datasets: Vec<(String, String)> =
            tests.iter().map(|d| (d.clone(), window_label(report, d))).collect();
        if report["excerpt_tables"].is_object() {
            datasets.push(("excerpt".into(), "real NGSIM excerpt".into()));
        }
        reward_terms_section(&mut doc, report, &datasets, &POLICY_ROWS);
    }

    // Figures: metric bars.
    doc.h(2, "Figures");
    let bar_rows = [
        "Rule based",
        "Reactive planner",
        "Imitation (P)",
        "Imitation (PP)",
        "Imitation (PMP)",
        "PMP-DRL",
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
    encoder_probe_section(&mut doc, report);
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
            "Final checkpoint",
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
    }

    let md = out.join("report.md");
    std::fs::write(&md, doc.markdown()).with_context(|| format!("writing {}", md.display()))?;
    let html = out.join("report.html");
    std::fs::write(&html, doc.html("PMP-DRL reproduction report"))
        .with_context(|| format!("writing {}", html.display()))?;
    written.insert(0, html);
    written.insert(0, md);
    Ok(written)
}

/// `i-80:1700-1715@test` → `I-80 17:00`; other names unchanged.
fn short_label(d: &str) -> String {
    let w = d.split('@').next().unwrap_or(d);
    match w.split_once(':') {
        Some((site, range)) if range.len() == 9 && range.as_bytes()[4] == b'-' => {
            format!("{} {}:{}", site.to_uppercase(), &range[..2], &range[2..4])
        }
        _ => w.to_string(),
    }
}

/// The mean of `v` with its range, `mean (lo–hi<suffix>)`; a single value alone.
fn spread_cell(v: &[f64], d: usize, suffix: &str) -> String {
    match v.len() {
        0 => "–".into(),
        1 => format!("{:.d$}", v[0]),
        n => {
            let mean = v.iter().sum::<f64>() / n as f64;
            let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            format!("{mean:.d$} ({lo:.d$}–{hi:.d$}{suffix})")
        }
    }
}
