//! The coordinator: hands episodes to actors in leases, takes leases back when they expire,
//! and walks the curriculum.
//!
//! A phase is one dataset (a window and split, see [`pmp_model::data::DatasetName`]), driven
//! `passes` times over its episodes, with an update budget. Actors lease up to
//! `lease_episodes` episodes at a time; a lease not completed within `lease_timeout_s` goes
//! back to the pool (its episodes are handed out again), and a late completion of it is
//! acknowledged as expired and not counted. A phase is done when all its passes are completed
//! *and* the learner has made its update budget in the phase; while the updates are still
//! owed, the pool refills with further passes as soon as it runs empty (not when the leases
//! out are back), so that actors keep collecting. The learner then
//! checkpoints, evaluates, resets the replay and moves on; after the last phase the run is
//! finished and leases answer `finished`.
//!
//! Everything here is plain state driven by the learner's service with explicit times, so it
//! is tested without servers or clocks.

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// One phase of the curriculum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhaseConfig {
    /// Dataset name (`WINDOW[@train|@test]`, or `default`).
    pub dataset: String,
    /// Times every episode is driven. Default 1.
    #[serde(default = "one")]
    pub passes: u32,
    /// Updates the learner makes in this phase before it may end. Default 0.
    #[serde(default)]
    pub updates: u64,
    /// Use at most this many episodes of the dataset (the first in track order). Default all;
    /// 0 is all too (as `--max-episodes 0` on the command line).
    #[serde(default)]
    pub max_episodes: Option<usize>,
}

fn one() -> u32 {
    1
}

/// The curriculum and the lease settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CurriculumConfig {
    /// Phases in order. Default: one phase over the train split of the embedded window, 20,000
    /// updates (where the held-out returns of `pmp local` flatten, README "Learning").
    pub phases: Vec<PhaseConfig>,
    /// Datasets evaluated after each phase. Default: the embedded window's test split.
    pub test: Vec<String>,
    /// Clear the replay at each phase change (the paper trains per dataset). Default true.
    pub reset_replay: bool,
    /// Episodes per lease at most. Default 8.
    pub lease_episodes: u32,
    /// Seconds before an uncompleted lease returns to the pool. Default 300.
    pub lease_timeout_s: f64,
    /// Episodes evaluated per test dataset at most (evenly spread; 0: every episode). Default
    /// 40.
    pub eval_episodes: usize,
}

impl Default for CurriculumConfig {
    fn default() -> Self {
        CurriculumConfig {
            phases: vec![PhaseConfig {
                dataset: "default@train".into(),
                passes: 1,
                updates: 20_000,
                max_episodes: None,
            }],
            test: vec!["default@test".into()],
            reset_replay: true,
            lease_episodes: 8,
            lease_timeout_s: 300.0,
            eval_episodes: 40,
        }
    }
}

impl CurriculumConfig {
    /// The paper's training sequence on the full NGSIM files (docs/design.md): US-101 07:50, I-80
    /// 17:15, I-80 16:00, US-101 08:20; tested on I-80 17:00 and US-101 08:05.
    pub fn paper(updates_per_phase: u64) -> CurriculumConfig {
        let phase = |d: &str| PhaseConfig {
            dataset: d.into(),
            passes: 1,
            updates: updates_per_phase,
            max_episodes: None,
        };
        CurriculumConfig {
            phases: vec![
                phase("us-101:0750-0805"),
                phase("i-80:1715-1730"),
                phase("i-80:1600-1615"),
                phase("us-101:0820-0835"),
            ],
            test: vec!["i-80:1700-1715".into(), "us-101:0805-0820".into()],
            ..CurriculumConfig::default()
        }
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if self.phases.is_empty() {
            return Err(Error::invalid("curriculum.phases", "needs at least one phase"));
        }
        for (i, p) in self.phases.iter().enumerate() {
            if p.passes == 0 {
                return Err(Error::invalid(
                    format!("curriculum.phases[{i}].passes"),
                    "must be ≥ 1",
                ));
            }
            pmp_model::data::DatasetName::parse(&p.dataset).map_err(|e| {
                Error::invalid(format!("curriculum.phases[{i}].dataset"), e.to_string())
            })?;
        }
        if self.lease_episodes == 0 {
            return Err(Error::invalid("curriculum.lease_episodes", "must be ≥ 1"));
        }
        if !(self.lease_timeout_s.is_finite() && self.lease_timeout_s > 0.0) {
            return Err(Error::invalid("curriculum.lease_timeout_s", "must be positive"));
        }
        Ok(())
    }
}

