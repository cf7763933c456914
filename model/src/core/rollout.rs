//! The actor step: environments driven by the Q network, ε-greedy on the one shared schedule,
//! with cruise sub-sampling and n-step windows, ending episodes by truncation or terminal.
//!
//! A decision (a meta-action) holds for `decision_period` environment steps: the network runs
//! at decision points only, and one transition spans one decision, its reward the discounted
//! sum `Σ_{j<P} γ^j r_j` over the decision's steps and its discount `γ^P` (the n-step window
//! discounts by `γ^P` per decision). With P = 1 every step is a decision (the paper).
//!
//! The actor service (episodes leased from the learner, transitions to the replay over gRPC)
//! and the in-process trainer (episodes from a shuffled cycle, transitions over a channel)
//! both run this one [`Rollout`]; only where episodes come from and where transitions go
//! differ.

use std::sync::Arc;

use rand::{Rng, SeedableRng};

use pmp_common::action::Action;
use pmp_common::env::{Env, EnvConfig, Scenario};
use pmp_common::grid::{ContextGrid, PAST};
use pmp_common::policy::{FollowerConfig, follower_decision};

use super::buffer::Item;
use super::nstep::NStepWindow;
use crate::ddqn::{Demonstrator, EpsilonConfig, QNetwork};
use crate::{Error, Result};

/// How one actor explores and what it keeps.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutConfig {
    /// n of the n-step return.
    pub n_step: usize,
    /// Discount γ.
    pub gamma: f64,
    /// Keep 1 in this many transitions whose rule-based decision is same lane & cruise (1
    /// keeps all; the paper keeps 1 in 2).
    pub cruise_keep_every: u32,
    /// The exploration schedule, over the environment steps of all actors together.
    pub epsilon: EpsilonConfig,
    /// This actor's index (for the Ape-X spread of the final ε).
    pub actor: usize,
    /// Actors in the run.
    pub actors: usize,
    /// Seed of the exploration draws.
    pub seed: u64,
    /// Environment steps each decision holds for ([`crate::ddqn::DdqnConfig::decision_period`]).
    pub decision_period: u32,
    /// Steps of an episode at most: a piece of the track cut at a random phase
    /// ([`crate::ddqn::DdqnConfig::episode_steps`]); `None` drives whole tracks.
    pub episode_steps: Option<u32>,
    /// End an episode as a priced terminal at its first step off the road
    /// ([`crate::ddqn::DdqnConfig::off_road_terminal`]).
    pub off_road_terminal: bool,
    /// With `off_road_terminal`: charge its price at every step that leaves the road and drive
    /// on instead of ending the episode ([`crate::ddqn::DdqnConfig::off_road_recover`]).
    pub off_road_recover: bool,
    /// Training-only reward added to a decision that is a jerk after the previous one
    /// ([`crate::ddqn::DdqnConfig::jerk_price`]); the episode's return stays Algorithm 2's.
    pub jerk_price: f64,
    /// Guard every decision but a demonstration's against leaving the road
    /// ([`crate::ddqn::DdqnConfig::road_guard`]).
    pub road_guard: bool,
}

/// One environment slot.
struct Slot {
    env: Option<Env>,
    obs: ContextGrid,
    window: NStepWindow,
    episode: u32,
    ret: f64,
    terms: [f64; 3],
    steps: u32,
    active: bool,
    /// Whether the episode replays the logged human decisions (a demonstration).
    demo: bool,
    /// Whether the ego was off the road after the previous step.
    off: bool,
    /// Steps after which the episode ends by truncation (its piece's length).
    limit: Option<u32>,
    /// The decision being held, the embedding of the state it was taken in, the steps left
    /// of it, its discounted reward so far, its steps so far, and whether cruise
    /// sub-sampling keeps its transition.
    held: Action,
    decision_emb: Vec<f32>,
    left: u32,
    acc: f64,
    acc_steps: u32,
    keep: bool,
}

