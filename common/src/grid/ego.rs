//! The ego state an observation carries beside its grid: [`EgoPose`] and [`ego_state`].

/// Ego-state features an observation carries beside its grid (see [`ContextGrid::ego`]).
///
/// [`ContextGrid::ego`]: super::ContextGrid::ego
pub const EGO_FEATURES: usize = 8;

/// Heading of one unit in the ego state's heading feature, radians (20°).
pub const EGO_HEADING_UNIT: f64 = 0.35;

/// Seconds ahead of the route command ([`EgoPose::route_lanes`]): the lane a navigation
/// system would ask for, read from where the recorded vehicle is this long after the present.
pub const ROUTE_HORIZON_S: f64 = 3.0;

/// Range of the lead-vehicle sensor ([`EgoPose::lead`]), m (the grid's reach ahead, 97.5 ft).
pub const LEAD_RANGE_M: f64 = 29.72;

/// What a vehicle observes of itself and its lane, for [`ego_state`]: nothing here comes from
/// the recorded driver's position or speed, which an AV at test time does not have.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoPose {
    /// Lateral position, m from the left road edge (what lane-marking and road-edge detection
    /// gives).
    pub x: f64,
    /// Heading, rad (0 along the road, positive to the right).
    pub yaw: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// The route command: lanes to the right (negative: left) that the route asks for in
    /// [`ROUTE_HORIZON_S`], as a navigation system gives (coarse, whole lanes, never a
    /// position; documented in docs/design.md, "What the policy sees").
    pub route_lanes: i32,
    /// The nearest vehicle ahead in the ego's lane within [`LEAD_RANGE_M`], as a forward
    /// radar sees it: gap (m, centre to centre) and closing speed (m/s, positive when
    /// approaching). `None` when the lane ahead is free.
    pub lead: Option<(f64, f64)>,
    /// Mean speed (m/s) of the other vehicles in the sensor box (within [`LEAD_RANGE_M`]
    /// ahead or behind, in the ego's lane or the two beside it): the traffic's speed, which a
    /// perception stack tracks and which tells a driver whose lane ahead is free how fast to
    /// go. `None` when the box is empty.
    pub traffic_speed: Option<f64>,
}

/// Speed scale of the ego state: its speed feature is `speed / SPEED_UNIT − 1`, m/s.
const SPEED_UNIT: f64 = 20.0;

/// Relative-speed scale of the ego state: closing and traffic speeds are `tanh(Δv / this)`, m/s.
const RELATIVE_SPEED_UNIT: f64 = 5.0;

/// The ego state ([`ContextGrid::ego`]) of `pose` on a road `road_width_m` wide with lanes
/// `lane_width_m` wide.
///
/// [`ContextGrid::ego`]: super::ContextGrid::ego
pub fn ego_state(pose: &EgoPose, lane_width_m: f64, road_width_m: f64) -> [f32; EGO_FEATURES] {
    let lanes = pose.x / lane_width_m;
    let in_lane = lanes - lanes.floor() - 0.5;
    let on_road = (pose.x / road_width_m - 0.5).clamp(-1.0, 1.0);
    let heading = (pose.yaw / EGO_HEADING_UNIT).clamp(-2.0, 2.0);
    let speed = (pose.speed / SPEED_UNIT - 1.0).clamp(-1.0, 1.0);
    let route = f64::from(pose.route_lanes.clamp(-2, 2)) / 2.0;
    let (gap, closing) = match pose.lead {
        Some((gap, closing)) => {
            ((gap / LEAD_RANGE_M).clamp(0.0, 1.0), (closing / RELATIVE_SPEED_UNIT).tanh())
        }
        None => (1.0, 0.0),
    };
    let traffic =
        pose.traffic_speed.map_or(0.0, |u| ((u - pose.speed) / RELATIVE_SPEED_UNIT).tanh());
    [
        in_lane as f32,
        on_road as f32,
        heading as f32,
        speed as f32,
        route as f32,
        gap as f32,
        closing as f32,
        traffic as f32,
    ]
}

/// What an ego state ([`ego_state`]) says, read back in physical units (up to its clamps and
/// the saturation of its tanh terms): what a controller on the ego state alone works with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoReading {
    /// Offset from the lane's centre, lanes (−0.5 … 0.5, positive to the right).
    pub in_lane: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// The route command, lanes to the right (−2 … 2).
    pub route_lanes: f64,
    /// The lead vehicle: gap (m) and closing speed (m/s); `None` when the lane ahead is free
    /// within [`LEAD_RANGE_M`].
    pub lead: Option<(f64, f64)>,
    /// The traffic's speed minus the ego's, m/s (0 also when no vehicle is around).
    pub traffic_delta: f64,
}

/// [`ego_state`]'s features `f`, read back ([`EgoReading`]).
pub fn read_ego_state(f: &[f32; EGO_FEATURES]) -> EgoReading {
    // tanh(Δv / unit) back to Δv, clamped away from ±1 before the inverse.
    let untanh = |x: f32| RELATIVE_SPEED_UNIT * f64::from(x).clamp(-0.999, 0.999).atanh();
    EgoReading {
        in_lane: f64::from(f[0]),
        speed: (f64::from(f[3]) + 1.0) * SPEED_UNIT,
        route_lanes: f64::from(f[4]) * 2.0,
        lead: (f[5] < 1.0).then(|| (f64::from(f[5]) * LEAD_RANGE_M, untanh(f[6]))),
        traffic_delta: untanh(f[7]),
    }
}
