//! `pmp-torch`: the same command line as `pmp` (defined in `pmp-cli`), with the commands that
//! run networks (`pmp-cli-torch`) linked in; `pmp` hands it those commands, with the same
//! arguments.

fn main() -> std::process::ExitCode {
    pmp_cli_torch::main()
}
