use super::*;
use crate::action::{Lateral, Longitudinal};

fn step(consensus: bool, accel: f64, jerk: bool, near: bool) -> StepOutcome {
    StepOutcome {
        consensus,
        accel,
        jerk,
        near_collision: near,
        off_road: false,
        reward: accel,
        detail: Detail { r_dis: accel, log_gap_m: 2.0 * accel, ..Detail::default() },
    }
}

/// Two episodes: 4 consensus and 2 conflict steps in the first, 1 conflict in the second.
fn sample() -> Vec<Vec<StepOutcome>> {
    vec![
        vec![
            step(true, 1.0, false, false),
            step(true, -1.0, true, false),
            step(false, 3.0, true, true),
            step(true, 0.5, false, true),
            StepOutcome { off_road: true, ..step(true, 0.5, false, false) },
            step(false, -3.0, false, false),
        ],
        vec![step(false, 0.3, true, true)],
    ]
}

fn fill(episodes: &[Vec<StepOutcome>]) -> MetricsAccumulator {
    let mut acc = MetricsAccumulator::new();
    for e in episodes {
        for s in e {
            acc.add(s);
        }
        acc.end_episode();
    }
    acc
}

fn close(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-12, "{a} != {b}");
}

#[test]
fn hand_made_sequence() {
    let m = fill(&sample()).finish();
    assert_eq!(m.episodes, 2);
    // Consensus: accel 1, −1, 0.5, 0.5; one jerk; one near collision; one off road.
    assert_eq!(m.consensus.steps, 4);
    close(m.consensus.avg_accel, 1.0 / 4.0);
    close(m.consensus.uncomfortable_pct, 25.0);
    close(m.consensus.near_collision_pct, 25.0);
    close(m.consensus.off_road_pct, 25.0);
    close(m.consensus.mean_reward, 0.25);
    // Conflict: accel 3, −3, 0.3; two jerks; two near collisions.
    assert_eq!(m.conflict.steps, 3);
    close(m.conflict.avg_accel, 0.3 / 3.0);
    close(m.conflict.uncomfortable_pct, 200.0 / 3.0);
    close(m.conflict.near_collision_pct, 200.0 / 3.0);
    close(m.conflict.off_road_pct, 0.0);
    // All: 7 steps, accel sum 1.3, 3 jerks, 3 near collisions, 1 off road.
    assert_eq!(m.all.steps, 7);
    close(m.all.avg_accel, 1.3 / 7.0);
    close(m.all.uncomfortable_pct, 300.0 / 7.0);
    close(m.all.near_collision_pct, 300.0 / 7.0);
    close(m.all.off_road_pct, 100.0 / 7.0);
    // The details are per-step means too: r_dis = accel, log gap = 2 accel.
    close(m.all.detail.r_dis, 1.3 / 7.0);
    close(m.all.detail.log_gap_m, 2.6 / 7.0);
    close(m.conflict.detail.log_gap_m, 0.6 / 3.0);
    assert_eq!((m.all.detail.r_imit, m.all.detail.speed_diff), (0.0, 0.0));
}

#[test]
fn per_episode_counts() {
    let acc = fill(&sample());
    let e = acc.episodes();
    assert_eq!(e.len(), 2);
    assert_eq!((e[0].consensus.steps, e[0].consensus.jerks, e[0].consensus.off_road), (4, 1, 1));
    assert_eq!((e[0].conflict.steps, e[0].conflict.near_collisions), (2, 1));
    close(e[0].conflict.accel_sum, 0.0);
    close(e[0].consensus.detail_sum.log_gap_m, 2.0);
    assert_eq!((e[1].consensus.steps, e[1].conflict.steps, e[1].conflict.jerks), (0, 1, 1));
    assert_eq!(e[0].subset(Subset::All).steps, 6);
    close(pooled(e, Stat::UncomfortablePct, Subset::All), 300.0 / 7.0);
}

