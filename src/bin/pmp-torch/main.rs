//! `pmp-torch`: the subcommands of `pmp` that run neural networks on libtorch.
//!
//! `pmp` itself does not link libtorch, whose start-up (hundreds of milliseconds of operator
//! registration) would otherwise tax every data command and the replay server; it hands these
//! subcommands to this sibling executable with the same arguments.

#[path = "../../ddqn_args.rs"]
mod ddqn_args;
mod evaluate;
mod pipeline;
mod policies;
mod progress;
mod render;
mod report;
mod reproduce;
mod serve;
mod train;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// PMP-DRL commands that need libtorch (normally started through `pmp`).
#[derive(Debug, Parser)]
#[command(name = "pmp", version)]
struct Cli {
    /// Log filter (tracing's EnvFilter syntax), e.g. `info` or `pmp_learner=debug`.
    #[arg(long, global = true, env = "PMP_LOG", default_value = "warn")]
    log: String,
    /// libtorch intra-op threads of the main thread (the trainers set their own per thread).
    /// One is fastest on small networks and on a busy machine.
    #[arg(long, global = true, env = "PMP_TORCH_THREADS", default_value_t = 1)]
    torch_threads: i32,
    /// This client's bearer token: a file whose first line is the token (or `ROLE TOKEN`),
    /// sent on every call to servers started with --auth-tokens. A file, never the token
    /// itself, so that `ps` does not show it.
    #[arg(long, global = true, env = "PMP_TOKEN_FILE")]
    token_file: Option<std::path::PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Report the linked libtorch and check that it computes.
    Doctor,
    /// Train a model.
    #[command(subcommand)]
    Train(train::TrainCommand),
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

#[derive(Debug, Subcommand)]
enum EvalCommand {
    /// RMSE at 1, 2 and 3 s of the MNN and of constant velocity, side by side.
    Predictor(train::EvalPredictorArgs),
    /// Linear probe of an imitation network's encoder (the DDQN's frozen state encoder): how
    /// well its embedding reads the decisions, the lane offset, the speed and the gap ahead
    /// on held-out vehicles, against an untrained encoder of the same shape.
    Encoder(train::EvalEncoderArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_new(&cli.log)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    tch::set_num_threads(cli.torch_threads.max(1));
    if let Some(p) = &cli.token_file
        && let Err(e) = pmp_proto::auth::set_client_token_file(p)
    {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Doctor => doctor(),
        Command::Train(train::TrainCommand::Predictor(a)) => train::train_predictor(&a).map(drop),
        Command::Train(train::TrainCommand::Imitation(a)) => train::train_imitation(&a).map(drop),
        Command::Train(train::TrainCommand::Ddqn(a)) => train::run_local(&a).map(drop),
        Command::Evaluate(a) => evaluate::run(&a),
        Command::Learner(a) => serve::learner(a),
        Command::Actor(a) => serve::actor(a),
        Command::Eval(EvalCommand::Predictor(a)) => train::eval_predictor(&a),
        Command::Eval(EvalCommand::Encoder(a)) => train::eval_encoder(&a),
        Command::Pipeline(a) => pipeline::run(&a),
        Command::Render(a) => render::run(&a),
        Command::Reproduce(a) => reproduce::run(&a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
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
