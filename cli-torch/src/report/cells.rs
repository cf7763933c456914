//! Reading `report.json`: the evaluations of a row on a dataset, the paper's value beside
//! ours, and the formatting of one table cell (a value with its interval, or a mean over
//! seeds with their range).

use pmp_common::paper::MetricsRow;
use serde_json::Value;

use super::doc::Doc;

pub(super) fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

pub(super) fn pct(v: f64) -> String {
    if v.is_finite() { format!("{v:.2}%") } else { "–".into() }
}

pub(super) const STATS: [(&str, &str, usize); 4] = [
    ("avg_accel", "Avg accel (m/s²)", 3),
    ("uncomfortable_pct", "Uncomfortable (%)", 1),
    ("near_collision_pct", "Near collision (%)", 1),
    ("off_road_pct", "Off road (%)", 1),
];

pub(super) fn paper_value(r: &MetricsRow, stat: &str) -> Option<f64> {
    match stat {
        "avg_accel" => Some(r.avg_accel),
        "uncomfortable_pct" => Some(r.uncomfortable_pct),
        "near_collision_pct" => Some(r.near_collision_pct),
        _ => None,
    }
}

/// The evaluations of one row (several seeds for learned policies) on one dataset.
pub(super) fn entries<'a>(report: &'a Value, dataset: &str, row: &str) -> Vec<&'a Value> {
    report["evaluations"]
        .as_array()
        .map(|a| {
            a.iter().filter(|v| v["dataset"] == dataset && v["policy"] == row).collect::<Vec<_>>()
        })
        .unwrap_or_default()
}

/// `value [lo, hi]` for one run, `mean (min–max, n seeds)` for several.
pub(super) fn cell(es: &[&Value], subset: &str, stat: &str, d: usize) -> String {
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

pub(super) fn mean_of(es: &[&Value], subset: &str, stat: &str) -> f64 {
    let v: Vec<f64> = es.iter().map(|e| f(&e["metrics"][subset][stat]["value"])).collect();
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

pub(super) fn window_label(report: &Value, w: &str) -> String {
    let cong = report["plan"]["congestion"]
        .as_array()
        .and_then(|a| a.iter().find(|c| c[0] == w))
        .and_then(|c| c[1].as_str());
    match cong {
        Some(c) => format!("{w} (synthetic, {c})"),
        None if w == crate::reproduce::EXCERPT_PHASE => {
            "real NGSIM excerpt, training vehicles".to_string()
        }
        None => w.to_string(),
    }
}

/// A comparison table on one dataset: rows × (consensus, conflict) × stats, ours next to
/// the paper's where it has one.
pub(super) fn comparison(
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

pub(super) fn capital(s: &str) -> String {
    let mut c = s.chars();
    c.next().map(|f| f.to_uppercase().collect::<String>() + c.as_str()).unwrap_or_default()
}

/// `i-80:1700-1715@test` → `I-80 17:00`; other names unchanged.
pub(super) fn short_label(d: &str) -> String {
    let w = d.split('@').next().unwrap_or(d);
    match w.split_once(':') {
        Some((site, range)) if range.len() == 9 && range.as_bytes()[4] == b'-' => {
            format!("{} {}:{}", site.to_uppercase(), &range[..2], &range[2..4])
        }
        _ => w.to_string(),
    }
}

/// The mean of `v` with its range, `mean (lo–hi<suffix>)`; a single value alone.
pub(super) fn spread_cell(v: &[f64], d: usize, suffix: &str) -> String {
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

/// The study's test windows (`plan.test`), in their order.
pub(super) fn test_windows(report: &Value) -> Vec<String> {
    report["plan"]["test"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_str().map(String::from)).collect())
        .unwrap_or_default()
}
