//! The commands of `pmp` that run neural networks on libtorch: training, evaluation, the
//! learner and actor services, the study (`reproduce`) with its report, and rendering. Their
//! arguments are defined in `pmp-cli` (`pmp_cli::args`), which `pmp` parses without linking
//! libtorch; `pmp` hands them to its sibling executable `pmp-torch`, whose `main` is [`main`].
//!
//! The rooms: `train` (predictor, imitation, the in-process DDQN, `pmp eval`), `serve`
//! (learner and actor services), `evaluate` and `policies` (one policy on every episode),
//! `pipeline` (what `make run` trains), `render` (episode pictures), `reproduce` (the study,
//! stage by stage) and `report` (its Markdown/HTML report and figures).

mod evaluate;
mod pipeline;
mod policies;
mod render;
mod report;
mod reproduce;
mod serve;
mod train;

use std::process::ExitCode;

use pmp_cli::args::{EvalCommand, TorchCommand, TrainCommand};

/// `pmp-torch`'s entry point: the whole `pmp` command line, every command run in this
/// process (the plain ones as `pmp` runs them).
pub fn main() -> ExitCode {
    pmp_cli::run(run)
}

/// Runs one command that needs libtorch, with `torch_threads` intra-op threads on this thread.
pub fn run(cmd: TorchCommand, torch_threads: i32) -> anyhow::Result<()> {
    tch::set_num_threads(torch_threads.max(1));
    match cmd {
        TorchCommand::Doctor => doctor(),
        TorchCommand::Train(TrainCommand::Predictor(a)) => train::train_predictor(&a).map(drop),
        TorchCommand::Train(TrainCommand::Imitation(a)) => train::train_imitation(&a).map(drop),
        TorchCommand::Train(TrainCommand::Ddqn(a)) => train::run_local(&a).map(drop),
        TorchCommand::Evaluate(a) => evaluate::run(&a),
        TorchCommand::Learner(a) => serve::learner(a),
        TorchCommand::Actor(a) => serve::actor(a),
        TorchCommand::Eval(EvalCommand::Predictor(a)) => train::eval_predictor(&a),
        TorchCommand::Eval(EvalCommand::Encoder(a)) => train::eval_encoder(&a),
        TorchCommand::Pipeline(a) => pipeline::run(&a),
        TorchCommand::Render(a) => render::run(&a),
        TorchCommand::Reproduce(a) => reproduce::run(&a),
    }
}

fn doctor() -> anyhow::Result<()> {
    let rt = pmp_model::torch::runtime();
    println!(
        "libtorch: ok (check value {}, {} threads, cuda: {})",
        rt.check_value, rt.threads, rt.cuda
    );
    anyhow::ensure!(rt.check_value == 204.0, "libtorch computed a wrong value");
    Ok(())
}
