//! The microscopic simulation: drivers and vehicles, IDM car following, MOBIL lane changes,
//! demand and the bottleneck, recording in NGSIM units, and [`simulate`].

use std::collections::VecDeque;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Exp, StandardNormal};

use super::{RUN_IN_M, RUN_OUT_M, SynthConfig, SynthRow, TrafficParams};
use crate::Result;
use crate::ngsim::nominal_start_ms;
use crate::units::{DT, FPS, LANE_WIDTH_M, M_PER_FT};

/// Hardest physically possible braking, m/s² (IDM emergencies are clipped to it).
const MAX_DECEL: f64 = 9.0;
/// Distance over which the desired speed falls to the bottleneck speed, metres; a sudden
/// drop would make free vehicles brake at the limit.
const BOTTLENECK_RAMP_M: f64 = 60.0;
/// Arrivals that may wait at the entry per lane; beyond that the demand is simply not met
/// (it only matters when the entry is blocked by a queue).
const PENDING_CAP: usize = 20;
/// A driver reconsiders its lane every this many frames (staggered by vehicle id), which is
/// how often humans look, and keeps the cost of MOBIL small.
const MOBIL_PERIOD: u64 = 10;
/// Smallest bumper-to-bumper distance the integrator lets happen, metres; a last-resort
/// guard for the rare case where IDM cannot brake in time after a cut-in.
const MIN_SPACE_M: f64 = 0.3;
/// Margin between the vehicle's side and the lane marking that the lateral wander keeps,
/// metres.
const WANDER_MARGIN_M: f64 = 0.05;

/// Mixed into the seed of the generator of the bottleneck oscillation's phases.
const WAVE_SEED: u64 = 0x5741_5645;
/// Seeds the generator of the speed recording error (`TrafficParams::speed_error_mps`).
const SPEED_ERROR_SEED: u64 = 0x5350_4545;

/// One driver's IDM/MOBIL parameters (SI).
#[derive(Debug, Clone, Copy)]
struct Driver {
    /// Desired speed on the open road.
    v0: f64,
    /// Desired speed inside the bottleneck.
    v0_bottleneck: f64,
    t: f64,
    s0: f64,
    a: f64,
    b: f64,
    /// `2 √(a b)`, the denominator of IDM's dynamic term.
    two_sqrt_ab: f64,
    /// Reaction delay, frames (0: none).
    delay: usize,
}

/// A lane change in progress.
#[derive(Debug, Clone, Copy)]
struct LaneChange {
    to: usize,
    elapsed: f64,
    duration: f64,
}

#[derive(Debug)]
struct Vehicle {
    id: u32,
    class: u8,
    length_ft: f32,
    width_ft: f32,
    length: f64,
    drv: Driver,
    /// Front position, metres from the section start.
    y: f64,
    v: f64,
    /// Acceleration applied in the last step.
    acc: f64,
    /// Lateral position of the centre line, metres from the left edge.
    x: f64,
    /// Current lane (0-based); during a change, the lane being left.
    lane: usize,
    lc: Option<LaneChange>,
    cooldown: f64,
    /// Lane the driver must reach (an exit or a connecting road beyond the section).
    route: Option<usize>,
    /// Lateral wander: (amplitude m, angular frequency rad/s, phase) of two sinusoids.
    wander: [(f64, f64, f64); 2],
    wander_max: f64,
    /// Recording error of the longitudinal position: (amplitude m, angular frequency rad/s,
    /// phase) of two sinusoids.
    y_error: [(f64, f64, f64); 2],
    /// The recording error of the speed at this frame, m/s (an AR(1) process).
    speed_error: f64,
    noise: f64,
    /// Accelerations chosen and not yet applied (the reaction delay), oldest first.
    chosen: VecDeque<f64>,
    rows: Vec<SynthRow>,
}

impl Vehicle {
    /// Lanes the vehicle occupies: its lane, and the target lane during a change.
    fn lanes(&self) -> (usize, Option<usize>) {
        (self.lane, self.lc.map(|c| c.to))
    }
}

/// Quintic smoothstep: zero lateral speed and acceleration at both ends of a lane change.
#[inline]
fn smooth(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}

