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
    /// Development TLS certificates: a private CA, a server and a client certificate
    /// (SECURITY.md).
    Certs(CertsArgs),
}

/// `pmp certs`.
#[derive(Debug, clap::Args)]
pub struct CertsArgs {
    /// Directory of the files: ca.pem and ca.key (the CA: clients' --tls-ca, servers'
    /// --tls-client-ca), server.pem and server.key (servers' --tls-cert and --tls-key),
    /// client.pem and client.key (clients' --tls-client-cert and --tls-client-key). Keys are
    /// the owner's only. A whole set already there is kept; part of one is an error.
    #[arg(long, env = "PMP_CERTS_DIR")]
    pub out: std::path::PathBuf,
    /// Host names and IP addresses the server certificate is valid for, comma-separated:
    /// every address clients use to reach a server (`https://HOST:PORT`).
    #[arg(
        long,
        env = "PMP_CERTS_HOSTS",
        value_delimiter = ',',
        default_values_t = pmp_proto::certs::default_hosts()
    )]
    pub hosts: Vec<String>,
    /// Days the certificates are valid.
    #[arg(long, env = "PMP_CERTS_DAYS", default_value_t = pmp_proto::certs::DEFAULT_DAYS)]
    pub days: u32,
}

/// `pmp certs` and the servers' `--tls-init`: the set in `dir`; says what it did.
pub fn make_certificates(dir: &std::path::Path, hosts: &[String], days: u32) -> anyhow::Result<()> {
    use pmp_proto::certs::{CA_CERT, CertificateSet, Created, SERVER_CERT, SERVER_KEY};
    match CertificateSet::create(dir, hosts, days)? {
        Created::Written => eprintln!(
            "TLS certificates written to {}: CA {CA_CERT}, server {SERVER_CERT} + {SERVER_KEY} (for {}), client client.pem + client.key",
            dir.display(),
            hosts.join(", ")
        ),
        Created::Kept => eprintln!("TLS certificates kept in {} (already there)", dir.display()),
    }
    Ok(())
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
        PlainCommand::Certs(a) => make_certificates(&a.out, &a.hosts, a.days),
    }
}
