//! What an actor must share with the learner, and its gRPC message
//! (`pmp.v1.ActorSettings`, sent in `RegisterResponse.settings`).

use serde::{Deserialize, Serialize};

use pmp_common::action::{ActionConfig, Steering};
use pmp_common::env::EnvConfig;
use pmp_common::grid::{GridGeometry, GridMode};
use pmp_common::reward::RewardConfig;
use pmp_proto::v1 as pb;

use crate::ddqn::{DdqnConfig, Demonstrator, EpsilonConfig};
use crate::encoder::EncoderConfig;
use crate::{Error, Result};

fn one_step() -> u32 {
    1
}

/// What an actor must share with the learner, sent at registration as the message
/// `RegisterResponse.settings` ([`ActorSettings::to_proto`], [`ActorSettings::from_proto`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActorSettings {
    /// Encoder architecture.
    pub encoder: EncoderConfig,
    /// Q head widths.
    pub hidden: [i64; 2],
    /// Whether the Q head takes the ego state beside the embedding.
    #[serde(default)]
    pub ego_state: bool,
    /// Environment settings.
    pub env: EnvConfig,
    /// n of the n-step return (in decisions).
    pub n_step: usize,
    /// Environment steps a decision holds for.
    #[serde(default = "one_step")]
    pub decision_period: u32,
    /// Steps of a training episode at most, a piece of its track (`None`: whole tracks).
    #[serde(default)]
    pub episode_steps: Option<u32>,
    /// Discount.
    pub gamma: f64,
    /// Exploration schedule.
    pub epsilon: EpsilonConfig,
    /// Actors expected (for the ε spread).
    pub expected_actors: usize,
    /// Keep 1 in this many cruise transitions.
    pub cruise_keep_every: u32,
    /// Transitions per insert batch.
    pub send_batch: usize,
    /// Seconds a lease lasts without renewal (actors renew every third of it).
    pub lease_timeout_s: f64,
    /// End training episodes as priced terminals off the road
    /// ([`crate::ddqn::DdqnConfig::off_road_terminal`]).
    #[serde(default)]
    pub off_road_terminal: bool,
    /// Training-only reward of a jerk decision ([`crate::ddqn::DdqnConfig::jerk_price`]).
    #[serde(default)]
    pub jerk_price: f64,
    /// Drive on after the off-road price ([`crate::ddqn::DdqnConfig::off_road_recover`]).
    #[serde(default)]
    pub off_road_recover: bool,
    /// Guard every decision against leaving the road ([`crate::ddqn::DdqnConfig::road_guard`]).
    #[serde(default)]
    pub road_guard: bool,
}

/// The exploration seed of actor `actor` of a run seeded `run_seed` (one derivation for every
/// path; each actor's draws differ).
pub fn actor_seed(run_seed: u64, actor: usize) -> u64 {
    run_seed ^ 0x9E37_79B9u64.wrapping_mul(actor as u64 + 1)
}

impl ActorSettings {
    /// The settings of a run of `ddqn` with `actors` actors: what the learner service sends
    /// at registration, and what the in-process trainer gives its actor threads (with a
    /// `lease_timeout_s` of 0: it leases nothing).
    pub fn of_run(
        ddqn: &DdqnConfig,
        encoder: EncoderConfig,
        env: EnvConfig,
        actors: usize,
        cruise_keep_every: u32,
        send_batch: usize,
        lease_timeout_s: f64,
    ) -> ActorSettings {
        ActorSettings {
            encoder,
            hidden: ddqn.hidden,
            ego_state: ddqn.ego_state,
            env,
            n_step: ddqn.n_step,
            decision_period: ddqn.decision_period,
            episode_steps: ddqn.episode_steps,
            gamma: ddqn.gamma,
            epsilon: ddqn.epsilon.clone(),
            expected_actors: actors,
            cruise_keep_every,
            send_batch,
            lease_timeout_s,
            off_road_terminal: ddqn.off_road_terminal,
            jerk_price: ddqn.jerk_price,
            off_road_recover: ddqn.off_road_recover,
            road_guard: ddqn.road_guard,
        }
    }

    /// The actor step of actor `actor` of a run seeded `run_seed`, exploring on
    /// [`actor_seed`]`(run_seed, actor)`: what the actor service (its `--seed`, the index its
    /// learner gave it) and the in-process trainer's actor threads (the run's seed, their
    /// index) both drive, so the two paths draw the same decisions for the same seed.
    pub fn actor_rollout(&self, actor: usize, run_seed: u64) -> super::RolloutConfig {
        self.rollout(actor, actor_seed(run_seed, actor))
    }