/// Progress of one phase.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhaseProgress {
    /// Phase index.
    pub phase: u32,
    /// Its dataset.
    pub dataset: String,
    /// Episodes of one pass.
    pub episodes: u64,
    /// Episode runs needed (episodes × passes).
    pub required: u64,
    /// Episode runs completed.
    pub completed: u64,
    /// Updates made in the phase.
    pub updates: u64,
    /// Update budget.
    pub update_budget: u64,
    /// Mean return of the completed episodes (exploration included).
    pub mean_return: f64,
}

#[derive(Debug)]
struct Phase {
    cfg: PhaseConfig,
    episodes: Vec<u32>,
    pool: VecDeque<u32>,
    completed: u64,
    return_sum: f64,
    /// Returns summed in `return_sum` (demonstrations are completed but not summed).
    returns: u64,
    updates_at_start: u64,
    updates_at_end: Option<u64>,
}

#[derive(Debug, Clone)]
struct LeaseState {
    actor: String,
    phase: u32,
    episodes: Vec<u32>,
    deadline: Instant,
}

/// A granted lease.
#[derive(Debug, Clone, PartialEq)]
pub struct Granted {
    /// Lease id (≥ 1).
    pub id: u64,
    /// Phase index.
    pub phase: u32,
    /// Dataset of the phase.
    pub dataset: String,
    /// Episodes to drive.
    pub episodes: Vec<u32>,
    /// Time left.
    pub timeout: Duration,
}

/// The answer to a lease request.
#[derive(Debug, Clone, PartialEq)]
pub enum LeaseAnswer {
    /// Episodes to drive.
    Granted(Granted),
    /// Nothing free now; ask again later.
    Wait,
    /// The curriculum is over.
    Finished,
}

/// The answer to a completion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Completion {
    /// Counted.
    Counted,
    /// Completed before: acknowledged, not counted again.
    Duplicate,
    /// The lease had expired (its episodes went back to the pool): not counted.
    Expired,
    /// No such lease was granted.
    Unknown,
    /// The lease was granted to another actor: not counted, still open.
    NotYours,
}

/// The coordinator's state.
#[derive(Debug)]
pub struct Coordinator {
    cfg: CurriculumConfig,
    phases: Vec<Phase>,
    current: usize,
    finished: bool,
    next_lease: u64,
    leases: HashMap<u64, LeaseState>,
    /// Leases completed or expired, to answer retries: id → counted?
    closed: HashMap<u64, bool>,
    requests: HashMap<(String, u64), u64>,
    actors: HashMap<String, u32>,
    expired: u64,
}

impl Coordinator {
    /// A coordinator over `episodes[i]`, the episode (track) indices of phase `i`'s dataset.
    pub fn new(cfg: CurriculumConfig, episodes: Vec<Vec<u32>>) -> Result<Coordinator> {
        cfg.validate()?;
        if episodes.len() != cfg.phases.len() {
            return Err(Error::invalid(
                "curriculum",
                format!("{} episode lists for {} phases", episodes.len(), cfg.phases.len()),
            ));
        }
        let mut phases = Vec::with_capacity(episodes.len());
        for (i, (pc, mut eps)) in cfg.phases.iter().zip(episodes).enumerate() {
            if let Some(m) = pc.max_episodes.filter(|&m| m > 0) {
                eps.truncate(m);
            }
            if eps.is_empty() {
                return Err(Error::invalid(
                    format!("curriculum.phases[{i}]"),
                    format!("dataset `{}` has no episodes", pc.dataset),
                ));
            }
            phases.push(Phase {
                cfg: pc.clone(),
                episodes: eps,
                pool: VecDeque::new(),
                completed: 0,
                return_sum: 0.0,
                returns: 0,
                updates_at_start: 0,
                updates_at_end: None,
            });
        }
        let mut c = Coordinator {
            cfg,
            phases,
            current: 0,
            finished: false,
            next_lease: 1,
            leases: HashMap::new(),
            closed: HashMap::new(),
            requests: HashMap::new(),
            actors: HashMap::new(),
            expired: 0,
        };
        c.fill_pool(0);
        Ok(c)
    }