#[inline]
fn lane_centre(lane: usize) -> f64 {
    (lane as f64 + 0.5) * LANE_WIDTH_M
}

struct Sim {
    p: TrafficParams,
    lanes: usize,
    section: f64,
    y_min: f64,
    y_max: f64,
    /// Start and end of the bottleneck, metres from the section start.
    bottleneck_y: Option<(f64, f64)>,
    /// Per lane, the factor on the bottleneck speed.
    lane_factor: Vec<f64>,
    /// Phases of the bottleneck's two sinusoids (`TrafficParams::bottleneck_wave_amp`).
    wave_phase: [f64; 2],
    /// The bottleneck's speed factor at this step (1 without the oscillation).
    wave: f64,
    vehs: Vec<Vehicle>,
    /// Per lane, vehicle indices ascending in `y`; a changing vehicle is in both its lanes.
    lists: Vec<Vec<usize>>,
    /// Per vehicle, its leader in its own lane and in its target lane.
    leaders: Vec<[Option<usize>; 2]>,
    pending: Vec<VecDeque<Vehicle>>,
    next_arrival: Vec<f64>,
    rng: StdRng,
    next_id: u32,
    time: f64,
    step: u64,
    finished: Vec<Vec<SynthRow>>,
    // Scratch buffers reused every step.
    acc: Vec<f64>,
    y_new: Vec<f64>,
    v_new: Vec<f64>,
    /// Per `Lane_ID`, the recorded vehicles: (index, y m, Local_X ft, Lane_ID).
    rec: Vec<Vec<(usize, f64, f64, u8)>>,
    built: Vec<(usize, SynthRow)>,
    /// Draws of the speed recording error, apart from the simulation's own, so that without
    /// the error the traffic is the same draw for draw.
    speed_error_rng: StdRng,
}

impl Sim {
    fn new(cfg: &SynthConfig, p: TrafficParams) -> Sim {
        let section = cfg.location.section_length_m();
        let lanes = cfg.location.road_lanes().max(1) as usize;
        let bottleneck_y = p
            .bottleneck_speed_mps
            .map(|_| (p.bottleneck_start * section, p.bottleneck_end * section));
        // The merge that causes the bottleneck is on the right: right lanes discharge slower.
        let lane_factor = (0..lanes)
            .map(|l| {
                let pos = if lanes > 1 { l as f64 / (lanes - 1) as f64 } else { 0.5 };
                1.0 + p.bottleneck_lane_spread * (1.0 - 2.0 * pos)
            })
            .collect();
        // Drawn from their own generator, so that without the oscillation the traffic is the
        // same draw for draw as before it existed.
        let mut wave_rng = StdRng::seed_from_u64(cfg.seed ^ WAVE_SEED);
        let tau = std::f64::consts::TAU;
        let wave_phase = [wave_rng.random::<f64>() * tau, wave_rng.random::<f64>() * tau];
        Sim {
            p,
            lanes,
            section,
            y_min: -RUN_IN_M,
            y_max: section + RUN_OUT_M,
            bottleneck_y,
            lane_factor,
            wave_phase,
            wave: 1.0,
            vehs: Vec::new(),
            lists: vec![Vec::new(); lanes],
            leaders: Vec::new(),
            pending: (0..lanes).map(|_| VecDeque::new()).collect(),
            next_arrival: vec![0.0; lanes],
            rng: StdRng::seed_from_u64(cfg.seed),
            next_id: 1,
            time: 0.0,
            step: 0,
            finished: Vec::new(),
            acc: Vec::new(),
            y_new: Vec::new(),
            v_new: Vec::new(),
            rec: vec![Vec::new(); lanes],
            built: Vec::new(),
            speed_error_rng: StdRng::seed_from_u64(cfg.seed ^ SPEED_ERROR_SEED),
        }
    }

    fn normal(&mut self) -> f64 {
        self.rng.sample(StandardNormal)
    }

    /// A normal draw around `mean` with relative spread `rel`, kept within ±2.5 spreads.
    fn around(&mut self, mean: f64, rel: f64) -> f64 {
        mean * (1.0 + rel * self.normal().clamp(-2.5, 2.5))
    }