    /// The rollout settings of actor `actor` under these settings, exploring on `seed`.
    pub fn rollout(&self, actor: usize, seed: u64) -> super::RolloutConfig {
        super::RolloutConfig {
            n_step: self.n_step,
            gamma: self.gamma,
            cruise_keep_every: self.cruise_keep_every,
            epsilon: self.epsilon.clone(),
            actor,
            actors: self.expected_actors,
            seed,
            decision_period: self.decision_period,
            episode_steps: self.episode_steps,
            off_road_terminal: self.off_road_terminal,
            off_road_recover: self.off_road_recover,
            jerk_price: self.jerk_price,
            road_guard: self.road_guard,
        }
    }
}

/// Where the settings sit in a registration answer, for error messages.
const FIELD: &str = "RegisterResponse.settings";

fn invalid(field: &str, message: impl Into<String>) -> Error {
    Error::invalid(format!("{FIELD}.{field}"), message)
}

fn array<const N: usize>(field: &str, v: &[f64]) -> Result<[f64; N]> {
    v.try_into().map_err(|_| invalid(field, format!("must hold {N} values, got {}", v.len())))
}

fn at_least_one(field: &str, v: u32) -> Result<u32> {
    if v == 0 { Err(invalid(field, "must be at least 1, got 0")) } else { Ok(v) }
}

fn required<'a, T>(field: &str, v: &'a Option<T>) -> Result<&'a T> {
    v.as_ref().ok_or_else(|| invalid(field, "is missing"))
}

impl ActorSettings {
    /// The gRPC message of these settings.
    pub fn to_proto(&self) -> pb::ActorSettings {
        let e = &self.encoder;
        let env = &self.env;
        let a = &env.actions;
        let r = &env.reward;
        let eps = &self.epsilon;
        pb::ActorSettings {
            encoder: Some(pb::EncoderShape {
                conv1_channels: e.conv1_channels,
                conv1_time_kernel: e.conv1_time.0,
                conv1_time_stride: e.conv1_time.1,
                conv2_channels: e.conv2_channels,
                conv2_time_kernel: e.conv2_time.0,
                conv2_time_stride: e.conv2_time.1,
                embedding: e.embedding,
            }),
            hidden: self.hidden.to_vec(),
            ego_state: self.ego_state,
            env: Some(pb::EnvSettings {
                actions: Some(pb::ActionSettings {
                    dv: a.dv.to_vec(),
                    dphi: a.dphi.to_vec(),
                    lateral_speed: a.lateral_speed.to_vec(),
                    max_yaw_rate: a.max_yaw_rate,
                    max_yaw: a.max_yaw,
                    steering: match a.steering {
                        Steering::YawRate => pb::Steering::YawRate,
                        Steering::LateralSpeed => pb::Steering::LateralSpeed,
                    }
                    .into(),
                }),
                reward: Some(pb::RewardSettings {
                    vehicle_length_ft: r.vehicle_length_ft,
                    d1_ft: r.d1_ft,
                    d2_ft: r.d2_ft,
                    c1: r.c1,
                    c2: r.c2,
                    k1: r.k1,
                    k2: r.k2,
                    imit_x_weight: r.imit_x_weight,
                    imit_y_weight: r.imit_y_weight,
                    imit_scale: r.imit_scale,
                    sensor_range_long_ft: r.sensor_range_long_ft,
                    sensor_range_lat_ft: r.sensor_range_lat_ft,
                }),
                grid: Some(pb::GridSettings {
                    row_length_m: env.grid.row_length_m,
                    lane_width_m: env.grid.lane_width_m,
                    road_edges: env.grid.road_edges,
                }),
                mode: match env.mode {
                    GridMode::P => pb::GridMode::P,
                    GridMode::PP => pb::GridMode::Pp,
                    GridMode::PMP => pb::GridMode::Pmp,
                }
                .into(),
                road_lanes: env.road_lanes,
                max_speed: env.max_speed,
                min_displacement: env.min_displacement,
            }),
            n_step: u32::try_from(self.n_step).unwrap_or(u32::MAX),
            decision_period: self.decision_period,
            episode_steps: self.episode_steps,
            gamma: self.gamma,
            epsilon: Some(pb::EpsilonSchedule {
                start: eps.start,
                end: eps.end,
                decay_steps: eps.decay_steps,
                apex_spread: eps.apex_spread,
                apex_base: eps.apex_base,
                apex_alpha: eps.apex_alpha,
                demonstrations: eps.demonstrations,
                demonstrator: eps.demonstrator.name().into(),
            }),
            expected_actors: u32::try_from(self.expected_actors).unwrap_or(u32::MAX),
            cruise_keep_every: self.cruise_keep_every,
            send_batch: u32::try_from(self.send_batch).unwrap_or(u32::MAX),
            lease_timeout_s: self.lease_timeout_s,
            off_road_terminal: self.off_road_terminal,
            jerk_price: self.jerk_price,
            off_road_recover: self.off_road_recover,
            road_guard: self.road_guard,
        }
    }