    fn fill_pool(&mut self, phase: usize) {
        let p = &mut self.phases[phase];
        for _ in 0..p.cfg.passes {
            p.pool.extend(p.episodes.iter().copied());
        }
    }

    /// The settings.
    pub fn config(&self) -> &CurriculumConfig {
        &self.cfg
    }

    /// Index of the current phase.
    pub fn phase(&self) -> u32 {
        self.current as u32
    }

    /// Dataset of the current phase.
    pub fn dataset(&self) -> &str {
        &self.phases[self.current].cfg.dataset
    }

    /// Whether the curriculum is over.
    pub fn finished(&self) -> bool {
        self.finished
    }

    /// Registers an actor (idempotent); returns its index.
    pub fn register(&mut self, actor: &str) -> u32 {
        let n = self.actors.len() as u32;
        *self.actors.entry(actor.to_string()).or_insert(n)
    }

    /// Whether `actor` registered.
    pub fn is_registered(&self, actor: &str) -> bool {
        self.actors.contains_key(actor)
    }

    /// Registered actors.
    pub fn actors(&self) -> usize {
        self.actors.len()
    }

    /// Leases outstanding.
    pub fn outstanding(&self) -> usize {
        self.leases.len()
    }

    /// Leases expired so far.
    pub fn expired(&self) -> u64 {
        self.expired
    }

    /// Returns expired leases' episodes to their phase's pool; returns how many leases expired.
    pub fn expire(&mut self, now: Instant) -> usize {
        let gone: Vec<u64> =
            self.leases.iter().filter(|(_, l)| l.deadline <= now).map(|(&id, _)| id).collect();
        for id in &gone {
            if let Some(l) = self.leases.remove(id) {
                tracing::warn!(lease = id, actor = %l.actor, episodes = l.episodes.len(), "lease expired; episodes go back to the pool");
                if let Some(p) = self.phases.get_mut(l.phase as usize)
                    && l.phase as usize == self.current
                {
                    for e in l.episodes.into_iter().rev() {
                        p.pool.push_front(e);
                    }
                }
                self.closed.insert(*id, false);
                self.expired += 1;
            }
        }
        self.requests.retain(|_, id| !self.closed.contains_key(id));
        gone.len()
    }

    /// Extends the deadlines of `actor`'s open leases among `ids`; returns those extended.
    pub fn renew(&mut self, actor: &str, ids: &[u64], now: Instant) -> Vec<u64> {
        self.expire(now);
        let timeout = Duration::from_secs_f64(self.cfg.lease_timeout_s);
        ids.iter()
            .copied()
            .filter(|id| match self.leases.get_mut(id) {
                Some(l) if l.actor == actor => {
                    l.deadline = now + timeout;
                    true
                }
                _ => false,
            })
            .collect()
    }

