//! The paper's reward, Algorithm 2 ("Details of Reward function"), term by term.
//!
//! Inputs are SI (metres; `x` lateral from the left road edge, `y` longitudinal), like the rest
//! of the crate. Algorithm 2 however is stated in feet (l = 15 ft, d1 = l + 1 ft,
//! d2 = 1.5 l + 2.5 ft), and its `tanh` terms saturate after a few units of their argument, so
//! evaluating it on metres would change its shape, not only its scale: a vehicle 20 ft ahead
//! (6.1 m) would fall inside `0.5 l = 7.5` and count as "beside". The reward therefore converts
//! its inputs to feet and evaluates Algorithm 2 exactly as written; every length in
//! [`RewardConfig`] is in feet.
//!
//! Where the paper is silent:
//! - `r_pos / p_count` is undefined when no vehicle is in a positive region; it is taken as 0.
//! - Only the first P1 vehicle (in the order of `others`) adds to `r_pos`, every P1 vehicle adds
//!   to `p_count`, as in the algorithm; so the order of `others` matters when several vehicles are
//!   beside the ego.
//! - A vehicle straight ahead (|Δx| ≤ 0.5 l) beyond d1 but within d2 lands in P2, as the
//!   `else if d ≤ d2` branch says literally.
//! - S, the set of vehicles "in sensor range", is a box of [`RewardConfig::sensor_range_long_ft`]
//!   ahead/behind and [`RewardConfig::sensor_range_lat_ft`] to each side (the context grid's
//!   extent); vehicles outside it are ignored ([`Region::OutOfRange`]).
//!
//! [`near_collision`] is the paper's near-collision metric: some vehicle in a negative region of
//! Algorithm 2 at the ego's predicted position. It shares [`classify_ft`] with [`reward`].

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::units::m_to_ft;

/// Constants of Algorithm 2, all lengths in feet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Average vehicle length `l` in ft. Default 15 ft (paper: "l = 15 foot ≈ 4.57 m", the NGSIM
    /// average). Half of it bounds "beside" (|Δy| ≤ 0.5 l) and "same lane" (|Δx| < 0.5 l).
    pub vehicle_length_ft: f64,
    /// Front/back negative radius `d1` in ft. Default l + 1 = 16 ft (paper, reward section).
    pub d1_ft: f64,
    /// Radius between the P2 and P3 regions `d2` in ft. Default 1.5 l + 2.5 = 25 ft (paper).
    pub d2_ft: f64,
    /// `c1`: scale of the `tanh` terms and divisor of the P2 term. Default 5 (Algorithm 2).
    pub c1: f64,
    /// `c2`: numerator of the P3 term `c2 / d`. Default 125 (Algorithm 2), which makes
    /// `d / c1 = c2 / d` at d = d2 = 25 ft: the reward is continuous from P2 to P3.
    pub c2: f64,
    /// `k1`: weight of `r_neg` in `r_dis`. Default 2 (Algorithm 2).
    pub k1: f64,
    /// `k2`: off-road reward. Default −6 (Algorithm 2).
    pub k2: f64,
    /// Weight of the lateral error |x_err| (ft) in `imit_err`. Default 0.25 (Algorithm 2).
    pub imit_x_weight: f64,
    /// Weight of the longitudinal error |y_err| (ft) in `imit_err`. Default 0.1 (Algorithm 2).
    pub imit_y_weight: f64,
    /// Scale of `imit_err` in `r_imit`. Default −0.5 (Algorithm 2).
    pub imit_scale: f64,
    /// Sensor range ahead and behind, |Δy| ≤ this, in ft. Default 97.5 ft: the context grid's
    /// 13 rows of 15 ft (the paper's "90 ft" sensor range rounded to whole rows).
    pub sensor_range_long_ft: f64,
    /// Sensor range to each side, |Δx| ≤ this, in ft. Default 18 ft: half the ego lane plus one
    /// 12 ft lane, the grid's three columns (ego lane and the two adjacent lanes).
    pub sensor_range_lat_ft: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        let l = 15.0;
        RewardConfig {
            vehicle_length_ft: l,
            d1_ft: l + 1.0,
            d2_ft: 1.5 * l + 2.5,
            c1: 5.0,
            c2: 125.0,
            k1: 2.0,
            k2: -6.0,
            imit_x_weight: 0.25,
            imit_y_weight: 0.1,
            imit_scale: -0.5,
            sensor_range_long_ft: 97.5,
            sensor_range_lat_ft: 18.0,
        }
    }
}

