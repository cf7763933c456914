//! The arguments of the commands that run neural networks (`pmp-torch` runs them): defined
//! here, beside the plain commands, so that `pmp` parses and documents every command itself,
//! and without libtorch, so that `pmp` does not link it.

mod data;
mod ddqn;
mod evaluate;
mod pipeline;
mod render;
mod reproduce;
mod serve;
mod train;

use clap::Subcommand;

pub use data::{DataArgs, SourceArgs};
pub use ddqn::DdqnArgs;
pub use evaluate::EvaluateArgs;
pub use pipeline::PipelineArgs;
pub use render::{PolicyKind, RenderArgs};
pub use reproduce::ReproduceArgs;
pub use serve::{ActorArgs, LearnerArgs, TlsArgs};
pub use train::{
    EPSILON_DECAY_STEPS, EvalEncoderArgs, EvalPredictorArgs, ImitationArgs, LocalArgs, MIN_REPLAY,
    PredictorArgs, TrainCommand,
};

/// The subcommands of `pmp` that run in `pmp-torch`.
#[derive(Debug, Subcommand)]
pub enum TorchCommand {
    /// Report the linked libtorch and check that it computes.
    Doctor,
    /// Train a model.
    #[command(subcommand)]
    Train(TrainCommand),
    /// Evaluate a model.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Evaluate one policy on every episode of a window: the paper's metrics with bootstrap
    /// confidence intervals.
    Evaluate(evaluate::EvaluateArgs),
    /// Run the learner service (`pmp.v1.Learner`).
    Learner(serve::LearnerArgs),
    /// Run an actor.
    Actor(serve::ActorArgs),
    /// Predictor → imitation → DDQN → evaluation on one window (what `make run` trains).
    Pipeline(pipeline::PipelineArgs),
    /// The paper's whole study: predictor, imitation P/PP/PMP, the DDQN curriculum over
    /// several seeds, every baseline, and a report in the paper's layout.
    Reproduce(reproduce::ReproduceArgs),
    /// Draw one vehicle's episode under a policy: a bird's-eye GIF, or one frame as a PNG.
    Render(render::RenderArgs),
}

/// `pmp eval …`.
#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// RMSE at 1, 2 and 3 s of the MNN and of constant velocity, side by side.
    Predictor(EvalPredictorArgs),
    /// Linear probe of an imitation network's encoder (the DDQN's frozen state encoder): how
    /// well its embedding reads the decisions, the lane offset, the speed and the gap ahead
    /// on held-out vehicles, against an untrained encoder of the same shape.
    Encoder(EvalEncoderArgs),
}