    /// Draws a new vehicle (class, size, driver) in `lane`, not yet placed.
    fn draw_vehicle(&mut self, lane: usize) -> Vehicle {
        let p = &self.p;
        let (moto, truck) = (p.motorcycle_share, p.truck_share);
        let (v0_mean, spread, t_mean, s0_mean, a_mean, b) = (
            p.desired_speed_mps,
            p.desired_speed_spread,
            p.time_headway_s,
            p.min_gap_m,
            p.max_accel_mps2,
            p.comfort_decel_mps2,
        );
        let v0_b_mean = p.bottleneck_speed_mps.unwrap_or(f64::INFINITY);
        let wander_ft = p.lateral_wander_ft;
        let route_share = p.route_share;
        let (t_spread, s0_spread, a_spread, reaction) =
            (p.time_headway_spread, p.min_gap_spread, p.max_accel_spread, p.reaction_time_s);
        let p_y_error = p.position_error_m;
        let u: f64 = self.rng.random();
        let class = if u < moto {
            1
        } else if u < moto + truck {
            3
        } else {
            2
        };
        let (length_ft, width_ft) = match class {
            1 => (self.around(7.0, 0.07), self.around(2.8, 0.1)),
            3 => (self.rng.random_range(30.0..60.0), self.around(8.2, 0.02)),
            _ => (
                (15.8 + 1.1 * self.normal()).clamp(13.5, 19.0),
                (6.5 + 0.3 * self.normal()).clamp(5.6, 7.4),
            ),
        };
        let length_ft = (length_ft * 10.0).round() / 10.0;
        let width_ft = (width_ft * 10.0).round() / 10.0;
        // Trucks are slower, keep longer gaps and accelerate gently; motorcycles are brisk.
        let (v0_k, t_k, s0_k, a_k) = match class {
            1 => (1.05, 0.9, 0.8, 1.4),
            3 => (0.9, 1.2, 1.3, 0.6),
            _ => (1.0, 1.0, 1.0, 1.0),
        };
        let f = 1.0 + spread * self.normal().clamp(-2.5, 2.5);
        let v0 = v0_mean * f * v0_k;
        let v0_bottleneck = v0_b_mean * f;
        let t = self.around(t_mean, t_spread) * t_k;
        let s0 = self.around(s0_mean, s0_spread) * s0_k;
        let a = self.around(a_mean, a_spread) * a_k;
        let delay = if reaction > 0.0 {
            (reaction * self.rng.random_range(0.5..1.5) / DT).round() as usize
        } else {
            0
        };
        let drv =
            Driver { v0, v0_bottleneck, t, s0, a, b, two_sqrt_ab: 2.0 * (a * b).sqrt(), delay };
        let length = length_ft * M_PER_FT;
        let width = width_ft * M_PER_FT;
        let wander_max = ((LANE_WIDTH_M - width) / 2.0 - WANDER_MARGIN_M).max(0.0);
        let route = if self.rng.random::<f64>() < route_share {
            Some(self.rng.random_range(0..self.lanes))
        } else {
            None
        };
        let mut wander = [(0.0, 0.0, 0.0); 2];
        for w in &mut wander {
            let amp = wander_ft * M_PER_FT * self.rng.random_range(0.3..1.0);
            let period: f64 = self.rng.random_range(8.0..30.0);
            let phase = self.rng.random_range(0.0..std::f64::consts::TAU);
            *w = (amp, std::f64::consts::TAU / period, phase);
        }
        let mut y_error = [(0.0, 0.0, 0.0); 2];
        if p_y_error > 0.0 {
            for e in &mut y_error {
                let amp = p_y_error * self.rng.random_range(0.3..1.0);
                let period: f64 = self.rng.random_range(10.0..40.0);
                let phase = self.rng.random_range(0.0..std::f64::consts::TAU);
                *e = (amp, std::f64::consts::TAU / period, phase);
            }
        }
        Vehicle {
            id: 0,
            class,
            length_ft: length_ft as f32,
            width_ft: width_ft as f32,
            length,
            drv,
            y: 0.0,
            v: 0.0,
            acc: 0.0,
            x: lane_centre(lane),
            lane,
            lc: None,
            cooldown: 0.0,
            route,
            wander,
            wander_max,
            y_error,
            speed_error: 0.0,
            noise: 0.0,
            chosen: VecDeque::with_capacity(delay + 1),
            rows: Vec::new(),
        }
    }