impl RewardConfig {
    /// Checks that lengths are positive and finite, `d1 ≤ d2`, and that the divisor `c1` and
    /// the weights are finite with `c1 ≠ 0`.
    pub fn validate(&self) -> Result<()> {
        let lengths = [
            ("reward.vehicle_length_ft", self.vehicle_length_ft),
            ("reward.d1_ft", self.d1_ft),
            ("reward.d2_ft", self.d2_ft),
            ("reward.sensor_range_long_ft", self.sensor_range_long_ft),
            ("reward.sensor_range_lat_ft", self.sensor_range_lat_ft),
        ];
        for (what, v) in lengths {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::invalid(
                    what,
                    format!("must be a positive length in ft, got {v}"),
                ));
            }
        }
        if self.d1_ft > self.d2_ft {
            return Err(Error::invalid(
                "reward.d1_ft",
                format!("d1 = {} ft exceeds d2 = {} ft", self.d1_ft, self.d2_ft),
            ));
        }
        let weights = [
            ("reward.c1", self.c1),
            ("reward.c2", self.c2),
            ("reward.k1", self.k1),
            ("reward.k2", self.k2),
            ("reward.imit_x_weight", self.imit_x_weight),
            ("reward.imit_y_weight", self.imit_y_weight),
            ("reward.imit_scale", self.imit_scale),
        ];
        for (what, v) in weights {
            if !v.is_finite() {
                return Err(Error::invalid(what, format!("must be finite, got {v}")));
            }
        }
        if self.c1 == 0.0 {
            return Err(Error::invalid("reward.c1", "must not be 0 (it divides d in P2)"));
        }
        Ok(())
    }
}

/// The region of Algorithm 2 a surrounding vehicle falls in, seen from the ego.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Region {
    /// Beside the ego (|Δy| ≤ 0.5 l) in another lane (|Δx| ≥ 0.5 l): positive.
    P1,
    /// Not beside, not in the front/back negative zone, within d2: positive, `d / c1`.
    P2,
    /// Not beside, beyond d2: positive, `c2 / d`.
    P3,
    /// Beside and overlapping laterally (|Δy| ≤ 0.5 l, |Δx| < 0.5 l): negative.
    NegativeLateral,
    /// Ahead or behind within d1 in the ego's lane (|Δx| ≤ 0.5 l): negative.
    NegativeFrontBack,
    /// Outside the sensor range: not in S, ignored.
    OutOfRange,
}

impl Region {
    /// Whether the region is one of Algorithm 2's negative (near-collision) regions.
    pub fn is_negative(self) -> bool {
        matches!(self, Region::NegativeLateral | Region::NegativeFrontBack)
    }

    /// Whether the region is one of the positive regions P1, P2, P3.
    pub fn is_positive(self) -> bool {
        matches!(self, Region::P1 | Region::P2 | Region::P3)
    }
}

/// Classifies a vehicle by its offset from the ego in feet, `dx = ego_x − s_x`,
/// `dy = ego_y − s_y`, following the branches of Algorithm 2. Non-finite offsets are out of range.
pub fn classify_ft(cfg: &RewardConfig, dx_ft: f64, dy_ft: f64) -> Region {
    let (ax, ay) = (dx_ft.abs(), dy_ft.abs());
    // Written as `!(a <= r)` so that NaN offsets fall out of range instead of into a region.
    if !(ax <= cfg.sensor_range_lat_ft && ay <= cfg.sensor_range_long_ft) {
        return Region::OutOfRange;
    }
    let half_l = 0.5 * cfg.vehicle_length_ft;
    if ay <= half_l {
        if ax >= half_l { Region::P1 } else { Region::NegativeLateral }
    } else {
        let d = dx_ft.hypot(dy_ft);
        if d <= cfg.d1_ft && ax <= half_l {
            Region::NegativeFrontBack
        } else if d <= cfg.d2_ft {
            Region::P2
        } else {
            Region::P3
        }
    }
}

