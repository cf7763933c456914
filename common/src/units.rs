//! Units and fixed constants.
//!
//! NGSIM ships feet; the system works in SI. Algorithm 2 of the paper (the reward) is stated
//! in feet and its `tanh` terms saturate after a few units, so the reward converts back to feet
//! on purpose (see `reward`).

/// Metres per foot (exact, international foot).
pub const M_PER_FT: f64 = 0.3048;
/// One NGSIM frame: 0.1 s.
pub const DT: f64 = 0.1;
/// Frames per second of NGSIM (10 Hz).
pub const FPS: u32 = 10;
/// Lane width: 12 ft.
pub const LANE_WIDTH_M: f64 = 12.0 * M_PER_FT;

/// Feet to metres.
#[inline]
pub fn ft_to_m(ft: f64) -> f64 {
    ft * M_PER_FT
}

/// Metres to feet.
#[inline]
pub fn m_to_ft(m: f64) -> f64 {
    m / M_PER_FT
}