#[test]
fn first_step_is_not_a_jerk() {
    let a = Action::new(Lateral::SameLane, Longitudinal::Accelerate);
    let b = Action::new(Lateral::SameLane, Longitudinal::Decelerate);
    assert!(!jerk(None, b));
    assert!(jerk(Some(a), b));
    assert!(!jerk(Some(a), a));
    close(accel(10.0, 10.1, 0.1), 1.0);
}

#[test]
fn empty_sets_are_zero_not_nan() {
    let m = MetricsAccumulator::new().finish();
    assert_eq!(m, Metrics::default());
    assert_eq!(m.all.steps, 0);
    assert_eq!(m.episodes, 0);
    // Only conflict steps: the consensus set is empty and zero.
    let m = fill(&[vec![step(false, 1.0, true, true)]]).finish();
    assert_eq!(m.consensus, MetricSet::default());
    assert!(m.consensus.avg_accel == 0.0 && m.consensus.uncomfortable_pct == 0.0);
    assert_eq!(bootstrap_ci(&[], Stat::AvgAccel, Subset::All, 100, 1, 0.95), (0.0, 0.0));
}

#[test]
fn open_episode_counts_and_empty_episode_does_not() {
    let mut acc = MetricsAccumulator::new();
    acc.end_episode();
    acc.add(&step(true, 1.0, false, false));
    assert_eq!(acc.finish().episodes, 1);
    assert!(acc.episodes().is_empty());
    acc.end_episode();
    acc.end_episode();
    assert_eq!(acc.episodes().len(), 1);
    assert_eq!(acc.finish().episodes, 1);
}

#[test]
fn merge_equals_sequential() {
    // Values whose naive f64 sums depend on the order of addition.
    let mut episodes = Vec::new();
    for e in 0..23u32 {
        let mut steps = Vec::new();
        for t in 0..(7 + e % 5) {
            let x = f64::from(e * 31 + t * 17);
            let a = (x * 0.37).sin() * 10f64.powi((x as i32 % 9) - 4);
            steps.push(StepOutcome {
                consensus: (e + t) % 3 != 0,
                accel: a,
                jerk: t % 4 == 1,
                near_collision: (e * t) % 5 == 2,
                off_road: t == 3,
                reward: 1e8 * a + 0.1,
                detail: Detail { r_imit: 1e8 * a - 0.1, speed_diff: a, ..Detail::default() },
            });
        }
        episodes.push(steps);
    }
    let seq = fill(&episodes);
    for split in [vec![0, 23], vec![0, 1, 23], vec![0, 5, 6, 14, 23], vec![0, 11, 12, 22, 23]] {
        let parts: Vec<MetricsAccumulator> =
            split.windows(2).map(|w| fill(&episodes[w[0]..w[1]])).collect();
        // Merge in reverse to show that the totals do not depend on the order.
        let mut rev = MetricsAccumulator::new();
        for p in parts.iter().rev() {
            rev.merge(p);
        }
        assert_eq!(rev.finish(), seq.finish(), "split {split:?}");
        let mut fwd = MetricsAccumulator::new();
        for p in &parts {
            fwd.merge(p);
        }
        assert_eq!(fwd.finish(), seq.finish());
        assert_eq!(fwd.episodes(), seq.episodes());
    }
}

#[test]
fn merge_carries_the_open_episode() {
    let mut a = MetricsAccumulator::new();
    a.add(&step(true, 1.0, false, false));
    let mut b = MetricsAccumulator::new();
    b.add(&step(false, 2.0, true, false));
    a.merge(&b);
    assert_eq!(a.episodes().len(), 1);
    assert_eq!(a.finish().episodes, 2);
    a.add(&step(false, 4.0, false, false));
    a.end_episode();
    assert_eq!(a.episodes()[1].conflict.steps, 2);
    close(a.episodes()[1].conflict.accel_sum, 6.0);
}

