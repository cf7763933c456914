//! `pmp`: the command line of PMP-DRL. Thin: parses arguments and calls into the crates.

mod cli;
mod ddqn_args;

fn main() -> std::process::ExitCode {
    cli::main()
}