    /// Answers a lease request, given the learner's total updates; a retried `(actor,
    /// request_id)` gets the lease it got before while that lease is open. An empty pool
    /// refills with the next pass here too while the phase's updates are owed (as
    /// [`Self::phase_done`] does), so that an actor asking after a pass's last episodes went
    /// out gets work at once instead of waiting for the learner's next look.
    pub fn lease(
        &mut self,
        actor: &str,
        request_id: u64,
        max: u32,
        updates: u64,
        now: Instant,
    ) -> LeaseAnswer {
        self.expire(now);
        if self.finished {
            return LeaseAnswer::Finished;
        }
        if let Some(id) = self.requests.get(&(actor.to_string(), request_id))
            && let Some(l) = self.leases.get(id)
        {
            return LeaseAnswer::Granted(Granted {
                id: *id,
                phase: l.phase,
                dataset: self.phases[l.phase as usize].cfg.dataset.clone(),
                episodes: l.episodes.clone(),
                timeout: l.deadline.saturating_duration_since(now),
            });
        }
        let max = max.clamp(1, self.cfg.lease_episodes) as usize;
        self.refill_if_owed(updates);
        let p = &mut self.phases[self.current];
        if p.pool.is_empty() {
            return LeaseAnswer::Wait;
        }
        let n = max.min(p.pool.len());
        let episodes: Vec<u32> = p.pool.drain(..n).collect();
        let id = self.next_lease;
        self.next_lease += 1;
        let timeout = Duration::from_secs_f64(self.cfg.lease_timeout_s);
        self.leases.insert(
            id,
            LeaseState {
                actor: actor.to_string(),
                phase: self.current as u32,
                episodes: episodes.clone(),
                deadline: now + timeout,
            },
        );
        self.requests.insert((actor.to_string(), request_id), id);
        LeaseAnswer::Granted(Granted {
            id,
            phase: self.current as u32,
            dataset: p.cfg.dataset.clone(),
            episodes,
            timeout,
        })
    }

    /// Records a completed lease with the returns of its policy-driven episodes (not its
    /// demonstrations).
    pub fn complete(
        &mut self,
        actor: &str,
        lease: u64,
        returns: &[f64],
        now: Instant,
    ) -> Completion {
        self.expire(now);
        if let Some(&counted) = self.closed.get(&lease) {
            return if counted { Completion::Duplicate } else { Completion::Expired };
        }
        match self.leases.get(&lease) {
            None => return Completion::Unknown,
            Some(l) if l.actor != actor => return Completion::NotYours,
            Some(_) => {}
        }
        let Some(l) = self.leases.remove(&lease) else { return Completion::Unknown };
        self.closed.insert(lease, true);
        self.requests.retain(|_, id| *id != lease);
        if let Some(p) = self.phases.get_mut(l.phase as usize) {
            p.completed += l.episodes.len() as u64;
            p.return_sum += returns.iter().sum::<f64>();
            p.returns += returns.len() as u64;
        }
        Completion::Counted
    }

    /// Whether the current phase may end, given the learner's total updates; refills the
    /// pool with further passes when it runs empty while updates are still owed, without
    /// waiting for the leases still out: a pass's last episodes (the longest ones, or an
    /// actor's behind a slow link) must not idle every other environment until they are
    /// completed. An episode may then be in two leases at once, driven by two actors.
    pub fn phase_done(&mut self, updates: u64) -> bool {
        if self.finished {
            return false;
        }
        let updates_done = self.refill_if_owed(updates);
        let p = &self.phases[self.current];
        let required = p.episodes.len() as u64 * u64::from(p.cfg.passes);
        p.completed >= required && updates_done
    }

    /// Refills the current phase's empty pool with a further pass while its update budget is
    /// not made at `updates`; returns whether it is made.
    fn refill_if_owed(&mut self, updates: u64) -> bool {
        let p = &self.phases[self.current];
        let updates_done = updates.saturating_sub(p.updates_at_start) >= p.cfg.updates;
        if !updates_done && p.pool.is_empty() {
            let c = self.current;
            self.fill_pool(c);
        }
        updates_done
    }

    /// Ends the current phase at `updates`; moves to the next or finishes. Leases of the old
    /// phase stay valid (their completions are counted to it) but its pool is dropped.
    pub fn advance(&mut self, updates: u64) {
        let c = self.current;
        self.phases[c].updates_at_end = Some(updates);
        self.phases[c].pool.clear();
        if c + 1 < self.phases.len() {
            self.current = c + 1;
            self.phases[c + 1].updates_at_start = updates;
            self.fill_pool(c + 1);
        } else {
            self.finished = true;
        }
    }

