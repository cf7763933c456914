//! The actor–learner core: what every actor and every learner of PMP-DRL runs, whether joined
//! by gRPC (the `actor` and `learner` services with the replay server between them) or by
//! channels (the in-process trainer).
//!
//! - [`rollout`]: the actor step. Environment slots driven by the Q network in one batched
//!   forward pass, ε-greedy on one schedule over all actors' environment steps, cruise
//!   sub-sampling, n-step windows ([`nstep`]), and the end of an episode: a truncation (the
//!   recording ended) bootstraps from the final state, only a terminal is `done`.
//! - [`buffer`]: the in-process trainer's replay buffer (FIFO, uniform sampling) and
//!   [`Item`], the transition both paths carry (states as encoder embeddings).
//! - [`learner`]: the learner step. One DDQN update and the cadence of what follows it
//!   (publish, checkpoint, loss window), and skipping a batch whose loss is not finite.
//! - [`settings`]: what an actor must share with its learner.

pub mod buffer;
pub mod learner;
pub mod nstep;
pub mod rollout;
pub mod settings;
#[cfg(test)]
mod test_support;

pub use buffer::{Item, ReplayTable};
pub use learner::{Cadence, LearnerStep, LossWindow, StepOutcome, Stepped};
pub use nstep::NStepWindow;
pub use rollout::{EpisodeEnd, Rollout, RolloutConfig, StepOutput};
pub use settings::{ActorSettings, actor_seed};
