//! The 20 discrete meta-actions: 5 lateral × 4 longitudinal, and their (Δv, Δφ) per step.
//!
//! The joint index is `lateral * 4 + longitudinal`. Yaw φ is measured from the `y` axis with
//! `x` growing to the right, so a positive Δφ steers right and a negative one left.

use serde::{Deserialize, Serialize};

/// Lateral meta-action, ordered left to right (the order the jerk metric uses).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lateral {
    /// Hard left.
    HardLeft = 0,
    /// Soft left.
    SoftLeft = 1,
    /// Keep the lane.
    SameLane = 2,
    /// Soft right.
    SoftRight = 3,
    /// Hard right.
    HardRight = 4,
}

/// Longitudinal meta-action, ordered from most to least speed gain (the jerk metric's order).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Longitudinal {
    /// Accelerate.
    Accelerate = 0,
    /// Hold the speed.
    Cruise = 1,
    /// Decelerate gently.
    Decelerate = 2,
    /// Brake hard.
    Brake = 3,
}

impl Lateral {
    /// All lateral actions in index order.
    pub const ALL: [Lateral; 5] = [
        Lateral::HardLeft,
        Lateral::SoftLeft,
        Lateral::SameLane,
        Lateral::SoftRight,
        Lateral::HardRight,
    ];

    /// The action of index `i` (0..5).
    pub fn from_index(i: usize) -> Option<Lateral> {
        Lateral::ALL.get(i).copied()
    }

    /// Human-readable name as in the paper's tables.
    pub fn label(self) -> &'static str {
        match self {
            Lateral::HardLeft => "hard left",
            Lateral::SoftLeft => "soft left",
            Lateral::SameLane => "same lane",
            Lateral::SoftRight => "soft right",
            Lateral::HardRight => "hard right",
        }
    }
}

impl Longitudinal {
    /// All longitudinal actions in index order.
    pub const ALL: [Longitudinal; 4] = [
        Longitudinal::Accelerate,
        Longitudinal::Cruise,
        Longitudinal::Decelerate,
        Longitudinal::Brake,
    ];

    /// The action of index `i` (0..4).
    pub fn from_index(i: usize) -> Option<Longitudinal> {
        Longitudinal::ALL.get(i).copied()
    }

    /// Human-readable name as in the paper's tables.
    pub fn label(self) -> &'static str {
        match self {
            Longitudinal::Accelerate => "accelerate",
            Longitudinal::Cruise => "cruise",
            Longitudinal::Decelerate => "decelerate",
            Longitudinal::Brake => "brake",
        }
    }
}

/// A joint action, index `lateral * 4 + longitudinal` in `0..20`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Action {
    /// Lateral part.
    pub lateral: Lateral,
    /// Longitudinal part.
    pub longitudinal: Longitudinal,
}

impl Action {
    /// Number of joint actions.
    pub const COUNT: usize = 20;

    /// Keep the lane and the speed.
    pub const CRUISE: Action =
        Action { lateral: Lateral::SameLane, longitudinal: Longitudinal::Cruise };

    /// Joins a lateral and a longitudinal action.
    pub fn new(lateral: Lateral, longitudinal: Longitudinal) -> Action {
        Action { lateral, longitudinal }
    }

    /// The joint index in `0..20`.
    pub fn index(self) -> usize {
        self.lateral as usize * 4 + self.longitudinal as usize
    }

    /// The action of joint index `i`, or `None` when `i >= 20`.
    pub fn from_index(i: usize) -> Option<Action> {
        Some(Action {
            lateral: Lateral::from_index(i / 4)?,
            longitudinal: Longitudinal::from_index(i % 4)?,
        })
    }

    /// Whether going from `prev` to `self` is a jerk: the lateral or the longitudinal index
    /// moves by more than one place (accelerate → decelerate is one, accelerate → cruise not).
    pub fn is_jerk_after(self, prev: Action) -> bool {
        let (lateral, longitudinal) = self.jerk_axes_after(prev);
        lateral || longitudinal
    }

    /// Which axes of going from `prev` to `self` are jerks: (lateral, longitudinal).
    pub fn jerk_axes_after(self, prev: Action) -> (bool, bool) {
        (
            (self.lateral as i32 - prev.lateral as i32).abs() > 1,
            (self.longitudinal as i32 - prev.longitudinal as i32).abs() > 1,
        )
    }
}

impl std::fmt::Display for Action {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} & {}", self.lateral.label(), self.longitudinal.label())
    }
}

/// How a lateral action turns into the Δφ of a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Steering {
    /// Δφ is the action's fixed `dphi`, added to the yaw every step. The yaw persists:
    /// "same lane" holds whatever heading the ego has, so played open loop (labels, logged
    /// decisions) a small heading error drifts the ego off the road.
    YawRate,
    /// The action asks for a lateral speed (`lateral_speed`, m/s, relative to the road);
    /// the yaw steers toward the heading giving that speed at the current speed, turning at
    /// most `max_yaw_rate` per step. "Same lane" steers back to the road's direction (the
    /// paper's "follow same lane"), soft and hard left/right move across lanes at the label
    /// rules' soft and hard lateral speeds. The default.
    #[default]
    LateralSpeed,
}

