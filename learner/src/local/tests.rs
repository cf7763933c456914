//! Unit tests of the module.

use super::*;
use pmp_common::action::Action;
use pmp_common::action::ActionConfig;
use pmp_common::env::Env;
use pmp_common::grid::ContextGrid;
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
        // Its greedy policy is compared with random ones unguarded, as the paper's.
        road_guard: false,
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
    /// Learning curve: (updates, mean held-out piece return, mean whole-track return) of the
    /// greedy policy at each snapshot.
    curve: Vec<(u64, f64, f64)>,
    /// Returns of the logged human decisions on the whole tracks.
    human_whole: Vec<f64>,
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
             random {:.1}, human decisions {:.1}, trained − cruise {:.1} ± {:.1}, trained − human \
             {:.1} ± {:.1}",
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
            mean_se(&self.human_whole).0,
            self.whole_vs_cruise().0,
            self.whole_vs_cruise().1,
            self.whole_vs_human().0,
            self.whole_vs_human().1,
        )
    }

    /// Mean and s.e. of trained − human decisions on the whole held-out tracks.
    fn whole_vs_human(&self) -> (f64, f64) {
        let d: Vec<f64> = self.whole[0].iter().zip(&self.human_whole).map(|(a, b)| a - b).collect();
        mean_se(&d)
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
fn held_out_run(ddqn: DdqnConfig, updates: u64, piece: u32, curve_every: Option<u64>) -> HeldOut {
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
        snapshot_every: curve_every,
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
    let whole_test = held_out_episodes(&whole_sc);
    let play_whole =
        |p: EvalPolicy<'_>| episode_returns(&whole_sc, &cfg.env, &whole_test, None, p).unwrap();
    let whole = [
        play_whole(EvalPolicy::Greedy(&mut net, period)),
        play_whole(EvalPolicy::Fixed(Action::CRUISE)),
        play_whole(EvalPolicy::Uniform { seed: 5 }),
    ];
    let play = |p: EvalPolicy<'_>| episode_returns(&sc, &cfg.env, &test, None, p).unwrap();
    let mut curve = Vec::new();
    let mut snap = report.ddqn.inference_network().unwrap();
    for w in &report.snapshots {
        snap.apply(w).unwrap();
        let pieces = mean_se(&play(EvalPolicy::Greedy(&mut snap, period))).0;
        let tracks = mean_se(&play_whole(EvalPolicy::Greedy(&mut snap, period))).0;
        curve.push((w.version, pieces, tracks));
    }
    let human_whole = policy_run(&whole_sc, &cfg.env, &whole_test, &mut Human).0;
    HeldOut {
        curve,
        human_whole,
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

/// Learning on the default set-up (lateral-speed steering, the ego state, decisions held
/// for 0.5 s, 3-decision returns, γ = 0.99, a quarter of the episodes demonstrations, the
/// margin toward the car-follower, a random frozen encoder), judged on vehicles it never drove
/// ([`held_out_run`]). After 40,000 updates the greedy policy must beat always-cruise on the
/// held-out vehicles' whole tracks by 2 standard errors of the paired difference of returns
/// (the actor threads' scheduling changes the data from run to run; before the margin, after
/// 30,000 updates, runs measured 2.8 to 5 alone but one inside a busy `make test` 1.3, so the
/// budget is the 40,000 where the curves flatten, README "Learning"; with the margin 5.5),
/// beat the uniformly random policy on their 15 s pieces by 4, stay on the road on 99 % of the
/// pieces' steps, jerk on at most 4 % of them (without the margin 3.9 to 6.2 %, with it 1.9 %),
/// and do no worse than the logged human decisions on the whole tracks by more than one
/// standard error (with the margin it beat them by 1.7 standard errors; the in-process
/// sweep's seeds by 1.4 to 2.7, README "Learning").
#[test]
fn the_default_ddqn_beats_cruise_on_held_out_vehicles() {
    let t0 = Instant::now();
    let h = held_out_run(held_out_ddqn(3), 40_000, 150, None);
    eprintln!("{} ({:.1} s)", h.line("default set-up, 40,000 updates"), t0.elapsed().as_secs_f64());
    let (mc, sec) = h.whole_vs_cruise();
    assert!(mc > 2.0 * sec, "whole tracks: trained − cruise {mc:.1} ± {sec:.1}");
    let (mr, ser) = h.paired(&h.random);
    assert!(mr > 4.0 * ser, "pieces: trained − random {mr:.1} ± {ser:.1}");
    let off = h.trained_terms[3];
    assert!(off <= 0.01, "off road on {:.1} % of held-out steps", 100.0 * off);
    let jerk = h.trained_terms[5];
    assert!(jerk <= 0.04, "jerks on {:.1} % of held-out steps", 100.0 * jerk);
    let (mh, seh) = h.whole_vs_human();
    assert!(mh > -seh, "whole tracks: trained − human decisions {mh:.1} ± {seh:.1}");
}

/// The held-out set-up over seeds and settings, for choosing them: each setting of
/// `PMP_SWEEP_*` (comma-separated lists; defaults in brackets) is trained once per seed
/// and one line per run is printed. `PMP_SWEEP_SEEDS` [1,2,3], `PMP_SWEEP_UPDATES`
/// [30000], `PMP_SWEEP_GAMMA` [0.99], `PMP_SWEEP_LR` [1e-4], `PMP_SWEEP_TARGET`
/// (target update period) [500], `PMP_SWEEP_NSTEP` [3], `PMP_SWEEP_PERIOD` (decision
/// period, steps) [5], `PMP_SWEEP_EGO` (1: the ego state beside the grid, 0: the grid alone)
/// [1], `PMP_SWEEP_EPISODE` (steps of a training episode from a random start,
/// [`DdqnConfig::episode_steps`]; 0 drives whole pieces) [120], `PMP_SWEEP_PIECE` (frames per training piece; 100000 trains on
/// whole tracks) [150], `PMP_SWEEP_DEMO` (share of demonstration episodes,
/// [`pmp_model::ddqn::EpsilonConfig::demonstrations`]) [0.25], `PMP_SWEEP_FOLLOWER` (1: the
/// demonstrations are driven by the follower, [`pmp_model::ddqn::Demonstrator`]) [0],
/// `PMP_SWEEP_EXPERT` (the margin loss's weight toward the follower,
/// [`DdqnConfig::expert_weight`]) [the default], `PMP_SWEEP_CURVE` (evaluate the greedy policy every this many
/// updates, for a learning curve; 0 = only at the end) [0], `PMP_SWEEP_JERK` (the training-only
/// price of a jerk decision, [`DdqnConfig::jerk_price`]) [the default]. E.g.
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
    let curve = Some(list("PMP_SWEEP_CURVE", "0")[0] as u64).filter(|&k| k > 0);
    let ego_state = list("PMP_SWEEP_EGO", "1")[0] != 0.0;
    let episode_steps = Some(list("PMP_SWEEP_EPISODE", "120")[0] as u32).filter(|&k| k > 0);
    let expert_weight =
        list("PMP_SWEEP_EXPERT", &pmp_model::ddqn::DEFAULT_EXPERT_WEIGHT.to_string())[0];
    let demonstrator = if list("PMP_SWEEP_FOLLOWER", "0")[0] != 0.0 {
        pmp_model::ddqn::Demonstrator::Follower
    } else {
        pmp_model::ddqn::Demonstrator::Human
    };
    for gamma in list("PMP_SWEEP_GAMMA", "0.99") {
        for lr in list("PMP_SWEEP_LR", "1e-4") {
            for target in list("PMP_SWEEP_TARGET", "500") {
                for n in list("PMP_SWEEP_NSTEP", "3") {
                    for (period, jerk) in list("PMP_SWEEP_PERIOD", "5").into_iter().flat_map(|p| {
                        let default = pmp_model::ddqn::DEFAULT_JERK_PRICE.to_string();
                        list("PMP_SWEEP_JERK", &default).into_iter().map(move |j| (p, j))
                    }) {
                        for (demo, seed) in
                            list("PMP_SWEEP_DEMO", "0.25").into_iter().flat_map(|d| {
                                list("PMP_SWEEP_SEEDS", "1,2,3").into_iter().map(move |s| (d, s))
                            })
                        {
                            let base = held_out_ddqn(seed as u64);
                            let ddqn = DdqnConfig {
                                epsilon: pmp_model::ddqn::EpsilonConfig {
                                    demonstrations: demo,
                                    demonstrator,
                                    ..base.epsilon.clone()
                                },
                                gamma,
                                lr,
                                target_update_period: target as u64,
                                n_step: n as usize,
                                decision_period: period as u32,
                                ego_state,
                                episode_steps,
                                jerk_price: jerk,
                                expert_weight,
                                ..base
                            };
                            let t0 = Instant::now();
                            let h = held_out_run(ddqn, updates, piece, curve);
                            let name = format!(
                                "episode steps {episode_steps:?} ego state {ego_state} gamma {gamma} lr {lr} target {target} n {n} period {period} jerk price {jerk} demo {demo} by {} expert weight {expert_weight} seed {seed}, {updates} updates, pieces of {piece} frames",
                                demonstrator.name()
                            );
                            eprintln!("{} ({:.0} s)", h.line(&name), t0.elapsed().as_secs_f64());
                            for (u, pieces, tracks) in &h.curve {
                                eprintln!(
                                    "  curve {name}: {u} updates: pieces {pieces:.1}, whole tracks {tracks:.1}"
                                );
                            }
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

/// The held-out episodes of a [`chunked_excerpt`]: every piece of one vehicle in four.
fn held_out_episodes(sc: &Scenario) -> Vec<u32> {
    sc.episodes()
        .into_iter()
        .filter(|&t| (sc.ds.tracks[t as usize].vehicle / 1000).is_multiple_of(4))
        .collect()
}

/// The logged human decisions, played through the ego's unicycle (as `pmp evaluate --policy
/// human` does).
struct Human;

impl pmp_common::policy::Policy for Human {
    fn name(&self) -> &str {
        "human"
    }
    fn act(&mut self, env: &Env) -> Action {
        env.row().map(|r| env.scenario().labels.human[r]).unwrap_or(Action::CRUISE)
    }
}

/// Returns and per-step [`terms`] of a rule-driven policy on `episodes`.
fn policy_run(
    sc: &Arc<Scenario>,
    env_cfg: &EnvConfig,
    episodes: &[u32],
    policy: &mut dyn pmp_common::policy::Policy,
) -> (Vec<f64>, [f64; 6]) {
    let mut returns = Vec::with_capacity(episodes.len());
    for &ep in episodes {
        let mut env = Env::new(Arc::clone(sc), env_cfg.clone());
        let mut obs = ContextGrid::new();
        env.reset(ep, &mut obs).unwrap();
        let mut ret = 0.0;
        loop {
            let st = env.step(policy.act(&env), &mut obs).unwrap();
            ret += st.reward.total;
            if st.done {
                break;
            }
        }
        returns.push(ret);
    }
    let t = terms(sc, env_cfg, episodes, |env, _| policy.act(env));
    (returns, t)
}

/// The baselines on the held-out set-up of [`held_out_run`], no training: mean return on the
/// held-out 15 s pieces and whole tracks, and the per-step [`terms`] on whole tracks, of
/// always-cruise, the reactive planner, the rule-based decisions and the logged human decisions
/// (played through the ego's unicycle, as `pmp evaluate --policy human` does).
/// `cargo test -p pmp-learner --lib local::tests::held_out_baselines -- --ignored --nocapture`
#[test]
#[ignore = "prints the baselines' scores; run by hand"]
fn held_out_baselines() {
    struct Fixed;
    impl pmp_common::policy::Policy for Fixed {
        fn name(&self) -> &str {
            "cruise"
        }
        fn act(&mut self, _: &Env) -> Action {
            Action::CRUISE
        }
    }
    let cfg = EnvConfig::default();
    for piece in [150, u32::MAX / 2] {
        let sc = chunked_excerpt(piece);
        let test = held_out_episodes(&sc);
        let mut policies: Vec<Box<dyn pmp_common::policy::Policy>> = vec![
            Box::new(Fixed),
            Box::new(pmp_common::policy::Reactive::default()),
            Box::new(pmp_common::policy::RuleBased),
            Box::new(Human),
        ];
        for p in &mut policies {
            let name = p.name().to_string();
            let (r, t) = policy_run(&sc, &cfg, &test, p.as_mut());
            let (m, se) = mean_se(&r);
            eprintln!(
                "{} episodes of {piece} frames, {name}: return {m:.1} ± {se:.1}; per step \
                 (r_dis, r_imit, r_off_road, off road, near collision, jerk) {t:.3?}",
                test.len()
            );
        }
    }
}

/// [`pmp_common::policy::follower_decision`] on the observation's ego state.
fn follower(obs: &ContextGrid, g0: f64, t_gap: f64, flow: bool) -> Action {
    let cfg = pmp_common::policy::FollowerConfig {
        min_gap_m: g0,
        time_gap_s: t_gap,
        flow,
        ..Default::default()
    };
    pmp_common::policy::follower_decision(&obs.ego(), &cfg)
}

/// [`follower`] on the held-out set-up, for a few gaps.
/// `cargo test -p pmp-learner --lib local::tests::held_out_follower -- --ignored --nocapture`
#[test]
#[ignore = "prints the follower's scores; run by hand"]
fn held_out_follower() {
    let cfg = EnvConfig::default();
    for piece in [150, u32::MAX / 2] {
        let sc = chunked_excerpt(piece);
        let test = held_out_episodes(&sc);
        for (g0, t_gap, use_flow) in [(5.0, 1.0, false), (5.0, 1.0, true), (8.0, 1.0, true)] {
            let mut hold = Hold::new(5);
            let mut rets = Vec::new();
            let (mut ex, mut ey, mut n, mut ends) = (0.0, 0.0, 0.0, Vec::new());
            for &ep in &test {
                let mut env = Env::new(Arc::clone(&sc), cfg.clone());
                let mut obs = ContextGrid::new();
                env.reset(ep, &mut obs).unwrap();
                let mut ret = 0.0;
                loop {
                    if let (Some(p), Some(r)) = (env.ego_position(), env.row()) {
                        ex += (p.0 - f64::from(sc.ds.x[r])).abs();
                        ey += (p.1 - f64::from(sc.ds.y[r])).abs();
                        n += 1.0;
                        ends.push(p.1 - f64::from(sc.ds.y[r]));
                    }
                    let a = hold.act(&env, || follower(&obs, g0, t_gap, use_flow));
                    let st = env.step(a, &mut obs).unwrap();
                    ret += st.reward.total;
                    if st.done {
                        break;
                    }
                }
                rets.push(ret);
            }
            ends.sort_by(f64::total_cmp);
            let q = |f: f64| ends[((ends.len() - 1) as f64 * f) as usize];
            eprintln!(
                "  mean |x err| {:.2} m, |y err| {:.2} m; y err (ego − recorded) quantiles 10/50/90 %: {:.1} {:.1} {:.1} m",
                ex / n,
                ey / n,
                q(0.1),
                q(0.5),
                q(0.9)
            );
            let mut hold = Hold::new(5);
            let t = terms(&sc, &cfg, &test, |env, o| {
                hold.act(env, || follower(o, g0, t_gap, use_flow))
            });
            let (m, se) = mean_se(&rets);
            eprintln!(
                "{} episodes of {piece} frames, follower g0 {g0} t {t_gap} flow {use_flow}: return {m:.1} ± {se:.1}; \
                 per step (r_dis, r_imit, r_off_road, off road, near collision, jerk) {t:.3?}",
                test.len()
            );
        }
    }
}
