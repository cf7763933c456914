use super::*;
use crate::action::{Lateral, Longitudinal};

/// Two vehicles on a straight road at 10 m/s: vehicle 1 in lane 2, vehicle 2 ahead of it
/// by 20 m in lane 3, both 200 frames long.
fn scenario() -> Arc<Scenario> {
    scenario_of(&[(1, 5.49, 0.0), (2, 9.15, 20.0)])
}

/// Straight vehicles at 10 m/s, 200 frames long, each `(id, x, y at the first frame)`.
fn scenario_of(vehicles: &[(u32, f32, f32)]) -> Arc<Scenario> {
    let ys: Vec<Box<dyn Fn(u32) -> f32>> =
        vehicles.iter().map(|&(_, _, y0)| Box::new(move |k: u32| y0 + k as f32) as _).collect();
    let tracks: Vec<(u32, f32, &dyn Fn(u32) -> f32)> =
        vehicles.iter().zip(&ys).map(|(&(v, x, _), y)| (v, x, &**y)).collect();
    Arc::new(Scenario::straight(&tracks, 200).unwrap())
}

#[test]
fn an_episode_runs_from_three_seconds_in_to_the_end_of_the_track() {
    let sc = scenario();
    let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
    let mut obs = ContextGrid::new();
    env.reset(0, &mut obs).unwrap();
    assert_eq!(env.frame(), Some(30));
    let mut steps = 0;
    loop {
        let s = env.step(Action::CRUISE, &mut obs).unwrap();
        steps += 1;
        // Cruising replays the log exactly on a straight constant-speed track.
        assert!(s.reward.r_imit.abs() < 1e-3, "step {steps}: {:?}", s.reward);
        assert!(s.outcome.accel.abs() < 1e-3);
        assert!(!s.outcome.near_collision && !s.outcome.off_road);
        if s.done {
            break;
        }
    }
    assert_eq!(steps, 200 - 30);
    assert!(env.step(Action::CRUISE, &mut obs).is_err(), "stepping a finished episode fails");
}

#[test]
fn the_unicycle_follows_the_update_equation() {
    let sc = scenario();
    let mut cfg = EnvConfig::default();
    cfg.actions.steering = crate::action::Steering::YawRate;
    let mut env = Env::new(Arc::clone(&sc), cfg);
    let mut obs = ContextGrid::new();
    env.reset(0, &mut obs).unwrap();
    let (x0, y0) = env.ego_position().unwrap();
    let a = Action::new(Lateral::SoftRight, Longitudinal::Accelerate);
    env.step(a, &mut obs).unwrap();
    // v = 10 (1 m per 0.1 s), φ = 0; v_up = 10.1, φ_up = 0.01.
    let (x1, y1) = env.ego_position().unwrap();
    assert!((x1 - (x0 + 10.1 * 0.01f64.sin() * 0.1)).abs() < 1e-9);
    assert!((y1 - (y0 + 10.1 * 0.01f64.cos() * 0.1)).abs() < 1e-9);
    let (v, yaw) = env.ego_kinematics().unwrap();
    assert!((v - 10.1).abs() < 1e-6 && (yaw - 0.01).abs() < 1e-9);
    // A jerk: soft right → soft left moves the lateral index by two.
    let s = env.step(Action::new(Lateral::SoftLeft, Longitudinal::Accelerate), &mut obs).unwrap();
    assert!(s.outcome.jerk);
    assert!((s.outcome.accel - 1.0).abs() < 1e-6);
}

#[test]
fn observations_carry_the_ego_state() {
    let sc = scenario();
    let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
    let mut obs = ContextGrid::new();
    env.reset(0, &mut obs).unwrap();
    // Vehicle 1 at x = 5.49 m: lane 1 (from 0) of 3.6576 m, 0.0 from its centre; left of
    // the road's centre; straight at 10 m/s; its route keeps the lane; the vehicle ahead
    // drives in the lane to the right, so its own lane ahead is free.
    let e = obs.ego();
    let on_road = 5.49 / env.road_width() - 0.5;
    let want = [5.49 / 3.6576 - 1.5, on_road, 0.0, -0.5, 0.0, 1.0, 0.0];
    for (got, want) in e.iter().zip(want) {
        assert!((f64::from(*got) - want).abs() < 1e-3, "{e:?} vs {want:?}");
    }
    // Braking and steering left into lane 0: slower, heading left, and the route (its
    // recorded vehicle stays in lane 1) asks for one lane to the right.
    for _ in 0..20 {
        env.step(Action::new(Lateral::HardLeft, Longitudinal::Brake), &mut obs).unwrap();
    }
    let (x, _) = env.ego_position().unwrap();
    assert!(x < 3.6576, "still in lane 1 at x = {x}");
    let e = obs.ego();
    assert!(e[1] < want[1] as f32, "{e:?}");
    assert!(e[2] < 0.0 && e[3] < -0.5, "{e:?}");
    assert_eq!(e[4], 0.5, "{e:?}");
}