    /// Progress of every phase.
    pub fn progress(&self, updates: u64) -> Vec<PhaseProgress> {
        self.phases
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let upd = match (i.cmp(&self.current), p.updates_at_end) {
                    (_, Some(end)) => end - p.updates_at_start,
                    (std::cmp::Ordering::Equal, None) => updates.saturating_sub(p.updates_at_start),
                    _ => 0,
                };
                PhaseProgress {
                    phase: i as u32,
                    dataset: p.cfg.dataset.clone(),
                    episodes: p.episodes.len() as u64,
                    required: p.episodes.len() as u64 * u64::from(p.cfg.passes),
                    completed: p.completed,
                    updates: upd,
                    update_budget: p.cfg.updates,
                    mean_return: if p.returns > 0 { p.return_sum / p.returns as f64 } else { 0.0 },
                }
            })
            .collect()
    }
}

/// What a coordinator must remember across a learner restart (saved in training
/// checkpoints): phase progress and pools, open leases, the answers to retried requests.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CoordinatorState {
    /// The datasets of the phases (a resumed run must have the same curriculum).
    pub datasets: Vec<String>,
    current: usize,
    finished: bool,
    next_lease: u64,
    phases: Vec<PhaseState>,
    leases: Vec<SavedLease>,
    closed: Vec<(u64, bool)>,
    requests: Vec<(String, u64, u64)>,
    actors: Vec<(String, u32)>,
    expired: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct PhaseState {
    pool: Vec<u32>,
    completed: u64,
    return_sum: f64,
    returns: u64,
    updates_at_start: u64,
    updates_at_end: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct SavedLease {
    id: u64,
    actor: String,
    phase: u32,
    episodes: Vec<u32>,
}

impl Coordinator {
    /// The state to save.
    pub fn state(&self) -> CoordinatorState {
        let mut leases: Vec<SavedLease> = self
            .leases
            .iter()
            .map(|(&id, l)| SavedLease {
                id,
                actor: l.actor.clone(),
                phase: l.phase,
                episodes: l.episodes.clone(),
            })
            .collect();
        leases.sort_by_key(|l| l.id);
        let mut closed: Vec<(u64, bool)> = self.closed.iter().map(|(&k, &v)| (k, v)).collect();
        closed.sort_unstable();
        let mut requests: Vec<(String, u64, u64)> =
            self.requests.iter().map(|((a, r), &id)| (a.clone(), *r, id)).collect();
        requests.sort();
        let mut actors: Vec<(String, u32)> =
            self.actors.iter().map(|(a, &i)| (a.clone(), i)).collect();
        actors.sort_by_key(|a| a.1);
        CoordinatorState {
            datasets: self.phases.iter().map(|p| p.cfg.dataset.clone()).collect(),
            current: self.current,
            finished: self.finished,
            next_lease: self.next_lease,
            phases: self
                .phases
                .iter()
                .map(|p| PhaseState {
                    pool: p.pool.iter().copied().collect(),
                    completed: p.completed,
                    return_sum: p.return_sum,
                    returns: p.returns,
                    updates_at_start: p.updates_at_start,
                    updates_at_end: p.updates_at_end,
                })
                .collect(),
            leases,
            closed,
            requests,
            actors,
            expired: self.expired,
        }
    }

    /// Continues from a saved state. Its leases stay open with a fresh timeout from `now`
    /// (their actors may still be driving them). The curriculum must have the same datasets
    /// in the same order.
    pub fn restore(&mut self, s: CoordinatorState, now: Instant) -> Result<()> {
        let mine: Vec<String> = self.phases.iter().map(|p| p.cfg.dataset.clone()).collect();
        if s.datasets != mine || s.phases.len() != self.phases.len() {
            return Err(Error::invalid(
                "curriculum",
                format!(
                    "the checkpoint's curriculum has phases {:?}, this learner's {mine:?}",
                    s.datasets
                ),
            ));
        }
        if s.current >= self.phases.len() {
            return Err(Error::invalid(
                "curriculum",
                format!("saved phase {} out of range", s.current),
            ));
        }
        for (p, saved) in self.phases.iter_mut().zip(s.phases) {
            p.pool = saved.pool.into();
            p.completed = saved.completed;
            p.return_sum = saved.return_sum;
            p.returns = saved.returns;
            p.updates_at_start = saved.updates_at_start;
            p.updates_at_end = saved.updates_at_end;
        }
        let timeout = Duration::from_secs_f64(self.cfg.lease_timeout_s);
        self.leases = s
            .leases
            .into_iter()
            .map(|l| {
                let state = LeaseState {
                    actor: l.actor,
                    phase: l.phase,
                    episodes: l.episodes,
                    deadline: now + timeout,
                };
                (l.id, state)
            })
            .collect();
        self.current = s.current;
        self.finished = s.finished;
        self.next_lease = s.next_lease;
        self.closed = s.closed.into_iter().collect();
        self.requests = s.requests.into_iter().map(|(a, r, id)| ((a, r), id)).collect();
        self.actors = s.actors.into_iter().collect();
        self.expired = s.expired;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(updates: u64) -> CurriculumConfig {
        CurriculumConfig {
            phases: vec![
                PhaseConfig {
                    dataset: "default@train".into(),
                    passes: 1,
                    updates,
                    max_episodes: None,
                },
                PhaseConfig {
                    dataset: "default".into(),
                    passes: 2,
                    updates: 0,
                    max_episodes: Some(2),
                },
            ],
            lease_episodes: 2,
            lease_timeout_s: 10.0,
            ..CurriculumConfig::default()
        }
    }

    fn granted(a: LeaseAnswer) -> Granted {
        match a {
            LeaseAnswer::Granted(g) => g,
            other => panic!("expected a lease, got {other:?}"),
        }
    }

    #[test]
    fn leases_cover_the_phase_then_the_curriculum_advances() {
        let t0 = Instant::now();
        let mut c = Coordinator::new(cfg(5), vec![vec![1, 2, 3], vec![7, 8, 9]]).unwrap();
        assert_eq!(c.register("a"), 0);
        assert_eq!(c.register("b"), 1);
        assert_eq!(c.register("a"), 0, "registering again keeps the index");
        let l1 = granted(c.lease("a", 1, 8, 0, t0));
        assert_eq!(l1.episodes, vec![1, 2], "at most lease_episodes");
        // A retried request returns the same lease.
        assert_eq!(granted(c.lease("a", 1, 8, 0, t0)), l1);
        let l2 = granted(c.lease("b", 1, 8, 0, t0));
        assert_eq!(l2.episodes, vec![3]);
        // The pass is out and the budget made: nothing more until the phase moves on.
        assert_eq!(c.lease("b", 2, 8, 5, t0), LeaseAnswer::Wait);
        assert_eq!(c.complete("b", l1.id, &[1.0, 3.0], t0), Completion::NotYours);
        assert_eq!(c.complete("a", l1.id, &[1.0, 3.0], t0), Completion::Counted);
        assert_eq!(c.complete("a", l1.id, &[1.0, 3.0], t0), Completion::Duplicate);
        assert_eq!(c.complete("b", l2.id, &[2.0], t0), Completion::Counted);
        assert_eq!(c.complete("a", 999, &[], t0), Completion::Unknown);
        // Episodes done, updates owed: not done, and another pass is offered.
        assert!(!c.phase_done(3));
        assert_eq!(granted(c.lease("a", 2, 8, 3, t0)).episodes, vec![1, 2]);
        assert!(c.phase_done(5));
        let p = &c.progress(5)[0];
        assert_eq!((p.completed, p.required, p.updates), (3, 3, 5));
        assert!((p.mean_return - 2.0).abs() < 1e-12);
        c.advance(5);
        assert_eq!(c.phase(), 1);
        // Phase 1: two episodes (max_episodes), two passes.
        let l = granted(c.lease("a", 3, 8, 5, t0));
        assert_eq!((l.phase, l.episodes.clone()), (1, vec![7, 8]));
        let l2 = granted(c.lease("b", 3, 8, 5, t0));
        assert_eq!(l2.episodes, vec![7, 8]);
        c.complete("a", l.id, &[0.0, 0.0], t0);
        c.complete("b", l2.id, &[0.0, 0.0], t0);
        assert!(c.phase_done(5));
        c.advance(5);
        assert!(c.finished());
        assert_eq!(c.lease("a", 9, 8, 5, t0), LeaseAnswer::Finished);
    }

    #[test]
    fn the_next_pass_is_offered_while_the_last_leases_are_still_out() {
        let t0 = Instant::now();
        let mut c = Coordinator::new(cfg(5), vec![vec![1, 2, 3], vec![7]]).unwrap();
        let far = granted(c.lease("far", 1, 8, 0, t0));
        let near = granted(c.lease("near", 1, 8, 0, t0));
        assert_eq!((far.episodes.len(), near.episodes.len()), (2, 1));
        assert_eq!(c.complete("near", near.id, &[1.0], t0), Completion::Counted);
        // The far actor's lease is still out; updates are owed: the next pass is in the pool
        // at once, not after the far actor's completion comes back.
        assert!(!c.phase_done(1));
        let again = granted(c.lease("near", 2, 8, 1, t0));
        assert_eq!(again.episodes, vec![1, 2]);
        // Both passes complete; the phase ends once its updates are made too.
        c.complete("far", far.id, &[2.0, 3.0], t0);
        c.complete("near", again.id, &[2.0, 3.0], t0);
        assert!(!c.phase_done(4));
        assert!(c.phase_done(5));
        assert_eq!(c.progress(5)[0].completed, 5);
    }

    #[test]
    fn an_actor_asking_after_a_pass_went_out_gets_the_next_pass_at_once() {
        let t0 = Instant::now();
        let mut c = Coordinator::new(cfg(5), vec![vec![1, 2, 3], vec![7]]).unwrap();
        assert_eq!(granted(c.lease("a", 1, 8, 0, t0)).episodes, vec![1, 2]);
        assert_eq!(granted(c.lease("b", 1, 8, 0, t0)).episodes, vec![3]);
        // The pool is empty and no `phase_done` ran since: updates are owed, so the request
        // itself refills the pool (an actor must not sit out a retry interval).
        assert_eq!(granted(c.lease("b", 2, 8, 2, t0)).episodes, vec![1, 2]);
        assert_eq!(granted(c.lease("a", 2, 8, 2, t0)).episodes, vec![3]);
        // Once the budget is made, an empty pool stays empty: the phase ends with the
        // episodes out.
        assert_eq!(c.lease("a", 3, 8, 5, t0), LeaseAnswer::Wait);
        assert_eq!(c.phase(), 0);
    }

    #[test]
    fn an_expired_lease_returns_its_episodes_and_is_not_counted() {
        let t0 = Instant::now();
        let mut c = Coordinator::new(cfg(0), vec![vec![1, 2], vec![3]]).unwrap();
        let l = granted(c.lease("a", 1, 2, 0, t0));
        assert_eq!(c.lease("b", 1, 2, 0, t0), LeaseAnswer::Wait);
        let later = t0 + Duration::from_secs(11);
        let again = granted(c.lease("b", 2, 2, 0, later));
        assert_eq!(again.episodes, vec![1, 2], "the expired lease's episodes are handed out again");
        assert_eq!(c.expired(), 1);
        assert_eq!(c.complete("a", l.id, &[5.0, 5.0], later), Completion::Expired);
        assert_eq!(c.progress(0)[0].completed, 0);
        assert_eq!(c.complete("b", again.id, &[1.0, 1.0], later), Completion::Counted);
        assert!(c.phase_done(0));
    }

    #[test]
    fn renewed_leases_outlive_their_timeout() {
        let t0 = Instant::now();
        let mut c = Coordinator::new(cfg(0), vec![vec![1, 2, 3], vec![3]]).unwrap();
        let l = granted(c.lease("a", 1, 2, 0, t0));
        let other = granted(c.lease("b", 1, 2, 0, t0));
        let t1 = t0 + Duration::from_secs(8);
        assert_eq!(c.renew("a", &[l.id, other.id, 77], t1), vec![l.id], "only a's own open lease");
        let t2 = t0 + Duration::from_secs(15);
        assert_eq!(c.renew("a", &[l.id], t2), vec![l.id]);
        assert_eq!(c.expired(), 1, "b's lease expired, a's did not");
        assert_eq!(c.complete("a", l.id, &[0.0, 0.0], t2), Completion::Counted);
    }

    #[test]
    fn a_restored_coordinator_continues_the_saved_one() {
        let t0 = Instant::now();
        let mut c = Coordinator::new(cfg(5), vec![vec![1, 2, 3], vec![7, 8, 9]]).unwrap();
        c.register("a");
        c.register("b");
        let l1 = granted(c.lease("a", 1, 2, 0, t0));
        let l2 = granted(c.lease("b", 1, 8, 0, t0));
        c.complete("a", l1.id, &[4.0], t0);
        let saved = c.state();
        let json = serde_json::to_string(&saved).unwrap();
        let mut r = Coordinator::new(cfg(5), vec![vec![1, 2, 3], vec![7, 8, 9]]).unwrap();
        r.restore(serde_json::from_str(&json).unwrap(), t0).unwrap();
        assert_eq!(r.state(), saved);
        // The open lease is still b's, a retried request gets it again, the next id follows.
        assert_eq!(
            granted(r.lease("b", 1, 8, 0, t0)),
            Granted { timeout: r_timeout(&r), ..l2.clone() }
        );
        assert_eq!(r.complete("a", l2.id, &[1.0], t0), Completion::NotYours);
        assert_eq!(r.complete("b", l2.id, &[2.0], t0), Completion::Counted);
        assert_eq!(r.complete("a", l1.id, &[4.0], t0), Completion::Duplicate);
        assert!(r.phase_done(5));
        assert!((r.progress(5)[0].mean_return - 3.0).abs() < 1e-12);
        // Another curriculum is refused.
        let mut other = Coordinator::new(cfg(5), vec![vec![1], vec![2]]).unwrap();
        let mut wrong = saved.clone();
        wrong.datasets[1] = "us-101:0805-0820".into();
        let e = other.restore(wrong, t0).unwrap_err();
        assert!(e.to_string().contains("the checkpoint's curriculum has phases"), "{e}");
    }

    fn r_timeout(c: &Coordinator) -> Duration {
        Duration::from_secs_f64(c.config().lease_timeout_s)
    }

    #[test]
    fn bad_curricula_are_refused() {
        let mut bad = cfg(0);
        bad.phases[0].passes = 0;
        assert!(
            Coordinator::new(bad, vec![vec![1], vec![1]])
                .unwrap_err()
                .to_string()
                .contains("passes")
        );
        assert!(
            Coordinator::new(cfg(0), vec![vec![], vec![1]])
                .unwrap_err()
                .to_string()
                .contains("no episodes")
        );
        let mut bad = cfg(0);
        bad.phases[0].dataset = "nowhere:1".into();
        assert!(bad.validate().is_err());
    }

    #[test]
    fn a_cap_of_zero_episodes_is_no_cap() {
        let mut c = cfg(0);
        c.phases[1].max_episodes = Some(0);
        let json = serde_json::to_string(&c).unwrap();
        let back: CurriculumConfig = serde_json::from_str(&json).unwrap();
        let co = Coordinator::new(back, vec![vec![1, 2], vec![4, 5, 6]]).unwrap();
        assert_eq!(co.phases[1].episodes, [4, 5, 6], "every episode of the phase");
        c.phases[1].max_episodes = Some(2);
        let co = Coordinator::new(c, vec![vec![1, 2], vec![4, 5, 6]]).unwrap();
        assert_eq!(co.phases[1].episodes, [4, 5]);
    }
}
