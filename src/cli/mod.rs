//! Command-line interface: clap types and the dispatch to the library crates.

mod data;
mod demo;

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
    /// The main job on the embedded default data (what `make run` runs).
    Demo(demo::DemoArgs),
}

/// Parses the command line, runs the command, and maps errors to a message and exit code 1.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_new(&cli.log)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    let result = match cli.command {
        Command::Data(cmd) => data::run(cmd),
        Command::Doctor => doctor(),
        Command::Demo(args) => demo::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

pub fn doctor() -> anyhow::Result<()> {
    let rt = pmp_learner::torch::runtime();
    println!("libtorch: ok (check value {}, {} threads, cuda: {})", rt.check_value, rt.threads, rt.cuda);
    anyhow::ensure!(rt.check_value == 204.0, "libtorch computed a wrong value");
    Ok(())
}
