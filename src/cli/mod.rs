//! Command-line interface: clap types and the dispatch to the library crates.

mod client;
mod data;
mod demo;
mod local;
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
    /// NGSIM data: inspect, synthesize, label.
    #[command(subcommand)]
    Data(data::DataCommand),
    /// Report the linked libtorch and check that it computes.
    Doctor,
    /// Train a model: `pmp train predictor|imitation|ddqn …` (see `pmp train --help`).
    #[command(disable_help_flag = true)]
    Train {
        /// Arguments passed on to the training command.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// Evaluate a model: `pmp eval predictor|encoder …` (see `pmp eval --help`).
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
    /// The paper's whole study from raw NGSIM files or the embedded synthetic default:
    /// tables, ablation, plots and a Markdown/HTML report (see `pmp reproduce --help`).
    #[command(disable_help_flag = true)]
    Reproduce {
        /// Arguments passed on to the study.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// Draw one vehicle's episode under a policy: a bird's-eye GIF, or one frame as a PNG
    /// (see `pmp render --help`).
    #[command(disable_help_flag = true)]
    Render {
        /// Arguments passed on to the render command.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// The distributed system on this machine: replay, learner and N actors as separate
    /// processes (see `pmp local --help`).
    Local(local::LocalArgs),
    /// Run the learner service (`pmp.v1.Learner`; see `pmp learner --help`).
    #[command(disable_help_flag = true)]
    Learner {
        /// Arguments passed on to the learner.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// Evaluate a policy with the paper's metrics and bootstrap CIs (see `pmp evaluate --help`).
    #[command(disable_help_flag = true)]
    Evaluate {
        /// Arguments passed on to the evaluation.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// Run an actor (see `pmp actor --help`).
    #[command(disable_help_flag = true)]
    Actor {
        /// Arguments passed on to the actor.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
    /// Check a server's gRPC health (exit status 0 when SERVING).
    Health(client::HealthArgs),
    /// The learner's training status.
    Status(client::StatusArgs),
    /// The learner's checkpoints: list, show, download, act.
    #[command(subcommand)]
    Checkpoints(client::CheckpointsCommand),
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
    if let Some(p) = &cli.token_file
        && let Err(e) = pmp_proto::auth::set_client_token_file(p)
    {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Data(cmd) => data::run(cmd),
        Command::Doctor
        | Command::Train { .. }
        | Command::Eval { .. }
        | Command::Learner { .. }
        | Command::Actor { .. }
        | Command::Evaluate { .. }
        | Command::Pipeline { .. }
        | Command::Reproduce { .. }
        | Command::Render { .. } => torch_command(),
        Command::Local(args) => local::run(args),
        Command::Health(args) => client::health(args),
        Command::Status(args) => client::status(args),
        Command::Checkpoints(cmd) => client::checkpoints(cmd),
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
/// libtorch, with the same arguments. On Unix the process image is replaced (`exec`), so the
/// service's pid, signals (SIGTERM, Ctrl-C) and exit status are pmp-torch's own.
pub fn torch_command() -> anyhow::Result<()> {
    let mut cmd = torch_process(std::env::args_os().skip(1))?;
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        let err = cmd.exec();
        Err(anyhow::anyhow!("cannot run {:?}: {err}", cmd.get_program()))
    }
    #[cfg(not(unix))]
    {
        let status = cmd.status()?;
        if status.success() { Ok(()) } else { std::process::exit(status.code().unwrap_or(1)) }
    }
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
