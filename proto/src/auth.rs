//! Bearer tokens: who may call which RPC.
//!
//! A server started with a token table (`--auth-tokens FILE`, env `PMP_AUTH_TOKENS`) answers
//! only calls that carry `authorization: Bearer TOKEN` with a token of a role that may make
//! them; without a table every call is let through (the loopback default). Health checks and
//! reflection never need a token.
//!
//! | role | may call |
//! |---|---|
//! | `reader` | Replay `Stats`; Learner `Status`, `ListCheckpoints`, `GetCheckpoint`, `DownloadCheckpoint`, `Act` |
//! | `actor` | what a reader may, and Replay `Insert`; Learner `Register`, `LeaseEpisodes`, `CompleteLease`, `SubscribeWeights` |
//! | `admin` | everything, e.g. Replay `Sample`, `UpdatePriorities`, `Reset` (the learner's calls) |
//!
//! The table file holds one `ROLE TOKEN` per line (`#` starts a comment). A client's token
//! comes from a file (`--token-file FILE`, env `PMP_TOKEN_FILE`) whose first non-comment line
//! is the token, or `ROLE TOKEN` (so one line of the server's table works as is). Tokens never
//! come from the command line, where `ps` shows them. Rotation: add the new token to the
//! table, restart the server (clients keep working with either), move the clients to the new
//! token, remove the old line, restart again.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};

use tonic::Status;
use tonic::metadata::{Ascii, MetadataValue};

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// Read-only queries.
    Reader,
    /// An actor: inserts, leases, weights.
    Actor,
    /// Everything.
    Admin,
}

impl Role {
    fn parse(s: &str) -> Option<Role> {
        match s {
            "reader" => Some(Role::Reader),
            "actor" => Some(Role::Actor),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }

    /// `reader`, `actor` or `admin`.
    pub fn name(self) -> &'static str {
        match self {
            Role::Reader => "reader",
            Role::Actor => "actor",
            Role::Admin => "admin",
        }
    }
}

/// Errors of reading a token file.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    /// The file cannot be read.
    #[error("token file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A line is malformed.
    #[error("token file {path}, line {line}: {what}")]
    Format {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        what: String,
    },
}

/// The role each RPC needs; `None`: open to all (health, reflection).
pub fn required_role(path: &str) -> Option<Role> {
    if path.starts_with("/grpc.health.") || path.starts_with("/grpc.reflection.") {
        return None;
    }
    Some(match path {
        "/pmp.v1.Replay/Stats"
        | "/pmp.v1.Learner/Status"
        | "/pmp.v1.Learner/ListCheckpoints"
        | "/pmp.v1.Learner/GetCheckpoint"
        | "/pmp.v1.Learner/DownloadCheckpoint"
        | "/pmp.v1.Learner/Act" => Role::Reader,
        "/pmp.v1.Replay/Insert"
        | "/pmp.v1.Learner/Register"
        | "/pmp.v1.Learner/LeaseEpisodes"
        | "/pmp.v1.Learner/CompleteLease"
        | "/pmp.v1.Learner/SubscribeWeights" => Role::Actor,
        _ => Role::Admin,
    })
}

/// A server's tokens and their roles.
#[derive(Clone, Default)]
pub struct TokenTable {
    by_token: HashMap<String, Role>,
}

impl std::fmt::Debug for TokenTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the tokens themselves.
        f.debug_struct("TokenTable").field("tokens", &self.by_token.len()).finish()
    }
}

fn lines(path: &Path) -> Result<Vec<(usize, String)>, AuthError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| AuthError::Io { path: path.into(), source })?;
    Ok(text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split('#').next().unwrap_or("").trim().to_string()))
        .filter(|(_, l)| !l.is_empty())
        .collect())
}

fn check_token(path: &Path, line: usize, t: &str) -> Result<(), AuthError> {
    if t.len() < 16 || !t.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(AuthError::Format {
            path: path.into(),
            line,
            what: "a token needs at least 16 printable ASCII characters".into(),
        });
    }
    Ok(())
}

