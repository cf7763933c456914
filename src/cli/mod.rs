//! Command-line interface: clap types and the dispatch to the library crates.

mod data;
mod demo;
mod replay;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// PMP-DRL: predictive maneuver planning with deep reinforcement learning on NGSIM.
#[derive(Debug, Parser)]
#[command(name = "pmp", version, about, propagate_version = true)]
struct Cli {
    /// Log filter (tracing's EnvFilter syntax), e.g. `info` or `pmp_common=debug`.
    #[arg(long, global = true, env = "PMP_LOG", default_value = "warn")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// NGSIM data: inspect, synthesize, label.
    #[command(subcommand)]
    Data(data::DataCommand),
    /// Report the linked libtorch and check that it computes.
    Doctor,
    /// Train a model: `pmp train predictor|imitation …` (see `pmp train --help`).
    #[command(disable_help_flag = true)]
    Train {
        /// Arguments passed on to the training command.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// Evaluate a model: `pmp eval predictor …` (see `pmp eval --help`).
    #[command(disable_help_flag = true)]
    Eval {
        /// Arguments passed on to the evaluation command.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// Predictor → imitation → DDQN → evaluation on one window (see `pmp pipeline --help`).
    #[command(disable_help_flag = true)]
    Pipeline {
        /// Arguments passed on to the pipeline.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// Single-process DDQN training: actor, replay and learner threads joined by in-memory
    /// channels (see `pmp local --help`).
    #[command(disable_help_flag = true)]
    Local {
        /// Arguments passed on to the trainer.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// The main job on the embedded default data (what `make run` runs).
    Demo(demo::DemoArgs),
    /// Run the replay server (`pmp.v1.Replay`).
    Replay(replay::ReplayArgs),
}

/// Parses the command line, runs the command, and maps errors to a message and exit code 1.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_new(&cli.log)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    let result = match cli.command {
        Command::Data(cmd) => data::run(cmd),
        Command::Doctor
        | Command::Train { .. }
        | Command::Eval { .. }
        | Command::Local { .. }
        | Command::Pipeline { .. } => torch_command(),
        Command::Demo(args) => demo::run(args),
        Command::Replay(args) => replay::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Runs this invocation's subcommand in `pmp-torch`, the sibling executable that links
/// libtorch, with the same arguments and exit status.
pub fn torch_command() -> anyhow::Result<()> {
    let status = torch_process(std::env::args_os().skip(1))?.status()?;
    if status.success() { Ok(()) } else { std::process::exit(status.code().unwrap_or(1)) }
}

/// A command for `pmp-torch` (next to the running `pmp`, else on `PATH`) with `args`.
pub fn torch_process<I, S>(args: I) -> anyhow::Result<std::process::Command>
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    let sibling = std::env::current_exe()?.with_file_name("pmp-torch");
    let exe = if sibling.exists() { sibling } else { std::path::PathBuf::from("pmp-torch") };
    let mut cmd = std::process::Command::new(exe);
    cmd.args(args);
    Ok(cmd)
}