    /// Desired speed of a driver at position `y` in `lane`.
    #[inline]
    fn desired(&self, d: &Driver, y: f64, lane: usize) -> f64 {
        match self.bottleneck_y {
            None => d.v0,
            Some((start, end)) => {
                let vb = (d.v0_bottleneck * self.lane_factor[lane] * self.wave).min(d.v0);
                if y >= end {
                    // Past the merge: the open road again (IDM accelerates towards it).
                    d.v0
                } else if y >= start {
                    vb
                } else if y > start - BOTTLENECK_RAMP_M {
                    let w = (start - y) / BOTTLENECK_RAMP_M;
                    vb + (d.v0 - vb) * w
                } else {
                    d.v0
                }
            }
        }
    }

    /// Acceleration of vehicle `i` behind `leader` (or on a free road): IDM blended with
    /// the constant-acceleration heuristic (the "ACC model" of Kesting, Treiber & Helbing
    /// 2010). Plain IDM brakes hard whenever a gap becomes small, even when the leader that
    /// just cut in is not slower; human drivers (and the NGSIM data) accept such gaps and
    /// reopen them gently, which is what makes lane changes into dense queues possible.
    #[inline]
    fn idm(&self, i: usize, leader: Option<usize>) -> f64 {
        let me = &self.vehs[i];
        let d = &me.drv;
        let v0 = self.desired(d, me.y, me.lane);
        let v = me.v;
        let r = v / v0;
        let r2 = r * r;
        // Clipped so that entering the bottleneck means comfortable, not emergency, braking.
        let free = (d.a * (1.0 - r2 * r2)).max(-d.b);
        let Some(j) = leader else {
            return free;
        };
        let l = &self.vehs[j];
        let s = (l.y - l.length - me.y).max(0.1);
        let s_star = d.s0 + (v * d.t + v * (v - l.v) / d.two_sqrt_ab).max(0.0);
        let q = s_star / s;
        let a_idm = free - d.a * q * q;
        let c = self.p.coolness;
        if c <= 0.0 {
            return a_idm.max(-MAX_DECEL);
        }
        let a_l = l.acc.min(d.a);
        let denom = l.v * l.v - 2.0 * s * a_l;
        let a_cah = if l.v * (v - l.v) <= -2.0 * s * a_l && denom > 1e-9 {
            v * v * a_l / denom
        } else {
            let dv = (v - l.v).max(0.0);
            a_l - dv * dv / (2.0 * s)
        };
        let a = if a_idm >= a_cah {
            a_idm
        } else {
            (1.0 - c) * a_idm + c * (a_cah + d.b * ((a_idm - a_cah) / d.b).tanh())
        };
        a.max(-MAX_DECEL)
    }

    /// Rebuilds the per-lane order and every vehicle's leaders.
    fn build_lists(&mut self) {
        for l in &mut self.lists {
            l.clear();
        }
        for (i, v) in self.vehs.iter().enumerate() {
            let (a, b) = v.lanes();
            self.lists[a].push(i);
            if let Some(b) = b {
                self.lists[b].push(i);
            }
        }
        let vehs = &self.vehs;
        for l in &mut self.lists {
            // Ties broken by id so that the order, and hence the output, is deterministic.
            l.sort_unstable_by(|&a, &b| {
                vehs[a].y.total_cmp(&vehs[b].y).then(vehs[a].id.cmp(&vehs[b].id))
            });
        }
        self.leaders.clear();
        self.leaders.resize(self.vehs.len(), [None, None]);
        for (lane, l) in self.lists.iter().enumerate() {
            for (k, &i) in l.iter().enumerate() {
                let slot = usize::from(self.vehs[i].lane != lane);
                self.leaders[i][slot] = l.get(k + 1).copied();
            }
        }
    }