impl TokenTable {
    /// Reads `ROLE TOKEN` lines.
    pub fn load(path: &Path) -> Result<TokenTable, AuthError> {
        let mut by_token = HashMap::new();
        for (line, l) in lines(path)? {
            let mut parts = l.split_whitespace();
            let (Some(role), Some(token), None) = (parts.next(), parts.next(), parts.next()) else {
                return Err(AuthError::Format {
                    path: path.into(),
                    line,
                    what: "expected `ROLE TOKEN` (role reader, actor or admin)".into(),
                });
            };
            let role = Role::parse(role).ok_or_else(|| AuthError::Format {
                path: path.into(),
                line,
                what: format!("unknown role `{role}` (expected reader, actor or admin)"),
            })?;
            check_token(path, line, token)?;
            by_token.insert(token.to_string(), role);
        }
        if by_token.is_empty() {
            return Err(AuthError::Format { path: path.into(), line: 0, what: "no tokens".into() });
        }
        Ok(TokenTable { by_token })
    }

    /// Tokens held.
    pub fn len(&self) -> usize {
        self.by_token.len()
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.by_token.is_empty()
    }

    /// Checks a call to `path` with the `authorization` header value `header`.
    pub fn authorize(&self, path: &str, header: Option<&str>) -> Result<(), Status> {
        let Some(need) = required_role(path) else { return Ok(()) };
        let token = header.and_then(|h| h.strip_prefix("Bearer ")).map(str::trim);
        let Some(token) = token else {
            return Err(Status::unauthenticated(format!(
                "{path}: this server needs `authorization: Bearer TOKEN` (a client's --token-file)"
            )));
        };
        match self.by_token.get(token) {
            None => Err(Status::unauthenticated(format!("{path}: unknown token"))),
            Some(&role) if role < need => Err(Status::permission_denied(format!(
                "{path}: needs the {} role, the token is a {} token",
                need.name(),
                role.name()
            ))),
            Some(_) => Ok(()),
        }
    }
}

/// Tower layer that checks every request against a [`TokenTable`] (or lets all through).
#[derive(Debug, Clone, Default)]
pub struct AuthLayer {
    table: Option<Arc<TokenTable>>,
}

impl AuthLayer {
    /// Checks against `table`; `None` lets every call through.
    pub fn new(table: Option<TokenTable>) -> AuthLayer {
        AuthLayer { table: table.map(Arc::new) }
    }

    /// Reads the table from `path` when given.
    pub fn from_file(path: Option<&Path>) -> Result<AuthLayer, AuthError> {
        Ok(AuthLayer::new(path.map(TokenTable::load).transpose()?))
    }
}

impl<S> tower_layer::Layer<S> for AuthLayer {
    type Service = Auth<S>;
    fn layer(&self, inner: S) -> Auth<S> {
        Auth { inner, table: self.table.clone() }
    }
}

/// The service [`AuthLayer`] wraps around a server's routes.
#[derive(Debug, Clone)]
pub struct Auth<S> {
    inner: S,
    table: Option<Arc<TokenTable>>,
}

type BoxFuture<T, E> = Pin<Box<dyn std::future::Future<Output = Result<T, E>> + Send>>;

impl<S, B> tower_service::Service<http::Request<B>> for Auth<S>
where
    S: tower_service::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>
        + Send,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        if let Some(t) = &self.table {
            let header = req.headers().get("authorization").and_then(|v| v.to_str().ok());
            if let Err(status) = t.authorize(req.uri().path(), header) {
                tracing::warn!(rpc = req.uri().path(), code = ?status.code(), "call refused");
                return Box::pin(async move { Ok(status.into_http()) });
            }
        }
        Box::pin(self.inner.call(req))
    }
}