    /// The settings of a registration answer; an error names the field
    /// (`RegisterResponse.settings.env.actions.dv`) and what is wrong with it.
    pub fn from_proto(p: &pb::ActorSettings) -> Result<ActorSettings> {
        let e = required("encoder", &p.encoder)?;
        let encoder = EncoderConfig {
            conv1_channels: e.conv1_channels,
            conv1_time: (e.conv1_time_kernel, e.conv1_time_stride),
            conv2_channels: e.conv2_channels,
            conv2_time: (e.conv2_time_kernel, e.conv2_time_stride),
            embedding: e.embedding,
        };
        for (field, v) in [
            ("encoder.conv1_channels", encoder.conv1_channels),
            ("encoder.conv1_time_kernel", encoder.conv1_time.0),
            ("encoder.conv1_time_stride", encoder.conv1_time.1),
            ("encoder.conv2_channels", encoder.conv2_channels),
            ("encoder.conv2_time_kernel", encoder.conv2_time.0),
            ("encoder.conv2_time_stride", encoder.conv2_time.1),
            ("encoder.embedding", encoder.embedding),
        ] {
            if !(1..=1 << 16).contains(&v) {
                return Err(invalid(field, format!("must lie in 1..=65536, got {v}")));
            }
        }
        let hidden: [i64; 2] = p.hidden.as_slice().try_into().map_err(|_| {
            invalid("hidden", format!("must hold 2 widths, got {}", p.hidden.len()))
        })?;
        if let Some(w) = hidden.iter().find(|w| !(1..=1 << 16).contains(*w)) {
            return Err(invalid("hidden", format!("widths must lie in 1..=65536, got {w}")));
        }
        let env = required("env", &p.env)?;
        let a = required("env.actions", &env.actions)?;
        let steering = match pb::Steering::try_from(a.steering) {
            Ok(pb::Steering::YawRate) => Steering::YawRate,
            Ok(pb::Steering::LateralSpeed) => Steering::LateralSpeed,
            _ => {
                return Err(invalid(
                    "env.actions.steering",
                    format!("unknown value {}", a.steering),
                ));
            }
        };
        let actions = ActionConfig {
            dv: array("env.actions.dv", &a.dv)?,
            dphi: array("env.actions.dphi", &a.dphi)?,
            lateral_speed: array("env.actions.lateral_speed", &a.lateral_speed)?,
            max_yaw_rate: a.max_yaw_rate,
            max_yaw: a.max_yaw,
            steering,
        };
        let r = required("env.reward", &env.reward)?;
        let reward = RewardConfig {
            vehicle_length_ft: r.vehicle_length_ft,
            d1_ft: r.d1_ft,
            d2_ft: r.d2_ft,
            c1: r.c1,
            c2: r.c2,
            k1: r.k1,
            k2: r.k2,
            imit_x_weight: r.imit_x_weight,
            imit_y_weight: r.imit_y_weight,
            imit_scale: r.imit_scale,
            sensor_range_long_ft: r.sensor_range_long_ft,
            sensor_range_lat_ft: r.sensor_range_lat_ft,
        };
        let g = required("env.grid", &env.grid)?;
        let grid = GridGeometry {
            row_length_m: g.row_length_m,
            lane_width_m: g.lane_width_m,
            road_edges: g.road_edges,
        };
        grid.validate().map_err(|e| invalid("env.grid", e.to_string()))?;
        let mode = match pb::GridMode::try_from(env.mode) {
            Ok(pb::GridMode::P) => GridMode::P,
            Ok(pb::GridMode::Pp) => GridMode::PP,
            Ok(pb::GridMode::Pmp) => GridMode::PMP,
            _ => return Err(invalid("env.mode", format!("unknown value {}", env.mode))),
        };
        let env = EnvConfig {
            actions,
            reward,
            grid,
            mode,
            road_lanes: env.road_lanes,
            max_speed: env.max_speed,
            min_displacement: env.min_displacement,
        };
        if !(0.0..=1.0).contains(&p.gamma) {
            return Err(invalid("gamma", format!("must lie in [0, 1], got {}", p.gamma)));
        }
        if !(p.lease_timeout_s.is_finite() && p.lease_timeout_s > 0.0) {
            return Err(invalid(
                "lease_timeout_s",
                format!("must be a positive number of seconds, got {}", p.lease_timeout_s),
            ));
        }
        if !(p.jerk_price.is_finite() && p.jerk_price <= 0.0) {
            return Err(invalid(
                "jerk_price",
                format!("must be finite and at most 0, got {}", p.jerk_price),
            ));
        }
        let eps = required("epsilon", &p.epsilon)?;
        let epsilon = EpsilonConfig {
            start: eps.start,
            end: eps.end,
            decay_steps: eps.decay_steps,
            apex_spread: eps.apex_spread,
            apex_base: eps.apex_base,
            apex_alpha: eps.apex_alpha,
            demonstrations: eps.demonstrations,
            demonstrator: match eps.demonstrator.as_str() {
                "" => Demonstrator::Human,
                name => Demonstrator::from_name(name).ok_or_else(|| {
                    invalid(
                        "epsilon.demonstrator",
                        format!("unknown demonstrator `{name}` (expected human or follower)"),
                    )
                })?,
            },
        };
        for (field, v) in [
            ("epsilon.start", epsilon.start),
            ("epsilon.end", epsilon.end),
            ("epsilon.apex_base", epsilon.apex_base),
            ("epsilon.demonstrations", epsilon.demonstrations),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(field, format!("must lie in [0, 1], got {v}")));
            }
        }
        Ok(ActorSettings {
            encoder,
            hidden,
            ego_state: p.ego_state,
            env,
            n_step: at_least_one("n_step", p.n_step)? as usize,
            decision_period: at_least_one("decision_period", p.decision_period)?,
            episode_steps: match p.episode_steps {
                Some(n) => Some(at_least_one("episode_steps", n)?),
                None => None,
            },
            gamma: p.gamma,
            epsilon,
            expected_actors: at_least_one("expected_actors", p.expected_actors)? as usize,
            cruise_keep_every: at_least_one("cruise_keep_every", p.cruise_keep_every)?,
            send_batch: at_least_one("send_batch", p.send_batch)? as usize,
            lease_timeout_s: p.lease_timeout_s,
            off_road_terminal: p.off_road_terminal,
            jerk_price: p.jerk_price,
            off_road_recover: p.off_road_recover,
            road_guard: p.road_guard,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> ActorSettings {
        let mut env = EnvConfig::default();
        env.road_lanes = Some(6);
        env.mode = GridMode::PP;
        env.actions.steering = Steering::YawRate;
        ActorSettings {
            encoder: EncoderConfig::default(),
            hidden: [128, 64],
            ego_state: true,
            env,
            n_step: 3,
            decision_period: 5,
            episode_steps: Some(120),
            gamma: 0.99,
            epsilon: EpsilonConfig::default(),
            expected_actors: 2,
            cruise_keep_every: 2,
            send_batch: 256,
            lease_timeout_s: 30.0,
            off_road_terminal: true,
            jerk_price: -2.0,
            off_road_recover: true,
            road_guard: true,
        }
    }

    #[test]
    fn settings_survive_their_message() {
        let s = settings();
        assert_eq!(ActorSettings::from_proto(&s.to_proto()).unwrap(), s);
        let mut whole = settings();
        whole.episode_steps = None;
        whole.env.road_lanes = None;
        assert_eq!(ActorSettings::from_proto(&whole.to_proto()).unwrap(), whole);
        let mut follower = settings();
        follower.epsilon.demonstrator = Demonstrator::Follower;
        assert_eq!(ActorSettings::from_proto(&follower.to_proto()).unwrap(), follower);
        // A learner that predates the field sends none: the logged human decisions.
        let mut old = settings().to_proto();
        old.epsilon.as_mut().unwrap().demonstrator.clear();
        assert_eq!(ActorSettings::from_proto(&old).unwrap(), settings());
    }

    #[test]
    fn a_bad_message_names_its_field() {
        let cases: Vec<(&str, Box<dyn Fn(&mut pb::ActorSettings)>)> = vec![
            ("RegisterResponse.settings.encoder", Box::new(|p| p.encoder = None)),
            (
                "RegisterResponse.settings.env.actions.dv",
                Box::new(|p| {
                    p.env.as_mut().unwrap().actions.as_mut().unwrap().dv.pop();
                }),
            ),
            ("RegisterResponse.settings.env.mode", Box::new(|p| p.env.as_mut().unwrap().mode = 9)),
            ("RegisterResponse.settings.n_step", Box::new(|p| p.n_step = 0)),
            ("RegisterResponse.settings.hidden", Box::new(|p| p.hidden = vec![128])),
            ("RegisterResponse.settings.gamma", Box::new(|p| p.gamma = f64::NAN)),
            (
                "RegisterResponse.settings.epsilon.demonstrator",
                Box::new(|p| p.epsilon.as_mut().unwrap().demonstrator = "robot".into()),
            ),
            (
                "RegisterResponse.settings.encoder.embedding",
                Box::new(|p| {
                    p.encoder.as_mut().unwrap().embedding = 0;
                }),
            ),
        ];
        for (field, spoil) in cases {
            let mut p = settings().to_proto();
            spoil(&mut p);
            let e = ActorSettings::from_proto(&p).unwrap_err().to_string();
            assert!(e.starts_with(field), "{field}: {e}");
        }
    }

    /// The actor service and the in-process trainer drive one actor step. For the same run
    /// seed, actor index and episode, an actor with the settings of its registration answer
    /// (through the proto message) makes exactly the transitions of the in-process trainer's
    /// actor thread with the run's settings, and their wire form (what the actor inserts, what
    /// the learner samples) carries them unchanged into the learner's batch.
    #[test]
    fn the_service_and_the_in_process_trainer_make_the_same_transitions() {
        use super::super::test_support::{drive_on, network, scenario};
        use crate::ddqn::{Batch, DdqnConfig};

        let ddqn = DdqnConfig { hidden: [16, 16], seed: 7, ..DdqnConfig::default() };
        let enc = EncoderConfig { embedding: 8, ..EncoderConfig::default() };
        let env = EnvConfig::default();
        // In process: no leases. The service: leases of 30 s, sent at registration.
        let local = ActorSettings::of_run(&ddqn, enc.clone(), env.clone(), 2, 2, 64, 0.0);
        let sent = ActorSettings::of_run(&ddqn, enc, env.clone(), 2, 2, 64, 30.0);
        let received = ActorSettings::from_proto(&sent.to_proto()).unwrap();
        let sc = scenario(150);
        let mut net = network();
        let mut per_actor = Vec::new();
        for actor in 0..2 {
            let in_process = local.actor_rollout(actor, ddqn.seed);
            let service = received.actor_rollout(actor, ddqn.seed);
            assert_eq!(in_process, service);
            let (a, end_a, _) = drive_on(&mut net, &sc, in_process, env.clone(), 1);
            let (b, end_b, _) = drive_on(&mut net, &sc, service, received.env.clone(), 1);
            assert!(a.len() > 10, "{} transitions", a.len());
            assert_eq!(a, b, "actor {actor}");
            assert_eq!(end_a, end_b);
            let dim = a[0].embedding.len();
            let wire: Vec<_> = b.iter().map(crate::wire::item_to_transition).collect();
            let mut sampled = Batch::new(dim);
            crate::wire::push_transitions(&mut sampled, &wire).unwrap();
            let mut direct = Batch::new(dim);
            for it in &a {
                direct.push(it).unwrap();
            }
            assert_eq!(sampled.embeddings, direct.embeddings);
            assert_eq!(sampled.actions, direct.actions);
            assert_eq!(sampled.rewards, direct.rewards);
            assert_eq!(sampled.next_embeddings, direct.next_embeddings);
            assert_eq!(sampled.dones, direct.dones);
            per_actor.push(a);
        }
        // Each actor explores on its own draws.
        assert_ne!(per_actor[0], per_actor[1]);
    }
}