/// An episode that ended in the last [`Rollout::step`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeEnd {
    /// Its slot.
    pub slot: usize,
    /// The episode (track index) it drove.
    pub episode: u32,
    /// Undiscounted return (sum of Algorithm 2's rewards, exploration included).
    pub ret: f64,
    /// The return term by term: sums of Algorithm 2's `r_dis`, `r_imit` and `r_off_road`.
    pub terms: [f64; 3],
    /// Steps driven.
    pub steps: u32,
    /// Whether it ended by truncation (the recording ended) rather than a terminal state.
    pub truncated: bool,
    /// Whether it was a demonstration (the logged human decisions, not the policy).
    pub demonstration: bool,
}

/// What one [`Rollout::step`] produced.
#[derive(Debug, Default)]
pub struct StepOutput {
    /// Completed transitions, each with the slot that made it.
    pub items: Vec<(usize, Item)>,
    /// One entry per environment step taken: its slot.
    pub stepped: Vec<usize>,
    /// One entry per decision whose transition cruise sub-sampling dropped: its slot.
    pub dropped: Vec<usize>,
    /// Episodes that ended.
    pub ended: Vec<EpisodeEnd>,
    /// The ε the actions were drawn with.
    pub epsilon: f64,
    /// Transitions of truncated episodes too short for their n steps (see [`NStepWindow`]).
    pub truncation_dropped: u64,
}

impl StepOutput {
    fn clear(&mut self) {
        self.items.clear();
        self.stepped.clear();
        self.dropped.clear();
        self.ended.clear();
        self.truncation_dropped = 0;
    }

    /// Transitions cruise sub-sampling dropped.
    pub fn cruise_dropped(&self) -> u64 {
        self.dropped.len() as u64
    }
}

/// A set of environment slots stepped together: one batched forward pass per step, over the
/// slots at a decision point.
pub struct Rollout {
    cfg: RolloutConfig,
    env_cfg: EnvConfig,
    slots: Vec<Slot>,
    rng: rand::rngs::StdRng,
    cruise_seen: u64,
    emb: Vec<f32>,
    greedy: Vec<i64>,
    active: Vec<usize>,
    deciding: Vec<usize>,
    finals: Vec<usize>,
    /// γ^j for j in 0..decision_period.
    discounts: Vec<f64>,
    out: StepOutput,
}

impl std::fmt::Debug for Rollout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rollout")
            .field("cfg", &self.cfg)
            .field("slots", &self.slots.len())
            .field("active", &self.active())
            .finish()
    }
}

impl Rollout {
    /// `envs` idle slots (at least one).
    pub fn new(cfg: RolloutConfig, env_cfg: EnvConfig, envs: usize) -> Rollout {
        let slots = (0..envs.max(1))
            .map(|_| Slot {
                env: None,
                obs: ContextGrid::new(),
                window: Self::window(&cfg),
                episode: 0,
                ret: 0.0,
                terms: [0.0; 3],
                steps: 0,
                active: false,
                demo: false,
                off: false,
                limit: None,
                held: Action::CRUISE,
                decision_emb: Vec::new(),
                left: 0,
                acc: 0.0,
                acc_steps: 0,
                keep: true,
            })
            .collect();
        let rng = rand::rngs::StdRng::seed_from_u64(cfg.seed);
        let discounts = (0..cfg.decision_period.max(1)).map(|j| cfg.gamma.powi(j as i32)).collect();
        Rollout {
            cfg,
            env_cfg,
            slots,
            rng,
            cruise_seen: 0,
            emb: Vec::new(),
            greedy: Vec::new(),
            active: Vec::new(),
            deciding: Vec::new(),
            finals: Vec::new(),
            discounts,
            out: StepOutput::default(),
        }
    }

    /// An empty n-step window over decisions: `γ^P` per decision.
    fn window(cfg: &RolloutConfig) -> NStepWindow {
        NStepWindow::new(cfg.n_step, cfg.gamma.powi(cfg.decision_period.max(1) as i32))
    }

    /// Slots.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Whether there are no slots (never: at least one is made).
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Slots driving an episode.
    pub fn active(&self) -> usize {
        self.slots.iter().filter(|s| s.active).count()
    }

    /// The first idle slot, if any.
    pub fn idle_slot(&self) -> Option<usize> {
        self.slots.iter().position(|s| !s.active)
    }