/// Classifies a vehicle at `other` (metres) seen from the ego at `ego` (metres).
pub fn classify(cfg: &RewardConfig, ego: (f64, f64), other: (f64, f64)) -> Region {
    classify_ft(cfg, m_to_ft(ego.0 - other.0), m_to_ft(ego.1 - other.1))
}

/// Every intermediate of Algorithm 2 for one action, lengths in feet.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RewardTerms {
    /// Vehicles in P1.
    pub p1: u32,
    /// Vehicles in P2.
    pub p2: u32,
    /// Vehicles in P3.
    pub p3: u32,
    /// Vehicles in a positive region: `p1 + p2 + p3`.
    pub p_count: u32,
    /// Vehicles in a negative region.
    pub n_count: u32,
    /// Of those, the vehicles behind the ego (in the front/back region, on the ego's rear
    /// side): with replayed traffic, a recorded follower the ego has fallen back onto.
    pub n_behind: u32,
    /// Sum of the positive terms (first P1 only, all P2 and P3).
    pub r_pos: f64,
    /// Sum of the negative terms (each ≤ 0).
    pub r_neg: f64,
    /// Distance reward `r_pos / p_count + k1 · r_neg` (the first part is 0 when `p_count = 0`).
    pub r_dis: f64,
    /// Imitation reward `imit_scale · (w_x |x_err| + w_y |y_err|)`, errors in ft.
    pub r_imit: f64,
    /// Off-road reward: `k2` when the predicted position leaves the road, else 0.
    pub r_off_road: f64,
    /// `r_dis + r_imit + r_off_road`.
    pub total: f64,
}

/// Algorithm 2 for one action.
///
/// `ego_pred` is the ego's position after its action (the "predicted future position"),
/// `ego_actual` the logged position of the ego's recorded vehicle at the same time, `others` the
/// positions of surrounding vehicles at that time (every candidate; those outside the sensor
/// range are dropped here), `road_width_m` the road's width (lanes × lane width). All in metres.
pub fn reward(
    cfg: &RewardConfig,
    ego_pred: (f64, f64),
    ego_actual: (f64, f64),
    others: &[(f64, f64)],
    road_width_m: f64,
) -> RewardTerms {
    let half_l = 0.5 * cfg.vehicle_length_ft;
    let (mut p1, mut p2, mut p3, mut p_count, mut n_count) = (0u32, 0u32, 0u32, 0u32, 0u32);
    let mut n_behind = 0u32;
    let (mut r_pos, mut r_neg) = (0.0f64, 0.0f64);

    // Part 1: distance-based reward.
    for &s in others {
        let dx = m_to_ft(ego_pred.0 - s.0);
        let dy = m_to_ft(ego_pred.1 - s.1);
        match classify_ft(cfg, dx, dy) {
            Region::P1 => {
                p1 += 1;
                p_count += 1;
                if p1 <= 1 {
                    r_pos += cfg.c1 * (dx.abs() - half_l).tanh();
                }
            }
            Region::NegativeLateral => {
                n_count += 1;
                r_neg += cfg.c1 * (dx.abs() - half_l).tanh();
            }
            Region::NegativeFrontBack => {
                n_count += 1;
                // y grows in the direction of travel: the ego ahead of `s` has it behind.
                n_behind += u32::from(dy > 0.0);
                r_neg += cfg.c1 * (dx.hypot(dy) - cfg.d1_ft).tanh();
            }
            Region::P2 => {
                p2 += 1;
                p_count += 1;
                r_pos += dx.hypot(dy) / cfg.c1;
            }
            Region::P3 => {
                p3 += 1;
                p_count += 1;
                r_pos += cfg.c2 / dx.hypot(dy);
            }
            Region::OutOfRange => {}
        }
    }
    let pos_mean = if p_count == 0 { 0.0 } else { r_pos / f64::from(p_count) };
    let r_dis = pos_mean + cfg.k1 * r_neg;

    // Part 2: imitation-based reward.
    let x_err = m_to_ft(ego_pred.0 - ego_actual.0);
    let y_err = m_to_ft(ego_pred.1 - ego_actual.1);
    let imit_err = cfg.imit_x_weight * x_err.abs() + cfg.imit_y_weight * y_err.abs();
    let r_imit = cfg.imit_scale * imit_err;

    // Part 3: off-road reward. Compared in metres: the same test as in feet, without a
    // conversion that could move a position sitting exactly on the edge.
    let r_off_road = if off_road(ego_pred.0, road_width_m) { cfg.k2 } else { 0.0 };

    RewardTerms {
        p1,
        p2,
        p3,
        p_count,
        n_count,
        n_behind,
        r_pos,
        r_neg,
        r_dis,
        r_imit,
        r_off_road,
        total: r_dis + r_imit + r_off_road,
    }
}