#[test]
fn exact_sum_is_order_free() {
    let xs = [1e16, 1.0, -1e16, 1e-3, 3.0, -2e-3, 0.1, 0.2, -0.3];
    let mut fwd = ExactSum::default();
    xs.iter().for_each(|&x| fwd.add(x));
    let mut rev = ExactSum::default();
    xs.iter().rev().for_each(|&x| rev.add(x));
    assert_eq!(fwd.value(), rev.value());
    close(fwd.value(), 4.0 - 1e-3 + 0.1 + 0.2 - 0.3);
    assert_eq!(ExactSum::default().value(), 0.0);
    let mut inf = ExactSum::default();
    inf.add(1.0);
    inf.add(f64::INFINITY);
    assert_eq!(inf.value(), f64::INFINITY);
}

#[test]
fn bootstrap_contains_the_estimate_and_is_deterministic() {
    let mut episodes = Vec::new();
    for e in 0..40u32 {
        let steps: Vec<StepOutcome> = (0..20u32)
            .map(|t| StepOutcome {
                consensus: (e + t) % 4 != 0,
                accel: f64::from((e * 7 + t * 3) % 11) / 10.0 - 0.5,
                jerk: (e * 13 + t * 5) % 7 < 2,
                near_collision: (e + 3 * t) % 9 == 0,
                off_road: false,
                reward: 0.0,
                detail: Detail::default(),
            })
            .collect();
        episodes.push(steps);
    }
    let acc = fill(&episodes);
    let m = acc.finish();
    let eps = acc.episodes();
    for (stat, subset, point) in [
        (Stat::AvgAccel, Subset::All, m.all.avg_accel),
        (Stat::UncomfortablePct, Subset::Consensus, m.consensus.uncomfortable_pct),
        (Stat::NearCollisionPct, Subset::Conflict, m.conflict.near_collision_pct),
    ] {
        close(pooled(eps, stat, subset), point);
        let (lo, hi) = bootstrap_ci(eps, stat, subset, 500, 7, 0.95);
        assert!(lo <= point && point <= hi, "{stat:?} {subset:?}: {lo} {point} {hi}");
        assert!(lo < hi);
        assert_eq!(bootstrap_ci(eps, stat, subset, 500, 7, 0.95), (lo, hi));
        let (lo90, hi90) = bootstrap_ci(eps, stat, subset, 500, 7, 0.90);
        assert!(lo <= lo90 && hi90 <= hi);
    }
    // No resamples: the point estimate, pooled from the episodes' rounded sums (equal to
    // `finish` up to rounding).
    let (lo, hi) = bootstrap_ci(eps, Stat::AvgAccel, Subset::All, 0, 7, 0.95);
    assert_eq!(lo, hi);
    close(lo, m.all.avg_accel);
    assert_ne!(
        bootstrap_ci(eps, Stat::AvgAccel, Subset::All, 200, 1, 0.95),
        bootstrap_ci(eps, Stat::AvgAccel, Subset::All, 200, 2, 0.95)
    );
}

#[test]
fn table_has_the_papers_layout() {
    let a = fill(&sample()).finish();
    let t = table(&[("Rule based".to_string(), a), ("PMP-DRL".to_string(), Metrics::default())]);
    let lines: Vec<&str> = t.lines().collect();
    assert!(lines[0].contains("Average acceleration (m/s^2)"));
    assert!(lines[0].contains("Uncomfortable (%)") && lines[0].contains("Near collision (%)"));
    let cons = lines.iter().position(|l| *l == "Consensus cases").expect("consensus section");
    let conf = lines.iter().position(|l| *l == "Conflict cases").expect("conflict section");
    assert!(cons < conf);
    assert!(lines[cons + 1].starts_with("Rule based"));
    assert!(lines[cons + 1].contains("0.250") && lines[cons + 1].contains("25.000"));
    assert!(lines[cons + 1].trim_end().ends_with('4'));
    assert!(lines[conf + 1].contains("66.667"));
    assert!(lines[conf + 2].starts_with("PMP-DRL"));
    // Columns line up: every row has the header's width.
    assert!(lines.iter().filter(|l| l.contains('.')).all(|l| l.len() == lines[0].len()));
}
