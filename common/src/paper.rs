//! The published numbers of the paper (Chowdhury et al., PMP-DRL), table by table, so that
//! reports can print them next to what this implementation measures. Window names use this
//! crate's spelling (`us-101:0750-0805`); every value is copied from the paper's LaTeX source.

use crate::labels::Distribution;

/// One row of a metrics table: average acceleration (m/s²), uncomfortable scenarios (%),
/// near collision (%).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricsRow {
    /// Average acceleration, m/s².
    pub avg_accel: f64,
    /// Uncomfortable (jerk) steps, percent.
    pub uncomfortable_pct: f64,
    /// Near-collision steps, percent.
    pub near_collision_pct: f64,
}

const fn row(avg_accel: f64, uncomfortable_pct: f64, near_collision_pct: f64) -> MetricsRow {
    MetricsRow { avg_accel, uncomfortable_pct, near_collision_pct }
}

const fn dist(v: [f64; 10], samples: u64) -> Distribution {
    Distribution {
        same_lane: v[0],
        hard_left: v[1],
        soft_left: v[2],
        hard_right: v[3],
        soft_right: v[4],
        accelerate: v[5],
        brake: v[6],
        cruise: v[7],
        decelerate: v[8],
        same_lane_cruise: v[9],
        samples,
    }
}

/// Table "Details of NGSIM traffic dataset": the rule-based decision distribution per window.
pub const LABELS: [(&str, Distribution); 6] = [
    (
        "us-101:0750-0805",
        dist([90.45, 0.26, 4.13, 0.12, 5.04, 13.65, 0.36, 79.79, 6.20, 70.62], 1_180_598),
    ),
    (
        "us-101:0805-0820",
        dist([90.51, 0.27, 4.13, 0.20, 4.89, 14.37, 0.75, 77.18, 7.70, 68.0], 1_403_095),
    ),
    (
        "us-101:0820-0835",
        dist([90.78, 0.18, 4.24, 0.19, 4.60, 15.44, 0.84, 75.36, 8.35, 66.52], 1_515_240),
    ),
    (
        "i-80:1600-1615",
        dist([90.55, 0.14, 3.20, 0.47, 5.64, 14.43, 0.80, 75.64, 9.13, 66.79], 1_262_678),
    ),
    (
        "i-80:1700-1715",
        dist([91.82, 0.37, 2.69, 1.04, 4.08, 14.65, 2.73, 72.36, 10.26, 65.59], 1_549_918),
    ),
    (
        "i-80:1715-1730",
        dist([92.34, 0.52, 2.36, 1.26, 3.53, 14.88, 3.82, 70.97, 10.33, 65.09], 1_753_791),
    ),
];

/// Table "Details of vehicle velocities for NGSIM dataset": (window, mean, std, p25, p50,
/// p75) in m/s. The paper's US-101 07:50 mean (4.827) repeats its I-80 17:15 value and does
/// not fit that column's percentiles; it is copied as printed.
pub const VELOCITY: [(&str, [f64; 5]); 6] = [
    ("us-101:0750-0805", [4.827, 3.623, 9.114, 11.963, 14.438]),
    ("us-101:0805-0820", [8.939, 4.089, 6.096, 9.153, 12.168]),
    ("us-101:0820-0835", [7.836, 3.672, 5.093, 8.035, 10.638]),
    ("i-80:1600-1615", [7.722, 4.061, 5.624, 7.483, 9.345]),
    ("i-80:1700-1715", [5.622, 3.889, 2.844, 4.877, 7.620]),
    ("i-80:1715-1730", [4.827, 3.623, 2.033, 4.234, 6.870]),
];

/// Table "PMP-DRL performance during training sequence": after each training dataset, in
/// order, (window, consensus, conflict).
pub const TRAINING_SEQUENCE: [(&str, MetricsRow, MetricsRow); 4] = [
    ("us-101:0750-0805", row(0.314, 37.349, 11.812), row(0.311, 37.675, 19.019)),
    ("i-80:1715-1730", row(0.229, 37.532, 7.538), row(0.242, 37.514, 16.445)),
    ("i-80:1600-1615", row(0.267, 37.508, 8.697), row(0.267, 37.508, 8.697)),
    ("us-101:0820-0835", row(0.269, 37.474, 7.991), row(0.271, 37.354, 13.931)),
];