/// Algorithm 2's off-road test: `x ≤ 0` or `x ≥ road_width` (metres).
pub fn off_road(x_m: f64, road_width_m: f64) -> bool {
    x_m <= 0.0 || x_m >= road_width_m
}

/// The paper's near-collision test: some vehicle of `others` lies in a negative region of
/// Algorithm 2 seen from `ego_pred` (the ego 0.1 s ahead), i.e. `n_count > 0`. Metres in.
pub fn near_collision(cfg: &RewardConfig, ego_pred: (f64, f64), others: &[(f64, f64)]) -> bool {
    others.iter().any(|&s| classify(cfg, ego_pred, s).is_negative())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::{LANE_WIDTH_M, ft_to_m};

    const EPS: f64 = 1e-9;
    /// Ego at x = 18 ft (middle of the second 12 ft lane), y = 500 ft.
    const EGO_FT: (f64, f64) = (18.0, 500.0);
    /// Three lanes.
    const ROAD_M: f64 = 3.0 * LANE_WIDTH_M;

    fn m(p_ft: (f64, f64)) -> (f64, f64) {
        (ft_to_m(p_ft.0), ft_to_m(p_ft.1))
    }

    /// A vehicle `right` ft to the right of the ego and `ahead` ft ahead, in metres.
    fn at(right: f64, ahead: f64) -> (f64, f64) {
        m((EGO_FT.0 + right, EGO_FT.1 + ahead))
    }

    fn run(others: &[(f64, f64)]) -> RewardTerms {
        let ego = m(EGO_FT);
        reward(&RewardConfig::default(), ego, ego, others, ROAD_M)
    }

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < EPS, "{a} != {b}");
    }

    fn counts(t: &RewardTerms) -> (u32, u32, u32, u32, u32) {
        (t.p1, t.p2, t.p3, t.p_count, t.n_count)
    }

    #[test]
    fn defaults_are_the_papers() {
        let c = RewardConfig::default();
        assert_eq!((c.vehicle_length_ft, c.d1_ft, c.d2_ft), (15.0, 16.0, 25.0));
        assert_eq!((c.c1, c.c2, c.k1, c.k2), (5.0, 125.0, 2.0, -6.0));
        assert_eq!((c.imit_x_weight, c.imit_y_weight, c.imit_scale), (0.25, 0.1, -0.5));
        c.validate().expect("defaults are valid");
        let partial: RewardConfig = serde_json::from_str(r#"{"c1": 4.0}"#).expect("partial config");
        assert_eq!(partial, RewardConfig { c1: 4.0, ..RewardConfig::default() });
        assert!(serde_json::from_str::<RewardConfig>(r#"{"c3": 1.0}"#).is_err());
        assert!(RewardConfig { c1: 0.0, ..c.clone() }.validate().is_err());
        assert!(RewardConfig { d1_ft: 30.0, ..c.clone() }.validate().is_err());
        assert!(RewardConfig { vehicle_length_ft: f64::NAN, ..c }.validate().is_err());
    }

    #[test]
    fn p1_beside_in_the_adjacent_lane() {
        // 12 ft right, 3 ft ahead: |Δy| = 3 ≤ 7.5, |Δx| = 12 ≥ 7.5.
        let t = run(&[at(12.0, 3.0)]);
        assert_eq!(counts(&t), (1, 0, 0, 1, 0));
        let r_pos = 5.0 * (12.0f64 - 7.5).tanh();
        close(t.r_pos, r_pos);
        close(t.r_neg, 0.0);
        close(t.r_dis, r_pos / 1.0);
        close(t.r_imit, 0.0);
        close(t.r_off_road, 0.0);
        close(t.total, r_pos);
    }

    #[test]
    fn only_the_first_p1_adds_to_r_pos_but_all_count() {
        // First 12 ft right, then 10 ft left, 2 ft behind.
        let t = run(&[at(12.0, 0.0), at(-10.0, -2.0)]);
        assert_eq!(counts(&t), (2, 0, 0, 2, 0));
        let r_pos = 5.0 * (12.0f64 - 7.5).tanh(); // the second's 5 tanh(2.5) is not added
        close(t.r_pos, r_pos);
        close(t.r_dis, r_pos / 2.0);
        close(t.total, r_pos / 2.0);
        // Order decides which P1 counts.
        let u = run(&[at(-10.0, -2.0), at(12.0, 0.0)]);
        close(u.r_pos, 5.0 * (10.0f64 - 7.5).tanh());
    }

    #[test]
    fn p2_ahead_beyond_d1_and_diagonal_within_d1() {
        // 20 ft straight ahead: |Δy| = 20 > 7.5, d = 20 > d1 = 16, d ≤ d2 = 25 → P2 (literal).
        let t = run(&[at(0.0, 20.0)]);
        assert_eq!(counts(&t), (0, 1, 0, 1, 0));
        close(t.r_pos, 20.0 / 5.0);
        close(t.r_dis, 4.0);
        close(t.total, 4.0);
        // 12 ft right, 10 ft ahead: d = √244 ≈ 15.6 ≤ d1 but |Δx| = 12 > 7.5 → P2.
        let t = run(&[at(12.0, 10.0)]);
        assert_eq!(counts(&t), (0, 1, 0, 1, 0));
        let d = 244.0f64.sqrt();
        close(t.r_pos, d / 5.0);
        close(t.r_dis, d / 5.0);
        close(t.r_neg, 0.0);
    }

    #[test]
    fn p3_far_behind() {
        let t = run(&[at(0.0, -60.0)]);
        assert_eq!(counts(&t), (0, 0, 1, 1, 0));
        close(t.r_pos, 125.0 / 60.0);
        close(t.r_dis, 125.0 / 60.0);
        close(t.total, 125.0 / 60.0);
    }

    #[test]
    fn negative_lateral_overlap() {
        // 4 ft right, 2 ft ahead: |Δy| = 2 ≤ 7.5, |Δx| = 4 < 7.5.
        let t = run(&[at(4.0, 2.0)]);
        assert_eq!(counts(&t), (0, 0, 0, 0, 1));
        let r_neg = 5.0 * (4.0f64 - 7.5).tanh();
        close(t.r_pos, 0.0);
        close(t.r_neg, r_neg);
        close(t.r_dis, 0.0 + 2.0 * r_neg); // p_count = 0: r_pos / p_count taken as 0
        close(t.total, 2.0 * r_neg);
        assert!(t.total < -9.9);
    }

    #[test]
    fn negative_front_close_ahead() {
        // 10 ft ahead, 2 ft right: d = √104 ≈ 10.2 ≤ 16, |Δx| = 2 ≤ 7.5.
        let t = run(&[at(2.0, 10.0)]);
        assert_eq!(counts(&t), (0, 0, 0, 0, 1));
        let d = 104.0f64.sqrt();
        let r_neg = 5.0 * (d - 16.0).tanh();
        close(t.r_neg, r_neg);
        close(t.r_dis, 2.0 * r_neg);
        close(t.total, 2.0 * r_neg);
        // Behind is the same.
        let b = run(&[at(2.0, -10.0)]);
        close(b.r_neg, r_neg);
    }

    #[test]
    fn out_of_sensor_range_is_ignored() {
        let t = run(&[at(0.0, 100.0), at(0.0, -98.0), at(20.0, 0.0), at(-18.5, 30.0)]);
        assert_eq!(counts(&t), (0, 0, 0, 0, 0));
        close(t.r_pos, 0.0);
        close(t.r_neg, 0.0);
        close(t.r_dis, 0.0);
        close(t.total, 0.0);
        let c = RewardConfig::default();
        assert_eq!(classify_ft(&c, 0.0, 97.5), Region::P3); // the range is inclusive
        assert_eq!(classify_ft(&c, 18.0, 0.0), Region::P1);
        assert_eq!(classify_ft(&c, f64::NAN, 0.0), Region::OutOfRange);
    }

    #[test]
    fn no_vehicles_gives_zero_distance_reward() {
        let t = run(&[]);
        assert_eq!(counts(&t), (0, 0, 0, 0, 0));
        assert_eq!(t.r_dis, 0.0);
        assert_eq!(t.total, 0.0);
    }

    #[test]
    fn imitation_error_in_feet() {
        let cfg = RewardConfig::default();
        // Predicted 1 ft right of and 10 ft behind the logged position.
        let actual = m(EGO_FT);
        let pred = m((EGO_FT.0 + 1.0, EGO_FT.1 - 10.0));
        let t = reward(&cfg, pred, actual, &[], ROAD_M);
        let imit_err = 0.25 * 1.0 + 0.1 * 10.0;
        close(t.r_imit, -0.5 * imit_err);
        close(t.total, -0.625);
    }

    #[test]
    fn off_road_edges() {
        let cfg = RewardConfig::default();
        let r = |x: f64| reward(&cfg, (x, 100.0), (x, 100.0), &[], ROAD_M);
        for x in [-0.1, 0.0, ROAD_M, ROAD_M + 1.0] {
            let t = r(x);
            assert_eq!(t.r_off_road, -6.0, "x = {x}");
            close(t.total, -6.0);
        }
        for x in [0.01, ROAD_M / 2.0, ROAD_M - 0.01] {
            assert_eq!(r(x).r_off_road, 0.0, "x = {x}");
        }
    }

    #[test]
    fn continuous_from_p2_to_p3_at_d2() {
        let c = RewardConfig::default();
        assert_eq!(classify_ft(&c, 0.0, 25.0), Region::P2);
        assert_eq!(classify_ft(&c, 0.0, 25.0 + 1e-9), Region::P3);
        // d / c1 = 25 / 5 = 5 = 125 / 25 = c2 / d.
        let below = run(&[at(0.0, 25.0 - 1e-6)]).r_pos;
        let above = run(&[at(0.0, 25.0 + 1e-6)]).r_pos;
        assert!((below - 5.0).abs() < 1e-5 && (above - 5.0).abs() < 1e-5, "{below} {above}");
    }

    #[test]
    fn region_boundaries_follow_the_branches() {
        let c = RewardConfig::default();
        assert_eq!(classify_ft(&c, 7.5, 7.5), Region::P1); // |Δx| ≥ 0.5 l is P1
        assert_eq!(classify_ft(&c, 7.4, 7.5), Region::NegativeLateral);
        assert_eq!(classify_ft(&c, 0.0, 16.0), Region::NegativeFrontBack); // d ≤ d1
        assert_eq!(classify_ft(&c, 0.0, 16.001), Region::P2);
        assert_eq!(classify_ft(&c, 7.5, 14.0), Region::NegativeFrontBack); // |Δx| ≤ 0.5 l
        assert_eq!(classify_ft(&c, 7.6, 14.0), Region::P2);
    }

    #[test]
    fn si_inputs_are_evaluated_in_feet() {
        // 20 ft = 6.096 m ahead. Evaluated on metres it would sit within 0.5 l = 7.5 of the ego
        // and count as beside; in feet it is P2 with r_pos = 20 / 5.
        let t = run(&[at(0.0, 20.0)]);
        assert_eq!(t.p2, 1);
        assert_eq!(t.n_count, 0);
    }

    #[test]
    fn mixed_scene_adds_every_term() {
        let cfg = RewardConfig::default();
        let others = [
            at(12.0, 0.0),   // P1: 5 tanh(4.5)
            at(-12.0, 5.0),  // P1, not added
            at(0.0, 20.0),   // P2: 20 / 5
            at(12.0, -40.0), // P3: 125 / √1744
            at(0.0, -12.0),  // N front/back: 5 tanh(12 − 16)
            at(0.0, 300.0),  // out of range
        ];
        let actual = m((EGO_FT.0 - 2.0, EGO_FT.1 + 4.0));
        let t = reward(&cfg, m(EGO_FT), actual, &others, ROAD_M);
        assert_eq!(counts(&t), (2, 1, 1, 4, 1));
        let r_pos = 5.0 * 4.5f64.tanh() + 20.0 / 5.0 + 125.0 / 1744.0f64.sqrt();
        let r_neg = 5.0 * (12.0f64 - 16.0).tanh();
        close(t.r_pos, r_pos);
        close(t.r_neg, r_neg);
        let r_dis = r_pos / 4.0 + 2.0 * r_neg;
        close(t.r_dis, r_dis);
        let r_imit = -0.5 * (0.25 * 2.0 + 0.1 * 4.0);
        close(t.r_imit, r_imit);
        close(t.r_off_road, 0.0);
        close(t.total, r_dis + r_imit);
        assert!(near_collision(&cfg, m(EGO_FT), &others));
    }

    #[test]
    fn near_collision_is_n_count_positive() {
        let cfg = RewardConfig::default();
        let ego = m(EGO_FT);
        let scenes: [&[(f64, f64)]; 6] = [
            &[],
            &[at(12.0, 3.0), at(0.0, 20.0)],
            &[at(4.0, 2.0)],
            &[at(2.0, -10.0), at(0.0, -60.0)],
            &[at(0.0, 100.0)],
            &[at(12.0, 10.0)],
        ];
        for s in scenes {
            let t = reward(&cfg, ego, ego, s, ROAD_M);
            assert_eq!(near_collision(&cfg, ego, s), t.n_count > 0, "{s:?}");
        }
        assert!(!near_collision(&cfg, ego, scenes[1]));
        assert!(near_collision(&cfg, ego, scenes[2]));
    }

    #[test]
    fn vehicles_behind_in_a_negative_region_are_counted_apart() {
        // Same lane, 10 ft behind: the front/back region, behind the ego.
        let t = run(&[at(2.0, -10.0)]);
        assert_eq!((t.n_count, t.n_behind), (1, 1));
        // The same distance ahead.
        let t = run(&[at(2.0, 10.0)]);
        assert_eq!((t.n_count, t.n_behind), (1, 0));
        // Alongside (the lateral region) is neither ahead nor behind.
        let t = run(&[at(4.0, 2.0)]);
        assert_eq!((t.n_count, t.n_behind), (1, 0));
        let t = run(&[at(2.0, -10.0), at(2.0, 10.0), at(0.0, -60.0)]);
        assert_eq!((t.n_count, t.n_behind), (2, 1));
    }
}