    fn accelerations(&mut self) {
        let rho = (-DT / self.p.accel_noise_tau_s).exp();
        let kick = self.p.accel_noise_mps2 * (1.0 - rho * rho).sqrt();
        let urgent = -self.p.safe_decel_mps2;
        self.acc.clear();
        for i in 0..self.vehs.len() {
            let [l0, l1] = self.leaders[i];
            let mut a = self.idm(i, l0);
            if self.vehs[i].lc.is_some() {
                a = a.min(self.idm(i, l1));
            }
            let z = self.normal();
            let v = &mut self.vehs[i];
            v.noise = v.noise * rho + kick * z;
            let chosen = a + v.noise;
            // The reaction delay: what was chosen `delay` frames ago is applied now, unless
            // the situation calls for hard braking, to which drivers react at once.
            let applied = if v.drv.delay == 0 {
                chosen
            } else {
                v.chosen.push_back(chosen);
                let old = if v.chosen.len() > v.drv.delay {
                    v.chosen.pop_front().unwrap_or(chosen)
                } else {
                    // Just entered: it has been driving as it would now.
                    chosen
                };
                if chosen < urgent { chosen.min(old) } else { old }
            };
            self.acc.push(applied.clamp(-MAX_DECEL, v.drv.a * 1.2));
        }
    }

    /// Where `i` would slot into `lane`: (leader, follower).
    fn neighbours_in(&self, lane: usize, i: usize) -> (Option<usize>, Option<usize>) {
        let list = &self.lists[lane];
        let me = &self.vehs[i];
        let k = list.partition_point(|&j| {
            let o = &self.vehs[j];
            (o.y, o.id) < (me.y, me.id)
        });
        let leader = list[k..].iter().copied().find(|&j| j != i);
        let follower = list[..k].last().copied();
        (leader, follower)
    }

    /// MOBIL: the lane `i` should move to, if any.
    fn mobil(&self, i: usize) -> Option<(usize, usize)> {
        let me = &self.vehs[i];
        let p = &self.p;
        let (leader, follower) = self.neighbours_in(me.lane, i);
        let a_me = self.idm(i, leader);
        // The old follower gains the gap the changer leaves.
        let old_follower_gain = match follower {
            Some(f) => self.idm(f, leader) - self.idm(f, Some(i)),
            None => 0.0,
        };
        let mut best: Option<(f64, usize, usize)> = None;
        let candidates = [me.lane.checked_sub(1), Some(me.lane + 1).filter(|&l| l < self.lanes)];
        // Drivers with a route change only towards it, and more eagerly near the end.
        let urgency = ((me.y - self.y_min) / (self.section - self.y_min)).clamp(0.2, 1.0);
        for target in candidates.into_iter().flatten() {
            let bias = match me.route {
                None => 0.0,
                Some(r) if r.abs_diff(target) < r.abs_diff(me.lane) => p.route_bias_mps2 * urgency,
                Some(_) => continue,
            };
            let (nl, nf) = self.neighbours_in(target, i);
            if let Some(l) = nl {
                let o = &self.vehs[l];
                if o.y - o.length - me.y < me.drv.s0 * 0.5 {
                    continue;
                }
            }
            if let Some(f) = nf {
                let o = &self.vehs[f];
                if me.y - me.length - o.y < o.drv.s0 * 0.5 {
                    continue;
                }
            }
            let a_new = self.idm(i, nl);
            if a_new < -p.safe_decel_mps2 {
                continue;
            }
            let new_follower_gain = match nf {
                Some(f) => {
                    let after = self.idm(f, Some(i));
                    if after < -p.safe_decel_mps2 {
                        continue;
                    }
                    after - self.idm(f, nl)
                }
                None => 0.0,
            };
            let incentive =
                a_new - a_me + p.politeness * (new_follower_gain + old_follower_gain) + bias;
            if incentive > p.lane_change_threshold_mps2
                && best.is_none_or(|(b, _, _)| incentive > b)
            {
                let k = self.lists[target].partition_point(|&j| {
                    let o = &self.vehs[j];
                    (o.y, o.id) < (me.y, me.id)
                });
                best = Some((incentive, target, k));
            }
        }
        best.map(|(_, target, k)| (target, k))
    }