    /// Starts `episode` of `scenario` on the idle `slot` (its environment is kept when it
    /// already runs on the same scenario).
    pub fn start(&mut self, slot: usize, scenario: &Arc<Scenario>, episode: u32) -> Result<()> {
        let s = self
            .slots
            .get_mut(slot)
            .ok_or_else(|| Error::invalid("rollout", format!("no slot {slot}")))?;
        if s.active {
            return Err(Error::invalid("rollout", format!("slot {slot} is driving an episode")));
        }
        let same = s.env.as_ref().is_some_and(|e| Arc::ptr_eq(e.scenario(), scenario));
        if !same {
            s.env = Some(Env::new(Arc::clone(scenario), self.env_cfg.clone()));
        }
        s.limit = None;
        if let Some(env) = s.env.as_mut() {
            // The track's steps cut into pieces of `episode_steps` at a random phase (the
            // first and last pieces shorter), one piece drawn uniformly: every step of the
            // track is equally likely to be driven, its ends included.
            let len = scenario.ds.tracks.get(episode as usize).map_or(0, |t| t.len);
            let whole = len.saturating_sub(PAST as u32);
            let start = match self.cfg.episode_steps {
                Some(p) if whole > p => {
                    let phase = self.rng.random_range(0..p);
                    let pieces = (whole + p - 1 - phase) / p + 1;
                    let j = self.rng.random_range(0..pieces);
                    let (from, to) =
                        ((phase + j * p).saturating_sub(p), (phase + j * p).min(whole));
                    if to <= from + 1 {
                        s.limit = Some(p);
                        0
                    } else {
                        s.limit = Some(to - from);
                        from
                    }
                }
                _ => 0,
            };
            env.reset_at(episode, start, &mut s.obs)?;
        }
        s.window = Self::window(&self.cfg);
        s.episode = episode;
        s.ret = 0.0;
        s.terms = [0.0; 3];
        s.off = false;
        s.steps = 0;
        s.active = true;
        s.demo = self.cfg.epsilon.demonstrations > 0.0
            && self.rng.random::<f64>() < self.cfg.epsilon.demonstrations;
        s.left = 0;
        s.acc = 0.0;
        s.acc_steps = 0;
        Ok(())
    }

    /// ε after `env_clock` environment steps of all actors together: the one schedule
    /// ([`EpsilonConfig::epsilon`]) every actor of a run follows, whatever their number.
    pub fn epsilon(&self, env_clock: u64) -> f64 {
        self.cfg.epsilon.epsilon(self.cfg.actor, self.cfg.actors, env_clock)
    }

    /// The observation of `slot` (its current state, or its final one after a truncation).
    pub fn observation(&self, slot: usize) -> Option<&ContextGrid> {
        self.slots.get(slot).map(|s| &s.obs)
    }

    /// The output of the last step (its items may be drained).
    pub fn output_mut(&mut self) -> &mut StepOutput {
        &mut self.out
    }

