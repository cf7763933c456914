//! The commands that run without libtorch: data tools, the replay server, the launcher of the
//! distributed system on one machine, the service clients and the demo.

mod client;
mod data;
mod demo;
mod local;
mod replay;

use clap::Subcommand;

/// The subcommands of `pmp` that `pmp` runs itself.
#[derive(Debug, Subcommand)]
pub enum PlainCommand {
    /// NGSIM data: inspect, synthesize, label.
    #[command(subcommand)]
    Data(data::DataCommand),
    /// The main job on the embedded default data (what `make run` runs).
    Demo(demo::DemoArgs),
    /// Run the replay server (`pmp.v1.Replay`).
    Replay(replay::ReplayArgs),
    /// The distributed system on this machine: replay, learner and N actors as separate
    /// processes.
    Local(local::LocalArgs),
    /// Check a server's gRPC health (exit status 0 when SERVING).
    Health(client::HealthArgs),
    /// The learner's training status.
    Status(client::StatusArgs),
    /// The learner's checkpoints: list, show, download, act.
    #[command(subcommand)]
    Checkpoints(client::CheckpointsCommand),
    /// Tokens for the servers' `--auth-tokens` (SECURITY.md).
    #[command(subcommand)]
    Auth(AuthCommand),
}

/// `pmp auth`.
#[derive(Debug, Subcommand)]
pub enum AuthCommand {
    /// Write a token table `DIR/tokens` with a random token per role (admin, actor, reader)
    /// and the clients' `DIR/ROLE.token` files (owner-only); an existing table is kept. For a
    /// Kubernetes Secret: `kubectl create secret generic pmp-auth --from-file=DIR/`.
    Init {
        /// Directory of the files.
        #[arg(long, env = "PMP_AUTH_DIR")]
        out: std::path::PathBuf,
    },
}

/// Runs one plain command.
pub fn run(cmd: PlainCommand) -> anyhow::Result<()> {
    match cmd {
        PlainCommand::Data(cmd) => data::run(cmd),
        PlainCommand::Demo(args) => demo::run(args),
        PlainCommand::Replay(args) => replay::run(args),
        PlainCommand::Local(args) => local::run(args),
        PlainCommand::Health(args) => client::health(args),
        PlainCommand::Status(args) => client::status(args),
        PlainCommand::Checkpoints(cmd) => client::checkpoints(cmd),
        PlainCommand::Auth(AuthCommand::Init { out }) => {
            let table = out.join("tokens");
            let made = pmp_proto::auth::init_table(&table)?;
            println!(
                "{} {} ({} beside it)",
                if made { "token table written:" } else { "token table kept:" },
                table.display(),
                pmp_proto::auth::ROLES.map(|r| format!("{r}.token")).join(", ")
            );
            Ok(())
        }
    }
}