    fn lane_changes(&mut self) {
        for i in 0..self.vehs.len() {
            let v = &self.vehs[i];
            if v.lc.is_some()
                || v.cooldown > 0.0
                || v.v < 1.0
                || !(self.y_min + 20.0..=self.section).contains(&v.y)
                || !(self.step + u64::from(v.id)).is_multiple_of(MOBIL_PERIOD)
            {
                continue;
            }
            if let Some((target, k)) = self.mobil(i) {
                let duration =
                    self.rng.random_range(self.p.lane_change_min_s..=self.p.lane_change_max_s);
                self.vehs[i].lc = Some(LaneChange { to: target, elapsed: 0.0, duration });
                // Later decisions in this step must see the new occupant of the target lane.
                self.lists[target].insert(k, i);
            }
        }
    }

    fn integrate(&mut self) {
        self.y_new.clear();
        self.v_new.clear();
        for (veh, &a) in self.vehs.iter().zip(&self.acc) {
            let (v, y) = (veh.v, veh.y);
            let v1 = v + a * DT;
            let (v1, dy) = if v1 >= 0.0 {
                (v1, v * DT + 0.5 * a * DT * DT)
            } else {
                // Stops within the step: travels only its stopping distance.
                (0.0, if a < 0.0 { -v * v / (2.0 * a) } else { 0.0 })
            };
            self.y_new.push(y + dy.max(0.0));
            self.v_new.push(v1);
        }
        // Last-resort guard against overlaps, front to back in every lane.
        for list in &self.lists {
            for k in (0..list.len().saturating_sub(1)).rev() {
                let (f, l) = (list[k], list[k + 1]);
                let limit = self.y_new[l] - self.vehs[l].length - MIN_SPACE_M;
                if self.y_new[f] > limit {
                    self.y_new[f] = limit.max(self.vehs[f].y);
                    self.v_new[f] = self.v_new[f].min(self.v_new[l]);
                }
            }
        }
        let t = self.time + DT;
        for (i, v) in self.vehs.iter_mut().enumerate() {
            v.acc = (self.v_new[i] - v.v) / DT;
            v.v = self.v_new[i];
            v.y = self.y_new[i];
            v.cooldown -= DT;
            let mut base = lane_centre(v.lane);
            if let Some(mut c) = v.lc {
                c.elapsed += DT;
                if c.elapsed >= c.duration {
                    v.lane = c.to;
                    v.lc = None;
                    v.cooldown = self.p.lane_change_cooldown_s;
                    base = lane_centre(v.lane);
                } else {
                    let from = lane_centre(v.lane);
                    base = from + (lane_centre(c.to) - from) * smooth(c.elapsed / c.duration);
                    v.lc = Some(c);
                }
            }
            let offset: f64 = v.wander.iter().map(|&(amp, w, ph)| amp * (w * t + ph).sin()).sum();
            v.x = base + offset.clamp(-v.wander_max, v.wander_max);
        }
        self.time = t;
    }

    /// Poisson arrivals, and insertion at the entry where the gap is safe.
    fn inflow(&mut self) {
        let rate = self.p.inflow_veh_per_h_per_lane / 3600.0;
        for lane in 0..self.lanes {
            if rate > 0.0 {
                while self.next_arrival[lane] <= self.time {
                    let gap =
                        Exp::new(rate).map(|e| e.sample(&mut self.rng)).unwrap_or(f64::INFINITY);
                    self.next_arrival[lane] += gap;
                    if self.pending[lane].len() < PENDING_CAP {
                        let v = self.draw_vehicle(lane);
                        self.pending[lane].push_back(v);
                    }
                }
            }
            let Some(cand) = self.pending[lane].front() else { continue };
            let leader = self.lists[lane].first().copied();
            let y = self.y_min;
            let v0 = self.desired(&cand.drv, y, lane);
            let speed = match leader {
                Some(j) => {
                    let l = &self.vehs[j];
                    let gap = l.y - l.length - y;
                    let v = l.v.min(v0);
                    if gap < cand.drv.s0 + v * cand.drv.t {
                        continue;
                    }
                    v
                }
                None => v0,
            };
            if let Some(mut v) = self.pending[lane].pop_front() {
                v.y = y;
                v.v = speed;
                v.id = self.next_id;
                self.next_id += 1;
                let i = self.vehs.len();
                self.vehs.push(v);
                self.lists[lane].insert(0, i);
            }
        }
    }