#[test]
fn the_ego_state_measures_the_lead_vehicle_not_the_log() {
    // Vehicle 2 drives 20 m ahead of vehicle 1 in the same lane.
    let sc = scenario_of(&[(1, 5.49, 0.0), (2, 5.49, 20.0)]);
    let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
    let mut obs = ContextGrid::new();
    env.reset(0, &mut obs).unwrap();
    let e = obs.ego();
    assert!((f64::from(e[5]) - 20.0 / grid::LEAD_RANGE_M).abs() < 1e-3, "{e:?}");
    assert!(e[6].abs() < 1e-3, "same speed, no closing: {e:?}");
    // Braking: the gap opens and the lead pulls away (negative closing speed).
    for _ in 0..5 {
        env.step(Action::new(Lateral::SameLane, Longitudinal::Brake), &mut obs).unwrap();
    }
    let e2 = obs.ego();
    assert!(e2[5] > e[5] && e2[6] < -0.1, "{e2:?}");
}

#[test]
fn the_policy_never_sees_where_the_recorded_driver_is() {
    // Two scenes that differ only in the ego's own recorded track after frame 40: in one
    // the recorded driver keeps 10 m/s, in the other it speeds up to 15 m/s (same lane).
    // Driven by the same actions, the ego sees the same state in both.
    let lead = |k: u32| 40.0 + k as f32;
    let steady =
        Arc::new(Scenario::straight(&[(1, 5.49, &|k| k as f32), (2, 5.49, &lead)], 200).unwrap());
    let speeds_up = |k: u32| if k < 40 { k as f32 } else { 40.0 + 1.5 * (k - 40) as f32 };
    let faster =
        Arc::new(Scenario::straight(&[(1, 5.49, &speeds_up), (2, 5.49, &lead)], 200).unwrap());
    let (mut a, mut b) =
        (Env::new(steady, EnvConfig::default()), Env::new(faster, EnvConfig::default()));
    let (mut oa, mut ob) = (ContextGrid::new(), ContextGrid::new());
    a.reset(0, &mut oa).unwrap();
    b.reset(0, &mut ob).unwrap();
    for _ in 0..30 {
        let act = Action::new(Lateral::SameLane, Longitudinal::Cruise);
        let (sa, sb) = (a.step(act, &mut oa).unwrap(), b.step(act, &mut ob).unwrap());
        assert_eq!(oa.ego(), ob.ego());
        assert_eq!(oa.values(), ob.values());
        // The reward still measures the recorded driver (Algorithm 2's imitation term).
        let _ = (sa, sb);
    }
    assert_ne!(
        a.step(Action::CRUISE, &mut oa).unwrap().reward.total,
        b.step(Action::CRUISE, &mut ob).unwrap().reward.total,
        "the scenes should differ in the reward"
    );
}

#[test]
fn the_grid_sees_the_other_vehicle_ahead_right() {
    let sc = scenario();
    let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
    let mut obs = ContextGrid::new();
    env.reset(0, &mut obs).unwrap();
    // Vehicle 2 is 20 m (65.6 ft) ahead, one lane right: row 6 − round(65.6/15) = 2.
    assert_eq!(obs.get(29, 2, 2), 1.0);
    assert_eq!(obs.values()[..30 * 39].iter().filter(|&&v| v == 1.0).count(), 30);
    // Its predicted future stays 20 m ahead relative to the ego's projection.
    assert_eq!(obs.get(30, 2, 2), crate::grid::pom(1));
}

#[test]
fn steering_off_the_road_is_penalised() {
    let sc = scenario();
    let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
    let mut obs = ContextGrid::new();
    env.reset(0, &mut obs).unwrap();
    let mut off = false;
    for _ in 0..60 {
        let s = env.step(Action::new(Lateral::HardLeft, Longitudinal::Cruise), &mut obs).unwrap();
        if s.outcome.off_road {
            assert_eq!(s.reward.r_off_road, -6.0);
            off = true;
            break;
        }
    }
    assert!(off, "hard left for 6 s leaves the road");
}

#[test]
fn logged_observations_match_the_first_observation_of_an_episode() {
    let sc = scenario();
    let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
    let mut obs = ContextGrid::new();
    env.reset(0, &mut obs).unwrap();
    let mut seen = 0;
    logged_observations(&sc, 0, GridMode::PMP, &GridGeometry::default(), |k, row, g| {
        if k == 29 {
            assert_eq!(g.values(), obs.values());
            assert_eq!(row, 29);
        }
        seen += 1;
    })
    .unwrap();
    assert_eq!(seen, 200 - 29);
}