/// A client's credential: adds `authorization: Bearer TOKEN` to every call when it has one.
#[derive(Debug, Clone, Default)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl Bearer {
    /// The token of `path` (its first non-comment line: `TOKEN` or `ROLE TOKEN`).
    pub fn from_file(path: &Path) -> Result<Bearer, AuthError> {
        let Some((line, l)) = lines(path)?.into_iter().next() else {
            return Err(AuthError::Format { path: path.into(), line: 0, what: "no token".into() });
        };
        let token = l.split_whitespace().last().unwrap_or_default().to_string();
        check_token(path, line, &token)?;
        let v = format!("Bearer {token}").parse().map_err(|_| AuthError::Format {
            path: path.into(),
            line,
            what: "not a valid header value".into(),
        })?;
        Ok(Bearer(Some(v)))
    }

    /// The process's credential: set by [`set_client_token_file`], else read from
    /// `PMP_TOKEN_FILE` once, else none.
    pub fn process() -> Bearer {
        CLIENT.get_or_init(|| match std::env::var_os("PMP_TOKEN_FILE") {
            Some(p) if !p.is_empty() => match Bearer::from_file(Path::new(&p)) {
                Ok(b) => b,
                Err(e) => {
                    tracing::error!(error = %e, "PMP_TOKEN_FILE unusable; calling without a token");
                    Bearer::default()
                }
            },
            _ => Bearer::default(),
        })
        .clone()
    }
}

/// [`write_file_once`] with the error naming the file.
fn write_once(path: &Path, text: &str) -> Result<bool, AuthError> {
    write_file_once(path, text.as_bytes()).map_err(|(path, source)| AuthError::Io { path, source })
}

/// Writes `bytes` to `path` unless it exists, owner-only, whole or not at all (a temporary
/// file hard-linked into place, which fails when another process was first: theirs stands).
/// Returns whether this call wrote it; an error comes with the file it concerns.
pub(crate) fn write_file_once(
    path: &Path,
    bytes: &[u8],
) -> Result<bool, (std::path::PathBuf, std::io::Error)> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_extension(format!("tmp.{}.{n}", std::process::id()));
    let io = |source| (tmp.clone(), source);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&tmp)
        .map_err(io)?;
    f.write_all(bytes).and_then(|()| f.sync_all()).map_err(io)?;
    let written = std::fs::hard_link(&tmp, path).is_ok();
    let _ = std::fs::remove_file(&tmp);
    Ok(written)
}

/// The roles [`init_table`] makes a token for, with their client token files beside the table.
pub const ROLES: [&str; 3] = ["admin", "actor", "reader"];

/// Creates a token table at `path` when there is none: a fresh random token (32 bytes of the
/// OS's randomness, hex) per role of [`ROLES`], and beside it `ROLE.token` files that clients
/// pass as `--token-file`, all readable by the owner only. Returns whether it created the
/// table; an existing one is kept as it is (several services may share it), and token files
/// missing beside it are written from it. Atomic: two processes that race see one table.
pub fn init_table(path: &Path) -> Result<bool, AuthError> {
    use std::io::Read;
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| AuthError::Io { path: p, source }
    };
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut created = false;
    if !path.exists() {
        let mut random = [0u8; 32 * ROLES.len()];
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| f.read_exact(&mut random))
            .map_err(io(Path::new("/dev/urandom")))?;
        let mut text = String::from("# made by `--auth-init`: ROLE TOKEN\n");
        for (role, bytes) in ROLES.iter().zip(random.chunks(32)) {
            let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
            text.push_str(&format!("{role} {hex}\n"));
        }
        created = write_once(path, &text)?;
    }
    let table = TokenTable::load(path)?;
    for (line, l) in lines(path)? {
        let mut parts = l.split_whitespace();
        let (Some(role), Some(_)) = (parts.next(), parts.next()) else {
            return Err(AuthError::Format {
                path: path.into(),
                line,
                what: "expected `ROLE TOKEN`".into(),
            });
        };
        let file = dir.join(format!("{role}.token"));
        if !file.exists() {
            write_once(&file, &format!("{l}\n"))?;
        }
    }
    drop(table);
    Ok(created)
}

static CLIENT: OnceLock<Bearer> = OnceLock::new();