    /// Fills the road with traffic near the level's steady state, so that a short warm-up
    /// suffices.
    fn prefill(&mut self) {
        let p = &self.p;
        let rate = p.inflow_veh_per_h_per_lane / 3600.0;
        let vb = p.bottleneck_speed_mps.unwrap_or(p.desired_speed_mps).min(p.desired_speed_mps);
        // A demand above the bottleneck's (rough) capacity means a queue back to the entry:
        // start with one everywhere. Otherwise start near the speeds drivers want, at the
        // spacing the demand implies.
        let queue_speed = 0.8 * vb;
        // 5 m: a typical vehicle length.
        let capacity = queue_speed / (p.min_gap_m + queue_speed * p.time_headway_s + 5.0);
        let saturated = p.bottleneck_speed_mps.is_some() && rate > capacity;
        // Only its desired speeds matter here.
        let mean = Driver {
            v0: p.desired_speed_mps,
            v0_bottleneck: vb,
            t: p.time_headway_s,
            s0: p.min_gap_m,
            a: p.max_accel_mps2,
            b: p.comfort_decel_mps2,
            two_sqrt_ab: 1.0,
            delay: 0,
        };
        let mut placed: Vec<Vehicle> = Vec::new();
        for lane in 0..self.lanes {
            let mut y = self.y_max - 1.0;
            while y >= self.y_min {
                let mut v = self.draw_vehicle(lane);
                let speed =
                    if saturated { queue_speed } else { 0.9 * self.desired(&mean, y, lane) };
                let spacing_eq = v.drv.s0 + speed * v.drv.t + v.length;
                let spacing = if saturated || rate <= 0.0 {
                    spacing_eq * self.rng.random_range(1.0..1.3)
                } else {
                    spacing_eq.max(speed / rate * self.rng.random_range(0.6..1.4))
                };
                v.y = y;
                v.v = speed.min(v.drv.v0);
                placed.push(v);
                y -= spacing;
            }
        }
        // Ids grow with entry time, as in NGSIM: the farthest downstream entered first.
        placed.sort_by(|a, b| b.y.total_cmp(&a.y).then(a.lane.cmp(&b.lane)));
        for mut v in placed {
            v.id = self.next_id;
            self.next_id += 1;
            self.vehs.push(v);
        }
        self.next_arrival.fill(self.time);
    }

    fn record(&mut self, frame: u32, global_time: i64) {
        for l in &mut self.rec {
            l.clear();
        }
        let sigma = self.p.speed_error_mps;
        if sigma > 0.0 {
            // One frame of each vehicle's AR(1) speed error: stationary standard deviation
            // `sigma`, correlation time `speed_error_tau_s`.
            let rho = (-DT / self.p.speed_error_tau_s.max(DT)).exp();
            let kick = sigma * (1.0 - rho * rho).sqrt();
            for v in &mut self.vehs {
                let z: f64 = self.speed_error_rng.sample(StandardNormal);
                v.speed_error = rho * v.speed_error + kick * z;
            }
        }
        let lanes = self.lanes;
        for (i, v) in self.vehs.iter().enumerate() {
            if !(0.0..=self.section).contains(&v.y) {
                continue;
            }
            let x_ft = v.x / M_PER_FT;
            let lane = ((x_ft / 12.0).ceil() as i64).clamp(1, lanes as i64) as u8;
            self.rec[usize::from(lane) - 1].push((i, v.y, x_ft, lane));
        }
        for l in &mut self.rec {
            l.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        }
        // Rows are built from shared borrows first, then pushed to their vehicles.
        let mut built = std::mem::take(&mut self.built);
        built.clear();
        for (lane, l) in self.rec.iter().enumerate() {
            for (k, e) in l.iter().enumerate() {
                built.push((e.0, self.row_at(lane, k, frame, global_time)));
            }
        }
        for &(i, row) in &built {
            self.vehs[i].rows.push(row);
        }
        self.built = built;
    }

