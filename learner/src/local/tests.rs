//! Unit tests of the module.

use super::*;
use pmp_common::action::ActionConfig;
use pmp_common::labels::LabelConfig;
use pmp_common::ngsim::{self, ParseOptions};
use pmp_common::policy::Hold;
use pmp_common::predict::{ConstantVelocity, PredictionCache};

/// The real excerpt with every track cut into pieces of `len` frames, each its own
/// vehicle: episodes of `len − 30` steps that all start on the logged state, among the same
/// traffic (the pieces of one vehicle never share a frame, so none sees another).
fn chunked_excerpt(len: u32) -> Arc<Scenario> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
    let (groups, mut report) = ngsim::read_rows(&[path], &ParseOptions::default()).unwrap();
    assert_eq!(groups.len(), 1);
    let ((loc, origin), rows) = groups.into_iter().next().unwrap();
    let mut rows = rows.into_vec();
    let mut first = std::collections::HashMap::new();
    for r in &rows {
        let f = first.entry(r.vehicle).or_insert(r.frame);
        *f = (*f).min(r.frame);
    }
    for r in &mut rows {
        r.vehicle = r.vehicle * 1000 + (r.frame - first[&r.vehicle]) / len;
    }
    let ds = ngsim::Dataset::from_rows(loc, origin, rows, &mut report, false).unwrap();
    let preds = PredictionCache::build(&ds, &ConstantVelocity::default()).unwrap();
    Arc::new(Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default()).unwrap())
}

/// Straight constant-speed vehicles, `frames` long each, one per lane.
fn straight_scenario(frames: u32) -> Arc<Scenario> {
    let tracks: [(u32, f32, &dyn Fn(u32) -> f32); 3] = [
        (1, 5.49, &|k| k as f32),
        (2, 9.15, &|k| 20.0 + k as f32),
        (3, 1.83, &|k| k as f32 - 15.0),
    ];
    Arc::new(Scenario::straight(&tracks, frames).unwrap())
}

fn mean_se(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, (var / n).sqrt())
}

fn small_config() -> LocalConfig {
    LocalConfig {
        ddqn: DdqnConfig {
            hidden: [16, 16],
            batch_size: 32,
            min_replay: 200,
            updates_per_step: 0.05,
            n_step: 1,
            ..DdqnConfig::default()
        },
        encoder: EncoderConfig {
            conv1_channels: 2,
            conv2_channels: 2,
            embedding: 8,
            ..EncoderConfig::default()
        },
        actors: 2,
        envs_per_actor: 3,
        send_batch: 16,
        publish_every: 5,
        loss_window: 10,
        return_window: 2,
        max_seconds: Some(60.0),
        ..LocalConfig::default()
    }
}

#[test]
fn a_run_stops_at_its_budget_with_consistent_counts() {
    let sc = straight_scenario(120);
    let cfg = LocalConfig { max_env_steps: Some(3_000), ..small_config() };
    let mut calls = 0;
    let r = run(&cfg, sc, EncoderSource::Random { seed: 1 }, &mut |p| {
        calls += 1;
        assert!(p.updates <= 3_000 && p.epsilon.len() == 2);
    })
    .unwrap();
    let st = &r.stats;
    assert_eq!(st.stopped_by, "env_steps");
    assert!(st.env_steps >= 3_000, "{st:?}");
    assert!(st.transitions + st.cruise_dropped <= st.env_steps);
    assert!(st.cruise_dropped > 0, "straight cruising tracks: the rule decision is cruise");
    assert!(st.updates > 0 && r.ddqn.version() == st.updates);
    assert!(st.learning_started_at.is_some_and(|s| s < st.env_steps));
    // The ratio: at most updates_per_step per step after learning started (plus one).
    let after = st.env_steps - st.learning_started_at.unwrap_or(0);
    assert!(st.updates as f64 <= cfg.ddqn.updates_per_step * after as f64 + 1.0, "{st:?}");
    assert_eq!(st.replay_samples, st.updates * cfg.ddqn.batch_size as u64);
    assert!(st.episodes >= 6, "90-step episodes over 3000 steps: {st:?}");
    assert_eq!(st.epsilon.len(), 2);
    assert!(calls >= 1);
    assert!(!st.loss_windows.is_empty() && st.loss_windows.iter().all(|w| w.mean_loss.is_finite()));

    // An update budget stops the run too.
    let cfg = LocalConfig { max_updates: Some(20), ..small_config() };
    let r =
        run(&cfg, straight_scenario(120), EncoderSource::Random { seed: 1 }, &mut |_| {}).unwrap();
    assert_eq!((r.stats.stopped_by.as_str(), r.stats.updates), ("updates", 20));
}