/// Table "Near collision scenarios inside test dataset": (window, consensus %, conflict %).
pub const HUMAN_NEAR_COLLISION: [(&str, f64, f64); 2] = crate::evaluate::HUMAN_NEAR_COLLISION_PAPER;

/// Table "Comparative results": (test window, policy, consensus, conflict); policies are
/// `Rule based`, `Imitation` and `PMP-DRL`.
pub const COMPARATIVE: [(&str, &str, MetricsRow, MetricsRow); 6] = [
    ("i-80:1700-1715", "Rule based", row(0.089, 71.058, 7.235), row(0.070, 77.600, 15.435)),
    ("i-80:1700-1715", "Imitation", row(0.132, 57.325, 7.087), row(0.082, 73.766, 15.396)),
    ("i-80:1700-1715", "PMP-DRL", row(0.239, 37.481, 7.142), row(0.254, 37.330, 15.869)),
    ("us-101:0805-0820", "Rule based", row(0.082, 74.910, 9.323), row(0.034, 89.268, 14.998)),
    ("us-101:0805-0820", "Imitation", row(0.087, 73.245, 9.271), row(0.036, 88.678, 14.982)),
    ("us-101:0805-0820", "PMP-DRL", row(0.282, 37.553, 9.081), row(0.283, 37.474, 14.728)),
];

/// Table "Comparisons of the effectiveness of prediction" (the ablation): (test window,
/// model, consensus, conflict); models are `Imitation (P)`, `Imitation (PP)` and `PMP-DRL`.
pub const ABLATION: [(&str, &str, MetricsRow, MetricsRow); 6] = [
    ("i-80:1700-1715", "Imitation (P)", row(0.005, 95.688, 7.252), row(0.042, 86.281, 15.460)),
    ("i-80:1700-1715", "Imitation (PP)", row(0.086, 71.847, 7.230), row(0.070, 77.561, 15.440)),
    ("i-80:1700-1715", "PMP-DRL", row(0.239, 37.481, 7.142), row(0.254, 37.330, 15.869)),
    ("us-101:0805-0820", "Imitation (P)", row(0.002, 98.645, 9.308), row(0.013, 95.930, 14.978)),
    ("us-101:0805-0820", "Imitation (PP)", row(0.079, 75.829, 9.322), row(0.034, 89.275, 14.900)),
    ("us-101:0805-0820", "PMP-DRL", row(0.282, 37.553, 9.081), row(0.283, 37.474, 14.728)),
];

/// Trajectory prediction RMSE references of docs/design.md (the paper prints none of its own):
/// (name, RMSE in metres at 1, 2 and 3 s) on NGSIM, from Deo & Trivedi (2018).
pub const PREDICTION_RMSE: [(&str, [f64; 3]); 2] = [
    ("CS-LSTM (Deo & Trivedi 2018)", [0.61, 1.27, 2.09]),
    ("Constant velocity (Deo & Trivedi 2018)", [0.73, 1.78, 3.13]),
];

/// The paper's number for `window` in a `(window, …)` table.
pub fn lookup<'a, T>(table: &'a [(&str, T)], window: &str) -> Option<&'a T> {
    table.iter().find(|(w, _)| *w == window).map(|(_, v)| v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_columns_add_up_like_the_paper() {
        for (w, d) in &LABELS {
            let lat = d.same_lane + d.hard_left + d.soft_left + d.hard_right + d.soft_right;
            let lon = d.accelerate + d.brake + d.cruise + d.decelerate;
            assert!((lat - 100.0).abs() < 0.05, "{w}: lateral sums to {lat}");
            assert!((lon - 100.0).abs() < 0.05, "{w}: longitudinal sums to {lon}");
        }
        assert_eq!(lookup(&LABELS, "us-101:0750-0805"), Some(&crate::labels::PAPER_US101_0750));
        assert!(lookup(&VELOCITY, "us-101:0900-0915").is_none());
    }
}