    fn row_at(&self, lane: usize, k: usize, frame: u32, global_time: i64) -> SynthRow {
        let l = &self.rec[lane];
        let (i, y, x_ft, lane_id) = l[k];
        let v = &self.vehs[i];
        let vel = v.v / M_PER_FT;
        // What the recording says the speed was: never below a standstill (and, without a
        // recording error, the exact speed as it is).
        let recorded_vel =
            if v.speed_error == 0.0 { vel } else { (v.v + v.speed_error).max(0.0) / M_PER_FT };
        let (preceding, space, time) = match l.get(k + 1) {
            Some(&(j, yj, _, _)) => {
                let s = (yj - y) / M_PER_FT;
                (self.vehs[j].id, s, if vel > 0.01 { (s / vel).min(9999.99) } else { 9999.99 })
            }
            None => (0, 0.0, 0.0),
        };
        let t = self.time;
        let y_error: f64 = v.y_error.iter().map(|&(amp, w, ph)| amp * (w * t + ph).sin()).sum();
        SynthRow {
            vehicle: v.id,
            frame,
            total_frames: 0,
            global_time,
            local_x: x_ft,
            local_y: (y + y_error) / M_PER_FT,
            v_length: v.length_ft,
            v_width: v.width_ft,
            v_class: v.class,
            v_vel: recorded_vel as f32,
            v_acc: (v.acc / M_PER_FT) as f32,
            lane_id,
            preceding,
            following: k.checked_sub(1).map_or(0, |b| self.vehs[l[b].0].id),
            space_headway: space as f32,
            time_headway: time as f32,
        }
    }

    fn finish_track(finished: &mut Vec<Vec<SynthRow>>, mut rows: Vec<SynthRow>) {
        if rows.is_empty() {
            return;
        }
        let total = rows.len() as u32;
        for r in &mut rows {
            r.total_frames = total;
        }
        finished.push(rows);
    }

    fn remove_exited(&mut self) {
        let mut i = 0;
        while i < self.vehs.len() {
            if self.vehs[i].y > self.y_max {
                let v = self.vehs.swap_remove(i);
                Self::finish_track(&mut self.finished, v.rows);
            } else {
                i += 1;
            }
        }
    }

    /// The bottleneck's speed factor at `self.time` (`TrafficParams::bottleneck_wave_amp`).
    fn wave_factor(&self) -> f64 {
        let amp = self.p.bottleneck_wave_amp;
        if amp == 0.0 {
            return 1.0;
        }
        let w = std::f64::consts::TAU / self.p.bottleneck_wave_period_s;
        let golden = 0.5 * (1.0 + 5f64.sqrt());
        let t = self.time;
        let s = (w * t + self.wave_phase[0]).sin() + (w / golden * t + self.wave_phase[1]).sin();
        1.0 + 0.5 * amp * s
    }

    fn step(&mut self, record: Option<(u32, i64)>) {
        self.wave = self.wave_factor();
        self.build_lists();
        self.accelerations();
        self.lane_changes();
        self.integrate();
        self.inflow();
        if let Some((frame, time)) = record {
            self.record(frame, time);
        }
        self.remove_exited();
        self.step += 1;
    }
}

/// Runs the simulation and returns its rows, sorted by vehicle then frame.
pub fn simulate(cfg: &SynthConfig) -> Result<Vec<SynthRow>> {
    cfg.validate()?;
    let p = cfg.resolved_params();
    let warmup = (p.warmup_s * f64::from(FPS)).round() as u64;
    let frames = cfg.frames();
    let origin = nominal_start_ms(cfg.location, cfg.window_start());
    let mut sim = Sim::new(cfg, p);
    sim.prefill();
    for _ in 0..warmup {
        sim.step(None);
    }
    for frame in 1..=frames {
        sim.step(Some((frame, origin + 100 * i64::from(frame))));
    }
    let mut tracks = std::mem::take(&mut sim.finished);
    for v in sim.vehs.drain(..) {
        Sim::finish_track(&mut tracks, v.rows);
    }
    // `finish_track` keeps only non-empty tracks.
    tracks.sort_unstable_by_key(|t| t[0].vehicle);
    let total = tracks.iter().map(Vec::len).sum();
    let mut rows = Vec::with_capacity(total);
    for t in tracks {
        rows.extend_from_slice(&t);
    }
    Ok(rows)
}
