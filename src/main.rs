//! `pmp`: the command line of PMP-DRL (defined in `pmp-cli`). Runs the commands that need no
//! libtorch itself and hands the others to its sibling `pmp-torch`.

fn main() -> std::process::ExitCode {
    pmp_cli::pmp_main()
}