/// Sets the process's client credential from `path` (the `--token-file` option); call before
/// any client is made. Errors name the file and line.
pub fn set_client_token_file(path: &Path) -> Result<(), AuthError> {
    let b = Bearer::from_file(path)?;
    let _ = CLIENT.set(b);
    Ok(())
}

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// The transport of every PMP-DRL client: a channel whose calls carry the process's token.
pub type Transport =
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Bearer>;

/// Wraps `channel` with the process's credential.
pub fn transport(channel: tonic::transport::Channel) -> Transport {
    tonic::service::interceptor::InterceptedService::new(channel, Bearer::process())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_initialised_table_gives_each_role_a_working_token_once() {
        let dir = std::env::temp_dir().join(format!("pmp-auth-init-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let table = dir.join("auth/tokens");
        assert!(init_table(&table).unwrap());
        let t = TokenTable::load(&table).unwrap();
        assert_eq!(t.len(), 3);
        for (role, path) in [
            ("admin", "/pmp.v1.Replay/Sample"),
            ("actor", "/pmp.v1.Replay/Insert"),
            ("reader", "/pmp.v1.Learner/Status"),
        ] {
            let b = Bearer::from_file(&dir.join(format!("auth/{role}.token"))).unwrap();
            let header = b.0.as_ref().unwrap().to_str().unwrap().to_string();
            assert!(t.authorize(path, Some(&header)).is_ok(), "{role} on {path}");
        }
        let reader = Bearer::from_file(&dir.join("auth/reader.token")).unwrap();
        let header = reader.0.as_ref().unwrap().to_str().unwrap().to_string();
        assert!(t.authorize("/pmp.v1.Replay/Sample", Some(&header)).is_err());
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&table).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        // A second call keeps the table and its tokens.
        let before = std::fs::read_to_string(&table).unwrap();
        assert!(!init_table(&table).unwrap());
        assert_eq!(std::fs::read_to_string(&table).unwrap(), before);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn roles_and_tables() {
        let dir = std::env::temp_dir().join(format!("pmp-auth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("tokens");
        std::fs::write(
            &f,
            "# tokens\nadmin aaaaaaaaaaaaaaaaaaaa\nreader rrrrrrrrrrrrrrrrrrrr # dashboards\n",
        )
        .unwrap();
        let t = TokenTable::load(&f).unwrap();
        assert_eq!(t.len(), 2);
        assert!(t.authorize("/grpc.health.v1.Health/Check", None).is_ok());
        let e = t.authorize("/pmp.v1.Replay/Stats", None).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        let e = t.authorize("/pmp.v1.Replay/Stats", Some("Bearer nope")).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        assert!(t.authorize("/pmp.v1.Replay/Stats", Some("Bearer rrrrrrrrrrrrrrrrrrrr")).is_ok());
        let e =
            t.authorize("/pmp.v1.Replay/Reset", Some("Bearer rrrrrrrrrrrrrrrrrrrr")).unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
        assert!(e.message().contains("needs the admin role"), "{}", e.message());
        assert!(t.authorize("/pmp.v1.Replay/Reset", Some("Bearer aaaaaaaaaaaaaaaaaaaa")).is_ok());
        assert!(!format!("{t:?}").contains("aaaa"), "Debug must not show tokens");
        std::fs::write(&f, "admin short\n").unwrap();
        let e = TokenTable::load(&f).unwrap_err();
        assert!(e.to_string().contains("line 1: a token needs at least 16"), "{e}");
        std::fs::write(&f, "\n\nroot aaaaaaaaaaaaaaaaaaaa\n").unwrap();
        let e = TokenTable::load(&f).unwrap_err();
        assert!(e.to_string().contains("line 3: unknown role `root`"), "{e}");
        std::fs::write(&f, "actor tttttttttttttttttttt\n").unwrap();
        let b = Bearer::from_file(&f).unwrap();
        assert_eq!(b.0.unwrap().to_str().unwrap(), "Bearer tttttttttttttttttttt");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