/// The (Δv, Δφ) each action applies per 0.1 s step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActionConfig {
    /// Speed change per step in m/s for accelerate, cruise, decelerate, brake. Default
    /// `[+0.1, 0, −0.1, −0.3]`: +1, 0, −1 and −3 m/s² over one 0.1 s step.
    pub dv: [f64; 4],
    /// Yaw change per step in radians for hard left, soft left, same lane, soft right, hard
    /// right under [`Steering::YawRate`]. Default `[−0.03, −0.01, 0, 0.01, 0.03]`: holding
    /// soft steer for about 2 s and counter-steering as long moves a car at 10 m/s one
    /// 3.66 m lane over.
    pub dphi: [f64; 5],
    /// Lateral speed in m/s (negative: left) that each lateral action asks for under
    /// [`Steering::LateralSpeed`]. Default `[−1.8, −0.7, 0, 0.7, 1.8]`: soft is a typical
    /// NGSIM lane change (one lane in about 5 s), hard lies beyond the labels' 1.4 m/s
    /// hard threshold.
    pub lateral_speed: [f64; 5],
    /// Largest yaw change per step under [`Steering::LateralSpeed`], radians. Default 0.03
    /// (the hard `dphi`).
    pub max_yaw_rate: f64,
    /// Largest yaw the lateral-speed controller aims for, radians. Default 0.35 (20°).
    pub max_yaw: f64,
    /// The steering model. Default [`Steering::LateralSpeed`].
    pub steering: Steering,
}

impl Default for ActionConfig {
    fn default() -> Self {
        ActionConfig {
            dv: [0.1, 0.0, -0.1, -0.3],
            dphi: [-0.03, -0.01, 0.0, 0.01, 0.03],
            lateral_speed: [-1.8, -0.7, 0.0, 0.7, 1.8],
            max_yaw_rate: 0.03,
            max_yaw: 0.35,
            steering: Steering::LateralSpeed,
        }
    }
}

impl ActionConfig {
    /// (Δv m/s, nominal Δφ rad) of an action for one step: the `dphi` table, which is the
    /// step's Δφ under [`Steering::YawRate`]; [`ActionConfig::steer`] gives the Δφ in effect.
    pub fn control(&self, a: Action) -> (f64, f64) {
        (self.dv[a.longitudinal as usize], self.dphi[a.lateral as usize])
    }

    /// (Δv m/s, Δφ rad) of action `a` for one step from speed `v` (m/s) and yaw `yaw`
    /// (rad, from the road's direction), under the configured [`Steering`].
    pub fn steer(&self, a: Action, v: f64, yaw: f64) -> (f64, f64) {
        let dv = self.dv[a.longitudinal as usize];
        let dphi = match self.steering {
            Steering::YawRate => self.dphi[a.lateral as usize],
            Steering::LateralSpeed => {
                let want = self.lateral_speed[a.lateral as usize];
                let target = if v > 0.5 {
                    (want / v).clamp(-1.0, 1.0).asin()
                } else if want == 0.0 {
                    // Same lane at a crawl: the road's direction (0.0's signum is +1).
                    0.0
                } else {
                    want.signum() * self.max_yaw
                };
                let target = target.clamp(-self.max_yaw, self.max_yaw);
                (target - yaw).clamp(-self.max_yaw_rate, self.max_yaw_rate)
            }
        };
        (dv, dphi)
    }

    /// The lateral action a logged step belongs to, from its yaw change `dphi` (rad per step)
    /// and its lateral speed `lateral_speed` (m/s): nearest by `dphi` under
    /// [`Steering::YawRate`], nearest by lateral speed under [`Steering::LateralSpeed`].
    pub fn nearest_lateral_of(&self, dphi: f64, lateral_speed: f64) -> Lateral {
        match self.steering {
            Steering::YawRate => self.nearest_lateral(dphi),
            Steering::LateralSpeed => Lateral::ALL[nearest(&self.lateral_speed, lateral_speed)],
        }
    }

    /// The lateral action whose Δφ is nearest to `dphi`.
    pub fn nearest_lateral(&self, dphi: f64) -> Lateral {
        let i = nearest(&self.dphi, dphi);
        Lateral::ALL[i]
    }

    /// The longitudinal action whose Δv is nearest to `dv`.
    pub fn nearest_longitudinal(&self, dv: f64) -> Longitudinal {
        let i = nearest(&self.dv, dv);
        Longitudinal::ALL[i]
    }
}

fn nearest(values: &[f64], x: f64) -> usize {
    let mut best = 0;
    for (i, v) in values.iter().enumerate() {
        if (v - x).abs() < (values[best] - x).abs() {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joint_index_round_trips() {
        for i in 0..Action::COUNT {
            assert_eq!(Action::from_index(i).unwrap().index(), i);
        }
        assert!(Action::from_index(20).is_none());
        assert_eq!(Action::CRUISE.index(), 9);
    }

    #[test]
    fn jerk_is_a_move_of_more_than_one_place() {
        let a = |lat, lon| Action::new(lat, lon);
        use Lateral::*;
        use Longitudinal::*;
        assert!(a(SameLane, Decelerate).is_jerk_after(a(SameLane, Accelerate)));
        assert!(!a(SameLane, Cruise).is_jerk_after(a(SameLane, Accelerate)));
        assert!(a(SoftRight, Cruise).is_jerk_after(a(SoftLeft, Cruise)));
        assert!(!a(SoftLeft, Brake).is_jerk_after(a(HardLeft, Decelerate)));
        assert_eq!(a(SoftRight, Brake).jerk_axes_after(a(SoftLeft, Accelerate)), (true, true));
        assert_eq!(a(HardLeft, Cruise).jerk_axes_after(a(SameLane, Cruise)), (true, false));
        assert_eq!(a(SameLane, Brake).jerk_axes_after(a(SameLane, Cruise)), (false, true));
    }

    #[test]
    fn nearest_action_mapping() {
        let c = ActionConfig::default();
        assert_eq!(c.nearest_longitudinal(0.02), Longitudinal::Cruise);
        assert_eq!(c.nearest_longitudinal(-0.25), Longitudinal::Brake);
        assert_eq!(c.nearest_lateral(-0.025), Lateral::HardLeft);
        assert_eq!(c.nearest_lateral(0.004), Lateral::SameLane);
    }
}