#[test]
fn vec_env_restarts_finished_episodes() {
    let sc = scenario();
    let mut v = VecEnv::new(sc, EnvConfig::default(), 3, 1).unwrap();
    let mut out = Vec::new();
    for _ in 0..400 {
        v.step(&[Action::CRUISE; 3], &mut out).unwrap();
    }
    assert_eq!(out.len(), 3);
    assert!(v.episodes_done >= 6, "{}", v.episodes_done);
}

#[test]
fn the_road_guard_keeps_decisions_that_stay_on_the_road_and_turns_the_others_back() {
    // Vehicle 1 drives 1.2 m from the left edge (x = 0), vehicle 2 1.2 m from the right one.
    let width = 6.0 * LANE_WIDTH_M;
    let sc = scenario_of(&[(1, 1.2, 0.0), (2, width as f32 - 1.2, 0.0)]);
    let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
    let mut obs = ContextGrid::new();
    let hard_left = Action::new(Lateral::HardLeft, Longitudinal::Accelerate);
    let hard_right = Action::new(Lateral::HardRight, Longitudinal::Decelerate);
    env.reset(0, &mut obs).unwrap();
    // Held for 1 s, hard left (1.8 m/s) crosses the left edge; soft left (0.7 m/s, then
    // straightening) does not; the longitudinal part is kept.
    assert!(env.road_excursion(hard_left, 10).unwrap() > 0.0);
    assert_eq!(env.road_excursion(Action::CRUISE, 10), Some(0.0));
    assert_eq!(env.road_guard(hard_right, 10), hard_right, "away from the edge: kept");
    assert_eq!(env.road_guard(Action::CRUISE, 10), Action::CRUISE);
    let guarded = env.road_guard(hard_left, 10);
    assert_eq!(guarded.longitudinal, Longitudinal::Accelerate);
    assert_eq!(guarded.lateral, Lateral::SoftLeft, "the nearest lateral action that stays on");
    // Driving what the guard lets through never leaves the road, even when asked to.
    for _ in 0..15 {
        let a = env.road_guard(hard_left, 10);
        for _ in 0..10 {
            let s = env.step(a, &mut obs).unwrap();
            assert!(!s.outcome.off_road, "{:?}", env.ego_position());
        }
    }
    // The same on the right edge.
    env.reset(1, &mut obs).unwrap();
    assert_eq!(env.road_guard(hard_right, 10).lateral, Lateral::SoftRight);
    assert_eq!(env.road_guard(hard_left, 10), hard_left);
    // Unguarded, hard left leaves the road within the first second.
    env.reset(0, &mut obs).unwrap();
    let off = (0..10).any(|_| env.step(hard_left, &mut obs).unwrap().outcome.off_road);
    assert!(off, "the test's hard left must leave the road unguarded");
    // Off the road already, the guard steers back: the action that leaves it least.
    let back = env.road_guard(Action::CRUISE, 10);
    assert!(back.lateral > Lateral::SameLane, "{back}");
}

#[test]
fn same_lane_at_a_crawl_keeps_the_roads_direction() {
    // A standing vehicle: "same lane" must not turn it (0.0's signum is +1).
    let (dv, dphi) = ActionConfig::default().steer(Action::CRUISE, 0.0, 0.0);
    assert_eq!((dv, dphi), (0.0, 0.0));
    let (_, dphi) = ActionConfig::default().steer(Action::CRUISE, 0.3, 0.1);
    assert!(dphi < 0.0, "steers back toward the road's direction: {dphi}");
}

#[test]
fn an_ego_whose_log_steps_backwards_starts_standing_along_the_road() {
    // Vehicle 1 creeps backwards (position noise of a standing vehicle) for its first 40
    // frames, then drives on at 10 m/s.
    let y = |k: u32| if k < 40 { -0.02 * k as f32 } else { -0.8 + (k - 40) as f32 };
    let tracks: [(u32, f32, &dyn Fn(u32) -> f32); 1] = [(1, 5.49, &y)];
    let sc = Arc::new(Scenario::straight(&tracks, 200).unwrap());
    let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
    let mut obs = ContextGrid::new();
    env.reset(0, &mut obs).unwrap();
    assert_eq!(env.ego_kinematics(), Some((0.0, 0.0)), "standing, heading along the road");
    // Cruising it stays put; accelerating it drives forward, in its lane.
    let (x0, y0) = env.ego_position().unwrap();
    for _ in 0..30 {
        env.step(Action::new(Lateral::SameLane, Longitudinal::Accelerate), &mut obs).unwrap();
    }
    let (x1, y1) = env.ego_position().unwrap();
    assert!(y1 > y0 + 1.0 && (x1 - x0).abs() < 1e-6, "({x0}, {y0}) → ({x1}, {y1})");
    // A forward log keeps its speed and heading.
    env.reset_at(0, 45, &mut obs).unwrap();
    let (v, yaw) = env.ego_kinematics().unwrap();
    assert!((v - 10.0).abs() < 1e-3 && yaw.abs() < 1e-9, "{v} {yaw}");
}