    /// Steps every active slot once, at the schedule's `env_clock` (all actors' environment
    /// steps so far, as this actor knows them): slots at a decision point first take an
    /// ε-greedy decision of `net` (one batched forward pass), then every slot steps with its
    /// decision. A truncated episode's final state is embedded in one more batched pass so its
    /// transitions bootstrap from it.
    pub fn step(&mut self, net: &mut QNetwork, env_clock: u64) -> Result<&mut StepOutput> {
        self.out.clear();
        self.active.clear();
        self.active.extend((0..self.slots.len()).filter(|&i| self.slots[i].active));
        let eps = self.epsilon(env_clock);
        self.out.epsilon = eps;
        if self.active.is_empty() {
            return Ok(&mut self.out);
        }
        let dim = net.embedding_dim();
        self.deciding.clear();
        self.deciding.extend(self.active.iter().copied().filter(|&i| self.slots[i].left == 0));
        if !self.deciding.is_empty() {
            let slots = &self.slots;
            net.embed_and_act(
                self.deciding.iter().map(|&i| &slots[i].obs),
                &mut self.emb,
                &mut self.greedy,
            );
            let n = self.deciding.len();
            if self.emb.len() != n * dim || self.greedy.len() != n {
                return Err(Error::invalid(
                    "rollout",
                    format!("network gave {} values for {n} states of {dim}", self.emb.len()),
                ));
            }
        }
        let period = self.cfg.decision_period.max(1);
        for (k, &i) in self.deciding.iter().enumerate() {
            let e = &self.emb[k * dim..(k + 1) * dim];
            let slot = &mut self.slots[i];
            // This decision's s is s_{t+n} of the oldest decision of a full window.
            if let Some(item) = slot.window.observe(e) {
                self.out.items.push((i, item));
            }
            let demo = slot.env.as_ref().filter(|_| slot.demo).and_then(|env| {
                match self.cfg.epsilon.demonstrator {
                    Demonstrator::Human => env.row().map(|r| env.scenario().labels.human[r]),
                    Demonstrator::Follower => {
                        Some(follower_decision(&slot.obs.ego(), &FollowerConfig::default()))
                    }
                }
            });
            let idx = if let Some(a) = demo {
                a.index()
            } else if self.rng.random::<f64>() < eps {
                self.rng.random_range(0..Action::COUNT)
            } else {
                self.greedy[k] as usize
            };
            let mut held = Action::from_index(idx).unwrap_or(Action::CRUISE);
            if self.cfg.road_guard
                && demo.is_none()
                && let Some(env) = slot.env.as_ref()
            {
                held = env.road_guard(held, period);
            }
            slot.held = held;
            slot.decision_emb.clear();
            slot.decision_emb.extend_from_slice(e);
            slot.left = period;
            slot.acc = 0.0;
            slot.acc_steps = 0;
        }
        self.finals.clear();
        let keep_every = u64::from(self.cfg.cruise_keep_every.max(1));
        for &i in &self.active {
            let slot = &mut self.slots[i];
            let Some(env) = slot.env.as_mut() else { continue };
            let st = env.step(slot.held, &mut slot.obs)?;
            if slot.acc_steps == 0 {
                // Cruise sub-sampling by the rule-based decision where the decision starts.
                slot.keep = if st.rule == Action::CRUISE {
                    self.cruise_seen += 1;
                    self.cruise_seen.is_multiple_of(keep_every)
                } else {
                    true
                };
                if !slot.keep {
                    self.out.dropped.push(i);
                }
            }
            let discount = self.discounts[slot.acc_steps as usize];
            slot.acc += discount * st.reward.total;
            if st.outcome.jerk {
                // Only a decision's first step can be a jerk (the action is held after it).
                slot.acc += discount * self.cfg.jerk_price;
            }
            // Off the road with the terminal rule: the rest of the episode is priced as
            // off-road steps forever, and the episode ends here; with recovery, that price is
            // charged at each step that leaves the road and the episode drives on.
            let priced = self.cfg.off_road_terminal
                && st.outcome.off_road
                && !slot.demo
                && !(self.cfg.off_road_recover && slot.off);
            slot.off = st.outcome.off_road;
            let off_road_end = priced && !self.cfg.off_road_recover;
            if priced {
                let g = self.cfg.gamma;
                let forever = if g < 1.0 { g / (1.0 - g) } else { f64::from(u16::MAX) };
                slot.acc += discount * self.env_cfg.reward.k2 * forever;
            }
            slot.acc_steps += 1;
            slot.left -= 1;
            self.out.stepped.push(i);
            slot.ret += st.reward.total;
            let r = &st.reward;
            for (sum, v) in slot.terms.iter_mut().zip([r.r_dis, r.r_imit, r.r_off_road]) {
                *sum += v;
            }
            slot.steps += 1;
            let a = slot.held.index() as u8;
            if slot.left == 0 {
                slot.window.push(&slot.decision_emb, a, slot.acc as f32, slot.keep);
            }
            // The piece's step limit ends an episode by truncation, like the recording's end.
            let limit = slot.limit.is_some_and(|p| slot.steps >= p);
            let (done, truncated) = if off_road_end {
                (true, false)
            } else {
                (st.done || limit, st.truncated || (limit && !st.done))
            };
            if done {
                slot.active = false;
                self.out.ended.push(EpisodeEnd {
                    slot: i,
                    episode: slot.episode,
                    ret: slot.ret,
                    terms: slot.terms,
                    steps: slot.steps,
                    truncated,
                    demonstration: slot.demo,
                });
                if !truncated {
                    // A terminal: the unfinished decision ends with the rewards it has.
                    if slot.left > 0 {
                        slot.window.push(&slot.decision_emb, a, slot.acc as f32, slot.keep);
                    }
                    let mut fin = Vec::new();
                    slot.window.finish_terminal(&mut fin);
                    self.out.items.extend(fin.into_iter().map(|it| (i, it)));
                } else if slot.left == 0 {
                    // Truncated at a decision point: bootstrap from the final state.
                    self.finals.push(i);
                } else {
                    // Truncated inside a decision: complete windows bootstrap from the state
                    // that decision started in; the unfinished decision is dropped (its
                    // discount would be γ^k with k < P).
                    let mut fin = Vec::new();
                    let dropped = slot.window.finish_truncated(&slot.decision_emb, &mut fin);
                    self.out.truncation_dropped += dropped as u64 + u64::from(slot.keep);
                    self.out.items.extend(fin.into_iter().map(|it| (i, it)));
                }
                slot.left = 0;
            }
        }
        if !self.finals.is_empty() {
            let slots = &self.slots;
            net.embed_and_act(
                self.finals.iter().map(|&i| &slots[i].obs),
                &mut self.emb,
                &mut self.greedy,
            );
            let mut fin = Vec::new();
            for (k, &i) in self.finals.iter().enumerate() {
                let e = &self.emb[k * dim..(k + 1) * dim];
                let dropped = self.slots[i].window.finish_truncated(e, &mut fin);
                self.out.truncation_dropped += dropped as u64;
                self.out.items.extend(fin.drain(..).map(|it| (i, it)));
            }
        }
        Ok(&mut self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{config, drive, drive_on, network, scenario};
    use super::*;

    #[test]
    fn an_episode_cut_by_the_data_end_bootstraps_from_its_final_state() {
        let sc = scenario(80);
        let mut net = network();
        let n = 4;
        let (items, end, final_emb) = drive(&mut net, &sc, config(n, 1), 0);
        assert!(end.truncated, "the recording's end is a truncation");
        assert_eq!(end.steps, 80 - 30, "an episode runs from 3 s in to the track's end");
        // Every step but the last n − 1 makes a transition, none of them `done`.
        assert_eq!(items.len(), end.steps as usize - (n - 1));
        assert!(items.iter().all(|i| !i.done), "a truncated episode marked a transition done");
        // The last one bootstraps from the final state's embedding.
        let last = items.last().unwrap();
        assert_eq!(&*last.next_embedding, &final_emb[..]);
        // With n = 1 nothing is dropped.
        let (items, end, _) = drive(&mut net, &sc, config(1, 1), 0);
        assert_eq!(items.len(), end.steps as usize);
        assert!(items.iter().all(|i| !i.done));
    }

    #[test]
    fn leaving_the_road_ends_a_training_episode_with_its_price() {
        let sc = scenario(80);
        let mut net = network();
        // A one-lane road: the vehicle at x = 9.15 m drives off it from its first step.
        let env = EnvConfig { road_lanes: Some(1), ..EnvConfig::default() };
        let (items, end, _) = drive_on(&mut net, &sc, config(1, 1), env.clone(), 1);
        assert!(end.truncated && end.steps == 50, "without the rule it drives on: {end:?}");
        assert!(items.iter().all(|i| !i.done));
        let cfg = RolloutConfig { off_road_terminal: true, ..config(3, 1) };
        let (items, end, _) = drive_on(&mut net, &sc, cfg, env, 1);
        assert_eq!((end.truncated, end.steps), (false, 1), "{end:?}");
        assert_eq!(items.len(), 1);
        let it = &items[0];
        assert!(it.done, "the off-road step is a terminal");
        // Its own reward (k2 = −6 and the rest of Algorithm 2) plus k2 · γ / (1 − γ) = −54.
        let own = end.ret as f32;
        assert!((it.reward - (own - 54.0)).abs() < 1e-3, "reward {} own {own}", it.reward);
    }

    #[test]
    fn with_the_road_guard_even_random_decisions_stay_on_the_road() {
        // Vehicle 3 drives in the leftmost lane; ε = 1 picks every decision at random.
        let sc = scenario(200);
        let mut net = network();
        let random = |seed, road_guard| RolloutConfig {
            epsilon: EpsilonConfig { start: 1.0, end: 1.0, ..config(1, seed).epsilon },
            decision_period: 5,
            road_guard,
            ..config(1, seed)
        };
        let off_road = |net: &mut QNetwork, guard| {
            (0..8).filter(|&seed| drive(net, &sc, random(seed, guard), 2).1.terms[2] < 0.0).count()
        };
        let unguarded = off_road(&mut net, false);
        assert!(unguarded >= 2, "random decisions must leave the road unguarded: {unguarded} of 8");
        assert_eq!(off_road(&mut net, true), 0, "guarded, no episode leaves the road");
    }

    #[test]
    fn with_recovery_leaving_the_road_is_priced_once_and_the_episode_drives_on() {
        let sc = scenario(80);
        let mut net = network();
        let env = EnvConfig { road_lanes: Some(1), ..EnvConfig::default() };
        let (free, _, _) = drive_on(&mut net, &sc, config(1, 1), env.clone(), 1);
        let cfg = RolloutConfig { off_road_terminal: true, off_road_recover: true, ..config(1, 1) };
        let (items, end, _) = drive_on(&mut net, &sc, cfg, env, 1);
        assert!(end.truncated && end.steps == 50, "it drives on to the data's end: {end:?}");
        assert!(items.iter().all(|i| !i.done));
        assert_eq!(items.len(), free.len());
        // The vehicle at x = 9.15 m is off the one-lane road from its first step to its last:
        // only that first step, which leaves the road, carries k2 · γ / (1 − γ) = −54.
        assert!((items[0].reward - free[0].reward + 54.0).abs() < 1e-3, "{}", items[0].reward);
        for (a, b) in items.iter().zip(&free).skip(1) {
            assert!((a.reward - b.reward).abs() < 1e-4, "{} vs {}", a.reward, b.reward);
        }
    }

    #[test]
    fn a_jerk_decision_carries_its_price_and_the_return_stays_algorithm_2s() {
        let sc = scenario(80);
        let mut net = network();
        let (free, free_end, _) = drive(&mut net, &sc, config(1, 3), 0);
        let cfg = RolloutConfig { jerk_price: -10.0, ..config(1, 3) };
        let (priced, priced_end, _) = drive(&mut net, &sc, cfg, 0);
        assert_eq!(free_end, priced_end, "the episode's return is Algorithm 2's alone");
        let terms: f64 = free_end.terms.iter().sum();
        assert!(
            (terms - free_end.ret).abs() < 1e-9,
            "terms {:?} ret {}",
            free_end.terms,
            free_end.ret
        );
        assert!(free_end.terms[1] < 0.0, "random driving drifts from the recorded vehicle");
        assert_eq!(free.len(), priced.len());
        let mut jerks = 0;
        for (i, (a, b)) in free.iter().zip(&priced).enumerate() {
            assert_eq!(a.action, b.action, "the same seed explores the same way");
            let jerk = i > 0 && {
                let act = |k: u8| Action::from_index(usize::from(k)).unwrap();
                act(a.action).is_jerk_after(act(free[i - 1].action))
            };
            jerks += usize::from(jerk);
            let want = if jerk { -10.0 } else { 0.0 };
            assert!(
                (b.reward - a.reward - want).abs() < 1e-4,
                "step {i}: {} vs {}",
                b.reward,
                a.reward
            );
        }
        assert!(jerks > 5, "random exploration should jerk: {jerks}");
    }

    #[test]
    fn a_decision_spans_its_period_and_one_transition() {
        let mut net = network();
        let cfg = |n_step| RolloutConfig { decision_period: 5, ..config(n_step, 2) };
        // 50 steps: ten whole decisions; the truncation falls on a decision point.
        let sc = scenario(80);
        let (items, end, final_emb) = drive(&mut net, &sc, cfg(2), 0);
        assert_eq!((end.steps, end.truncated), (50, true));
        assert_eq!(items.len(), 10 - 1, "one transition per decision, the last n − 1 dropped");
        assert!(items.iter().all(|i| !i.done));
        assert_eq!(&*items.last().unwrap().next_embedding, &final_emb[..]);
        // 52 steps: ten whole decisions and two steps of an eleventh, which is dropped; the
        // last complete window bootstraps from the state the eleventh started in.
        let sc = scenario(82);
        let (items, end, _) = drive(&mut net, &sc, cfg(2), 0);
        assert_eq!(end.steps, 52);
        assert_eq!(items.len(), 10 - 1);
        // With n = 1, each transition's s′ is the next decision's s.
        let (items, _, _) = drive(&mut net, &sc, cfg(1), 0);
        assert_eq!(items.len(), 10);
        for w in items.windows(2) {
            assert_eq!(w[0].next_embedding, w[1].embedding);
        }
        // Greedy decisions (ε = 0): the network runs only at decision points, and the first
        // transition completes when the second decision starts, in the sixth call.
        let greedy = EpsilonConfig { start: 0.0, end: 0.0, ..EpsilonConfig::default() };
        let mut r =
            Rollout::new(RolloutConfig { epsilon: greedy, ..cfg(1) }, EnvConfig::default(), 1);
        r.start(0, &sc, 0).unwrap();
        let mut stepped = 0;
        loop {
            let out = r.step(&mut net, 0).unwrap();
            stepped += out.stepped.len();
            if !out.items.is_empty() {
                break;
            }
        }
        assert_eq!(stepped, 6, "the first transition completes when the second decision starts");
    }

    #[test]
    fn the_same_seed_and_episode_give_the_same_transitions() {
        let sc = scenario(70);
        let mut net = network();
        let (a, ea, _) = drive(&mut net, &sc, config(3, 7), 1);
        let (b, eb, _) = drive(&mut net, &sc, config(3, 7), 1);
        assert_eq!(a, b);
        assert_eq!(ea, eb);
        let (c, _, _) = drive(&mut net, &sc, config(3, 8), 1);
        assert_ne!(a, c, "another exploration seed should act differently while ε is high");
    }

    #[test]
    fn episodes_are_pieces_from_random_starts_ended_by_truncation() {
        let sc = scenario(200);
        let mut net = network();
        let piece = RolloutConfig { episode_steps: Some(40), ..config(2, 5) };
        let (mut starts, mut lengths) = (std::collections::BTreeSet::new(), Vec::new());
        for seed in 0..16 {
            let mut r =
                Rollout::new(RolloutConfig { seed, ..piece.clone() }, EnvConfig::default(), 1);
            r.start(0, &sc, 0).unwrap();
            // Where the piece starts: the ego sits on the recorded vehicle's logged position.
            let env = r.slots[0].env.as_ref().unwrap();
            let row = env.row().unwrap();
            starts.insert(row);
            assert_eq!(env.ego_position().unwrap().1, f64::from(sc.ds.y[row]));
            let (mut items, mut steps) = (0, 0);
            loop {
                let out = r.step(&mut net, 0).unwrap();
                steps += out.stepped.len();
                items += out.items.len();
                assert!(out.items.iter().all(|(_, it)| !it.done), "a piece's end is no terminal");
                if let Some(end) = out.ended.first() {
                    assert!(end.truncated);
                    assert!(end.steps <= 40, "{}", end.steps);
                    break;
                }
            }
            assert!(items + 1 == steps, "n − 1 = 1 transition dropped at the cut");
            lengths.push(steps);
        }
        assert!(starts.len() > 8, "starts spread along the 170-step track: {starts:?}");
        assert!(lengths.iter().filter(|&&l| l == 40).count() > 4, "{lengths:?}");
    }

    #[test]
    fn a_demonstration_plays_the_logged_human_decisions() {
        // One vehicle speeding up at 2 m/s², one ahead in the next lane: the human labels
        // are not all cruise.
        let tracks: [(u32, f32, &dyn Fn(u32) -> f32); 2] = [
            (1, 5.49, &|k| 0.5 * k as f32 + 0.01 * (k * k) as f32),
            (2, 9.15, &|k| 30.0 + k as f32),
        ];
        let sc = Arc::new(Scenario::straight(&tracks, 90).unwrap());
        let t = sc.ds.tracks[0];
        let mut net = network();
        let demo = |share| RolloutConfig {
            epsilon: EpsilonConfig { demonstrations: share, ..config(1, 4).epsilon },
            ..config(1, 4)
        };
        let (items, end, _) = drive(&mut net, &sc, demo(1.0), 0);
        assert!(end.demonstration);
        let first = t.offset as usize + (t.len - end.steps) as usize;
        let human: Vec<u8> =
            sc.labels.human[first..first + items.len()].iter().map(|a| a.index() as u8).collect();
        assert!(human.iter().any(|&a| a != Action::CRUISE.index() as u8), "{human:?}");
        let acted: Vec<u8> = items.iter().map(|i| i.action).collect();
        assert_eq!(acted, human, "a demonstration's transitions carry the human decisions");
        // Without demonstrations the same seed explores (ε = 1 at the start).
        let (items, end, _) = drive(&mut net, &sc, demo(0.0), 0);
        assert!(!end.demonstration);
        assert_ne!(items.iter().map(|i| i.action).collect::<Vec<_>>(), human);
    }

    #[test]
    fn a_follower_demonstration_plays_the_followers_decisions() {
        // The ego at 10 m/s closes on a slower vehicle (5 m/s) ahead in its lane: the follower
        // slows down, so its decisions are not all cruise.
        let tracks: [(u32, f32, &dyn Fn(u32) -> f32); 2] =
            [(1, 5.49, &|k| k as f32), (2, 5.49, &|k| 25.0 + 0.5 * k as f32)];
        let sc = Arc::new(Scenario::straight(&tracks, 90).unwrap());
        let mut net = network();
        let cfg = RolloutConfig {
            epsilon: EpsilonConfig {
                demonstrations: 1.0,
                demonstrator: Demonstrator::Follower,
                ..config(1, 4).epsilon
            },
            ..config(1, 4)
        };
        let (items, end, _) = drive(&mut net, &sc, cfg, 0);
        assert!(end.demonstration);
        // The same episode driven by the follower policy itself, a decision every step.
        let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
        let mut obs = ContextGrid::new();
        env.reset(0, &mut obs).unwrap();
        let mut policy = pmp_common::policy::Follower::new(FollowerConfig {
            decision_period: 1,
            ..FollowerConfig::default()
        });
        let mut follower = Vec::new();
        loop {
            let a = pmp_common::policy::Policy::act(&mut policy, &env);
            follower.push(a.index() as u8);
            if env.step(a, &mut obs).unwrap().done {
                break;
            }
        }
        assert!(follower.iter().any(|&a| a != Action::CRUISE.index() as u8), "{follower:?}");
        let acted: Vec<u8> = items.iter().map(|i| i.action).collect();
        assert!(!acted.is_empty());
        assert_eq!(
            acted,
            follower[..acted.len()],
            "the transitions carry the follower's decisions"
        );
    }

    #[test]
    fn epsilon_follows_all_actors_steps_on_one_schedule() {
        // Four actors: each one's ε reaches its final value when the actors *together* have
        // taken `decay_steps` steps, not four times later.
        let eps = EpsilonConfig { decay_steps: 1_000, apex_spread: false, ..Default::default() };
        let r = Rollout::new(
            RolloutConfig { epsilon: eps.clone(), actor: 2, actors: 4, ..config(1, 0) },
            EnvConfig::default(),
            1,
        );
        assert_eq!(r.epsilon(0), eps.start);
        assert!((r.epsilon(500) - (eps.start + eps.end) / 2.0).abs() < 1e-12);
        assert_eq!(r.epsilon(1_000), eps.end);
    }
}