#[test]
fn actor_errors_end_the_run_with_the_error_and_bad_configs_are_refused() {
    // Tracks of 30 frames are too short for an episode: every actor fails at once.
    let e = run(
        &LocalConfig { max_updates: Some(10), ..small_config() },
        straight_scenario(30),
        EncoderSource::Random { seed: 1 },
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no track long enough"), "{e}");
    let no_budget = LocalConfig { max_seconds: None, ..small_config() };
    let e = run(&no_budget, straight_scenario(120), EncoderSource::Random { seed: 1 }, &mut |_| {})
        .unwrap_err();
    assert!(e.to_string().contains("no budget"), "{e}");
    let e = run(
        &LocalConfig { max_updates: Some(1), ..small_config() },
        straight_scenario(120),
        EncoderSource::Checkpoint(PathBuf::from("/nonexistent/imitation")),
        &mut |_| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("not a checkpoint directory"), "{e}");
}

/// The learning test's configuration: 2 actors × 16 environments, a head of 64 × 64,
/// 10-step returns, γ = 0.95, the paper's state (the grid alone), `updates` updates of
/// batch 256 at 0.1 updates per step.
fn learning_config(env: EnvConfig, lr: f64, updates: u64) -> LocalConfig {
    let ddqn = DdqnConfig {
        gamma: 0.95,
        lr,
        hidden: [64, 64],
        n_step: 10,
        min_replay: 2_000,
        updates_per_step: 0.1,
        target_update_period: 250,
        epsilon: pmp_model::ddqn::EpsilonConfig { decay_steps: 20_000, ..Default::default() },
        seed: 7,
        ego_state: false,
        ..DdqnConfig::default()
    };
    LocalConfig {
        ddqn,
        env,
        actors: 2,
        envs_per_actor: 16,
        max_updates: Some(updates),
        // A guard against a stuck run, far above what the budget takes.
        max_seconds: Some(300.0),
        loss_window: 250,
        ..LocalConfig::default()
    }
}

/// Trains with `cfg` on `sc`, evaluates greedy, uniform random and cruise on every episode,
/// prints the numbers and returns (trained − random mean, its s.e., first and last window
/// loss).
fn train_and_compare(name: &str, sc: &Arc<Scenario>, cfg: &LocalConfig) -> (f64, f64, f64, f64) {
    let t0 = Instant::now();
    let report = run(cfg, Arc::clone(sc), EncoderSource::Random { seed: 11 }, &mut |p| {
        tracing::debug!(?p, "progress");
    })
    .unwrap();
    let st = &report.stats;
    assert_eq!(st.stopped_by, "updates", "{st:?}");
    let episodes = sc.episodes();
    let mut net = report.ddqn.inference_network().unwrap();
    let trained =
        episode_returns(sc, &cfg.env, &episodes, None, EvalPolicy::Greedy(&mut net, 1)).unwrap();
    let random =
        episode_returns(sc, &cfg.env, &episodes, None, EvalPolicy::Uniform { seed: 5 }).unwrap();
    let cruise =
        episode_returns(sc, &cfg.env, &episodes, None, EvalPolicy::Fixed(Action::CRUISE)).unwrap();
    let (mt, set) = mean_se(&trained);
    let (mr, ser) = mean_se(&random);
    let (mc, sec) = mean_se(&cruise);
    let diff: Vec<f64> = trained.iter().zip(&random).map(|(a, b)| a - b).collect();
    let (md, sed) = mean_se(&diff);
    let first = st.loss_windows.first().map_or(f64::NAN, |w| w.mean_loss);
    let last = st.loss_windows.last().map_or(f64::NAN, |w| w.mean_loss);
    eprintln!(
        "{name}: {} env steps, {} updates in {:.1} s ({:.0} updates/s, {:.0} steps/s, lag {:.1} mean / {} max); \
         returns over {} episodes: trained {mt:.1} ± {set:.1}, random {mr:.1} ± {ser:.1}, cruise {mc:.1} ± {sec:.1}; \
         trained − random {md:.1} ± {sed:.1} ({:.1} s.e.); loss first window {first:.3}, last {last:.3}; total {:.1} s",
        st.env_steps,
        st.updates,
        st.elapsed_s,
        st.updates_per_s,
        st.steps_per_s,
        st.policy_lag.mean,
        st.policy_lag.max,
        episodes.len(),
        md / sed,
        t0.elapsed().as_secs_f64()
    );
    (md, sed, first, last)
}

/// Learning, shown on real traffic: the DDQN's greedy policy must beat the uniformly
/// random policy on the same episodes by many standard errors, and the loss must fall.
///
/// Set-up: the real excerpt cut into 8 s pieces (1968 episodes of 50 steps, each starting
/// on the logged state), a random frozen encoder, 10 000 updates. The action set is the
/// default one with steps 10× (yaw) and 5× (speed) as large: with the default steps, one
/// action moves the ego by centimetres and its cost (imitation error, leaving the road)
/// shows only seconds later, through states that random convolutional features barely
/// tell apart, and a test-sized run learns too little to show reliably (see
/// `learning_with_the_default_actions`). With the larger steps an action's effect is
/// visible in the next grid and costly within a second. In 4 runs of this set-up the
/// margin was 21 to 55 standard errors (4 are asked for; with lr 3e-4, 5 to 47 in 7
/// runs), and the run takes about 25 s. 10-step returns (Ape-X uses
/// 3-step ones) carry the cost back to the action; `n_step = 1` (the paper) learns here
/// too, but more slowly.
#[test]
fn ddqn_learns_to_beat_a_random_policy_on_real_traffic() {
    let sc = chunked_excerpt(80);
    let mut env = EnvConfig::default();
    env.actions.steering = pmp_common::action::Steering::YawRate;
    env.actions.dphi.iter_mut().for_each(|v| *v *= 10.0);
    env.actions.dv.iter_mut().for_each(|v| *v *= 5.0);
    let (md, sed, first, last) =
        train_and_compare("DDQN learning test", &sc, &learning_config(env, 1e-4, 10_000));
    assert!(md > 4.0 * sed, "trained − random {md:.1} ± {sed:.1}");
    assert!(last < first, "loss {first} → {last}");
}

/// The same with the default action set: 20 000 updates, about 20–50 s, and a margin over
/// random that varies between runs (3.5 and 8.9 standard errors in two runs: +7 and +18
/// per 50-step episode, where always cruising gets +49 more than random).
#[test]
#[ignore = "long and less certain; run by hand"]
fn learning_with_the_default_actions() {
    let sc = chunked_excerpt(80);
    let (md, sed, first, last) = train_and_compare(
        "default actions",
        &sc,
        &learning_config(EnvConfig::default(), 1e-4, 20_000),
    );
    assert!(md > 2.0 * sed && last < first, "{md} ± {sed}, loss {first} → {last}");
}

/// The default action set with the ego state beside the embedding
/// ([`DdqnConfig::ego_state`]). By hand, with `learning_with_the_default_actions` as its
/// baseline: `cargo test -p pmp-learner --lib local::tests::learning_with -- --ignored
/// --nocapture`.
#[test]
#[ignore = "long and less certain; run by hand"]
fn learning_with_the_ego_state() {
    let sc = chunked_excerpt(80);
    let mut cfg = learning_config(EnvConfig::default(), 1e-4, 20_000);
    cfg.ddqn.ego_state = true;
    let (md, sed, first, last) = train_and_compare("ego state", &sc, &cfg);
    assert!(md > 2.0 * sed && last < first, "{md} ± {sed}, loss {first} → {last}");
}

/// Mean per-step reward terms (r_dis, r_imit, r_off_road) and off-road, near-collision and
/// jerk shares of a policy on `episodes`.
fn terms(
    sc: &Arc<Scenario>,
    env_cfg: &EnvConfig,
    episodes: &[u32],
    mut act: impl FnMut(&Env, &ContextGrid) -> Action,
) -> [f64; 6] {
    let mut sum = [0f64; 6];
    let mut n = 0f64;
    for &ep in episodes {
        let mut env = Env::new(Arc::clone(sc), env_cfg.clone());
        let mut obs = ContextGrid::new();
        env.reset(ep, &mut obs).unwrap();
        loop {
            let a = act(&env, &obs);
            let st = env.step(a, &mut obs).unwrap();
            let r = &st.reward;
            for (k, v) in [
                r.r_dis,
                r.r_imit,
                r.r_off_road,
                f64::from(u8::from(st.outcome.off_road)),
                f64::from(u8::from(st.outcome.near_collision)),
                f64::from(u8::from(st.outcome.jerk)),
            ]
            .into_iter()
            .enumerate()
            {
                sum[k] += v;
            }
            n += 1.0;
            if st.done {
                break;
            }
        }
    }
    sum.map(|v| v / n)
}

/// What a training run scored on held-out pieces of the real excerpt.
struct HeldOut {
    /// Held-out returns of the greedy, always-cruise and uniformly random policies.
    trained: Vec<f64>,
    cruise: Vec<f64>,
    random: Vec<f64>,
    /// [`terms`] of the greedy policy and of always-cruise.
    trained_terms: [f64; 6],
    cruise_terms: [f64; 6],
    /// Returns of the three policies on the held-out vehicles' whole tracks.
    whole: [Vec<f64>; 3],
}

impl HeldOut {
    /// Mean and s.e. of the paired difference trained − `other`.
    fn paired(&self, other: &[f64]) -> (f64, f64) {
        let d: Vec<f64> = self.trained.iter().zip(other).map(|(a, b)| a - b).collect();
        mean_se(&d)
    }

    fn line(&self, name: &str) -> String {
        let ((mc, sec), (mr, ser)) = (self.paired(&self.cruise), self.paired(&self.random));
        format!(
            "{name}: held-out return trained {:.1}, cruise {:.1}, random {:.1}; \
             trained − cruise {mc:.1} ± {sec:.1} ({:.1} s.e.), trained − random {mr:.1} ± {ser:.1} \
             ({:.1} s.e.); per step (r_dis, r_imit, r_off_road, off road, near collision, jerk): \
             trained {:.3?}, cruise {:.3?}; whole held-out tracks ({}): trained {:.1}, cruise {:.1}, \
             random {:.1}, trained − cruise {:.1} ± {:.1}",
            mean_se(&self.trained).0,
            mean_se(&self.cruise).0,
            mean_se(&self.random).0,
            mc / sec,
            mr / ser,
            self.trained_terms,
            self.cruise_terms,
            self.whole[0].len(),
            mean_se(&self.whole[0]).0,
            mean_se(&self.whole[1]).0,
            mean_se(&self.whole[2]).0,
            self.whole_vs_cruise().0,
            self.whole_vs_cruise().1,
        )
    }

    /// Mean and s.e. of trained − cruise on the whole held-out tracks.
    fn whole_vs_cruise(&self) -> (f64, f64) {
        let d: Vec<f64> = self.whole[0].iter().zip(&self.whole[1]).map(|(a, b)| a - b).collect();
        mean_se(&d)
    }
}

/// The held-out set-up: the real excerpt cut into 15 s pieces, every piece of one vehicle
/// in four held out (311 pieces; 807 for training), a random frozen encoder; `ddqn` as
/// given (its replay and exploration shortened for the budget), `updates` updates.
fn held_out_run(ddqn: DdqnConfig, updates: u64, piece: u32) -> HeldOut {
    let held_out =
        |sc: &Scenario, t: u32| (sc.ds.tracks[t as usize].vehicle / 1000).is_multiple_of(4);
    let sc = chunked_excerpt(150);
    let test: Vec<u32> = sc.episodes().into_iter().filter(|&t| held_out(&sc, t)).collect();
    assert_eq!(test.len(), 311);
    // Training pieces of `piece` frames of the other vehicles.
    let train_sc = if piece == 150 { Arc::clone(&sc) } else { chunked_excerpt(piece) };
    let train: Vec<u32> =
        train_sc.episodes().into_iter().filter(|&t| !held_out(&train_sc, t)).collect();
    let cfg = LocalConfig {
        ddqn,
        episodes: Some(train),
        max_updates: Some(updates),
        max_seconds: Some(1200.0),
        ..LocalConfig::default()
    };
    let report = run(&cfg, train_sc, EncoderSource::Random { seed: 11 }, &mut |_| {}).unwrap();
    assert_eq!(report.stats.stopped_by, "updates", "{:?}", report.stats);
    let mut net = report.ddqn.inference_network().unwrap();
    let (mut e, mut g) = (Vec::new(), Vec::new());
    let period = cfg.ddqn.decision_period;
    let mut hold = Hold::new(period);
    let trained_terms = terms(&sc, &cfg.env, &test, |env, o| {
        hold.act(env, || {
            net.embed_and_act(std::iter::once(o), &mut e, &mut g);
            Action::from_index(g[0] as usize).unwrap_or(Action::CRUISE)
        })
    });
    // The same held-out vehicles, each one whole track.
    let whole_sc = chunked_excerpt(u32::MAX / 2);
    let whole_test: Vec<u32> = whole_sc
        .episodes()
        .into_iter()
        .filter(|&t| (whole_sc.ds.tracks[t as usize].vehicle / 1000).is_multiple_of(4))
        .collect();
    let play_whole = |p| episode_returns(&whole_sc, &cfg.env, &whole_test, None, p).unwrap();
    let whole = [
        play_whole(EvalPolicy::Greedy(&mut net, period)),
        play_whole(EvalPolicy::Fixed(Action::CRUISE)),
        play_whole(EvalPolicy::Uniform { seed: 5 }),
    ];
    let play = |p| episode_returns(&sc, &cfg.env, &test, None, p).unwrap();
    HeldOut {
        whole,
        trained: play(EvalPolicy::Greedy(&mut net, period)),
        cruise: play(EvalPolicy::Fixed(Action::CRUISE)),
        random: play(EvalPolicy::Uniform { seed: 5 }),
        trained_terms,
        cruise_terms: terms(&sc, &cfg.env, &test, |_, _| Action::CRUISE),
    }
}

/// The held-out set-up's DDQN: the defaults, with the replay's warm-up and the
/// exploration schedule shortened to a test's budget.
fn held_out_ddqn(seed: u64) -> DdqnConfig {
    DdqnConfig {
        min_replay: 2_000,
        epsilon: pmp_model::ddqn::EpsilonConfig { decay_steps: 15_000, ..Default::default() },
        seed,
        ..DdqnConfig::default()
    }
}

/// Learning on the default set-up (lateral-speed steering, the ego state, 10-step returns,
/// γ = 0.99, the default head and learning rate, a random frozen encoder), judged on
/// vehicles it never drove ([`held_out_run`]). After 30,000 updates the greedy policy must
/// beat the uniformly random policy on the held-out pieces by 4 standard errors of the
/// paired difference of returns and stay on the road on 99 % of their steps. It does not
/// yet beat always-cruise reliably (README, "Learning"): that comparison is printed, not
/// asserted.
#[test]
fn the_default_ddqn_drives_held_out_vehicles_better_than_random() {
    let t0 = Instant::now();
    let h = held_out_run(held_out_ddqn(3), 30_000, 150);
    eprintln!("{} ({:.1} s)", h.line("default set-up, 30,000 updates"), t0.elapsed().as_secs_f64());
    let (mr, ser) = h.paired(&h.random);
    assert!(mr > 4.0 * ser, "trained − random {mr:.1} ± {ser:.1}");
    let off = h.trained_terms[3];
    assert!(off <= 0.01, "off road on {:.1} % of held-out steps", 100.0 * off);
}

/// The held-out set-up over seeds and settings, for choosing them: each setting of
/// `PMP_SWEEP_*` (comma-separated lists; defaults in brackets) is trained once per seed
/// and one line per run is printed. `PMP_SWEEP_SEEDS` [1,2,3], `PMP_SWEEP_UPDATES`
/// [30000], `PMP_SWEEP_GAMMA` [0.99], `PMP_SWEEP_LR` [1e-4], `PMP_SWEEP_TARGET`
/// (target update period) [500], `PMP_SWEEP_NSTEP` [10], `PMP_SWEEP_PERIOD` (decision
/// period, steps) [1], `PMP_SWEEP_PIECE` (frames per training piece; 100000 trains on
/// whole tracks) [150]. E.g.
/// `PMP_SWEEP_GAMMA=0.95,0.99 cargo test -p pmp-learner --lib local::tests::learning_sweep
/// -- --ignored --nocapture`.
#[test]
#[ignore = "a sweep of many training runs; run by hand"]
fn learning_sweep() {
    fn list(name: &str, default: &str) -> Vec<f64> {
        std::env::var(name)
            .unwrap_or_else(|_| default.into())
            .split(',')
            .map(|v| v.trim().parse().unwrap_or_else(|_| panic!("{name}: not a number: {v}")))
            .collect()
    }
    let updates = list("PMP_SWEEP_UPDATES", "30000")[0] as u64;
    let piece = list("PMP_SWEEP_PIECE", "150")[0] as u32;
    for gamma in list("PMP_SWEEP_GAMMA", "0.99") {
        for lr in list("PMP_SWEEP_LR", "1e-4") {
            for target in list("PMP_SWEEP_TARGET", "500") {
                for n in list("PMP_SWEEP_NSTEP", "10") {
                    for period in list("PMP_SWEEP_PERIOD", "1") {
                        for seed in list("PMP_SWEEP_SEEDS", "1,2,3") {
                            let ddqn = DdqnConfig {
                                gamma,
                                lr,
                                target_update_period: target as u64,
                                n_step: n as usize,
                                decision_period: period as u32,
                                ..held_out_ddqn(seed as u64)
                            };
                            let t0 = Instant::now();
                            let h = held_out_run(ddqn, updates, piece);
                            let name = format!(
                                "gamma {gamma} lr {lr} target {target} n {n} period {period} seed {seed}, {updates} updates, pieces of {piece} frames"
                            );
                            eprintln!("{} ({:.0} s)", h.line(&name), t0.elapsed().as_secs_f64());
                        }
                    }
                }
            }
        }
    }
}

/// Throughput of the default trainer on the whole excerpt (2 actors × 16 environments,
/// learner at 0.25 updates per step), and of the actors alone (a learner asking for few
/// updates). `cargo test -p pmp-learner --release --lib local::tests::throughput -- --ignored --nocapture`
#[test]
#[ignore = "timing, run by hand"]
fn throughput_of_the_default_trainer() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
    let (ds, _) = ngsim::load_one(&[path], &ParseOptions::default()).unwrap();
    let preds = PredictionCache::build(&ds, &ConstantVelocity::default()).unwrap();
    let sc = Arc::new(
        Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default()).unwrap(),
    );
    for (name, ups) in [("default trainer", 0.25), ("actors alone", 0.005)] {
        let mut cfg = LocalConfig { max_env_steps: Some(150_000), ..LocalConfig::default() };
        cfg.ddqn.updates_per_step = ups;
        let r = run(&cfg, Arc::clone(&sc), EncoderSource::Random { seed: 1 }, &mut |_| {}).unwrap();
        let st = &r.stats;
        eprintln!(
            "{name}: {} env steps in {:.1} s = {:.0} steps/s; {} updates, {:.0} updates/s; lag {:.1} mean / {} max",
            st.env_steps,
            st.elapsed_s,
            st.steps_per_s,
            st.updates,
            st.updates_per_s,
            st.policy_lag.mean,
            st.policy_lag.max
        );
    }
}
