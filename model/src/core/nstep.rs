//! n-step windows: each environment's last (up to n) steps, whose transitions wait for
//! `s_{t+n}`.

use std::collections::VecDeque;

use super::buffer::Item;

/// One step waiting in a window.
#[derive(Debug)]
struct Pending {
    embedding: Box<[f32]>,
    action: u8,
    reward: f32,
    /// Whether cruise sub-sampling keeps the transition that starts here.
    keep: bool,
}

/// One environment's last (up to n) steps. A transition gets reward `Σ_{k<n} γ^k r_{t+k}` and
/// `s′ = s_{t+n}`, bootstrapped by the learner with `γⁿ`. How an episode ends decides the
/// rest:
///
/// - a **terminal** state ([`NStepWindow::finish_terminal`]): every waiting transition ends
///   with the rewards it has and `done` (no bootstrap);
/// - a **truncation** (the recording ended: a time limit, not a terminal state,
///   [`NStepWindow::finish_truncated`]): the oldest waiting transition, whose n steps are
///   complete, bootstraps from the final state; the younger ones, whose window the end cut
///   short, would need `γᵏ` with `k < n`, which a transition does not carry, and are dropped
///   (n − 1 per episode; none for n = 1). No truncated transition is ever marked `done`.
#[derive(Debug)]
pub struct NStepWindow {
    n: usize,
    gamma: f64,
    steps: VecDeque<Pending>,
}

impl NStepWindow {
    /// An empty window of `n` steps (at least 1) discounted by `gamma`.
    pub fn new(n: usize, gamma: f64) -> Self {
        NStepWindow { n: n.max(1), gamma, steps: VecDeque::with_capacity(n.max(1) + 1) }
    }

    /// Steps waiting.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether no step waits.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// `Σ_k γ^k r_k` from the front.
    fn discounted(&self) -> f32 {
        let mut sum = 0.0f64;
        for p in self.steps.iter().rev() {
            sum = f64::from(p.reward) + self.gamma * sum;
        }
        sum as f32
    }

    /// Called with the embedding of the state about to be acted on: completes the oldest
    /// step's transition when the window is full (`None` when it is not, or when cruise
    /// sub-sampling dropped it).
    pub fn observe(&mut self, s: &[f32]) -> Option<Item> {
        if self.steps.len() < self.n {
            return None;
        }
        let reward = self.discounted();
        let p = self.steps.pop_front()?;
        p.keep.then(|| Item {
            embedding: p.embedding,
            action: p.action,
            reward,
            next_embedding: s.into(),
            done: false,
        })
    }

    /// Records the step just taken from state `s`.
    pub fn push(&mut self, s: &[f32], action: u8, reward: f32, keep: bool) {
        self.steps.push_back(Pending { embedding: s.into(), action, reward, keep });
    }

    /// The episode reached a terminal state: every waiting transition ends with the rewards it
    /// has and `done` (`s′` is unused under `done` and set to `s`).
    pub fn finish_terminal(&mut self, out: &mut Vec<Item>) {
        while !self.steps.is_empty() {
            let reward = self.discounted();
            if let Some(p) = self.steps.pop_front()
                && p.keep
            {
                let next = p.embedding.clone();
                out.push(Item {
                    embedding: p.embedding,
                    action: p.action,
                    reward,
                    next_embedding: next,
                    done: true,
                });
            }
        }
    }

    /// The episode was truncated in state `s_final` (the data ended): the transition whose n
    /// steps are complete bootstraps from it, the shorter ones are dropped; returns how many
    /// were dropped.
    pub fn finish_truncated(&mut self, s_final: &[f32], out: &mut Vec<Item>) -> usize {
        if let Some(item) = self.observe(s_final) {
            out.push(item);
        }
        let dropped = self.steps.iter().filter(|p| p.keep).count();
        self.steps.clear();
        dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(i: usize) -> Vec<f32> {
        vec![i as f32; 2]
    }

    #[test]
    fn windows_discount_and_skip_what_cruise_subsampling_drops() {
        let mut w = NStepWindow::new(3, 0.5);
        let mut emitted = Vec::new();
        for t in 0..4usize {
            if let Some(item) = w.observe(&s(t)) {
                emitted.push(item);
            }
            // Step 1 is dropped by cruise sub-sampling; its reward still counts for step 0.
            w.push(&s(t), t as u8, (t + 1) as f32, t != 1);
        }
        // s3 completed step 0: r = 1 + 0.5·2 + 0.25·3, s′ = s3.
        assert_eq!(emitted.len(), 1);
        assert_eq!((emitted[0].action, emitted[0].reward, emitted[0].done), (0, 2.75, false));
        assert_eq!(&*emitted[0].next_embedding, &s(3)[..]);
        // A terminal after step 3: step 1 is dropped, steps 2 and 3 end with what they have.
        let mut rest = Vec::new();
        w.finish_terminal(&mut rest);
        let got: Vec<(u8, f32, bool)> = rest.iter().map(|i| (i.action, i.reward, i.done)).collect();
        assert_eq!(got, vec![(2, 3.0 + 0.5 * 4.0, true), (3, 4.0, true)]);
        assert!(w.is_empty());
        // n = 1 is the one-step transition.
        let mut w = NStepWindow::new(1, 0.9);
        assert!(w.observe(&s(0)).is_none());
        w.push(&s(0), 5, -1.5, true);
        let it = w.observe(&s(1)).unwrap();
        assert_eq!((it.action, it.reward, &*it.next_embedding), (5, -1.5, &s(1)[..]));
    }

    #[test]
    fn a_truncated_episode_bootstraps_from_its_final_state_and_is_never_done() {
        // Steps 0..5 of an episode whose recording ends in state s5.
        let mut w = NStepWindow::new(3, 0.5);
        let mut out = Vec::new();
        for t in 0..5usize {
            out.extend(w.observe(&s(t)));
            w.push(&s(t), t as u8, 1.0, true);
        }
        // Steps 0 and 1 completed by s3 and s4; steps 2, 3, 4 wait.
        assert_eq!(out.len(), 2);
        let dropped = w.finish_truncated(&s(5), &mut out);
        // Step 2's three steps are complete: it bootstraps from s5. Steps 3 and 4 are dropped.
        assert_eq!(dropped, 2);
        assert_eq!(out.len(), 3);
        assert!(out.iter().all(|i| !i.done), "a truncation marked a transition done");
        assert_eq!((out[2].action, out[2].reward), (2, 1.75));
        assert_eq!(&*out[2].next_embedding, &s(5)[..]);
        assert!(w.is_empty());
        // With n = 1 nothing is dropped: the last step bootstraps from the final state.
        let mut w = NStepWindow::new(1, 0.9);
        let mut out = Vec::new();
        w.push(&s(0), 1, 2.0, true);
        assert_eq!(w.finish_truncated(&s(1), &mut out), 0);
        assert_eq!(out.len(), 1);
        assert!(!out[0].done);
        assert_eq!(&*out[0].next_embedding, &s(1)[..]);
    }
}
