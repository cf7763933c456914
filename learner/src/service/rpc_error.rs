//! Why a learner call failed, and the one place that turns it into a gRPC status.
//!
//! Every handler of [`super::LearnerService`] fails with [`RpcError`]; `From<RpcError> for
//! Status` picks the code:
//!
//! | code | when |
//! |---|---|
//! | `INVALID_ARGUMENT` | a field is malformed or outside its limit (a grid that does not decode, a NaN return) |
//! | `NOT_FOUND` | no checkpoint of that name, a lease never granted |
//! | `PERMISSION_DENIED` | a lease granted to another actor |
//! | `FAILED_PRECONDITION` | the caller's state is wrong (not registered), or the checkpoint is not what the call needs |
//! | `INTERNAL` | a file the learner wrote cannot be read back, a task that died |

use std::path::PathBuf;

use tonic::{Code, Status};

/// The failure of one learner RPC; every variant names the RPC (`Act`, `GetCheckpoint`, …).
#[derive(Debug, thiserror::Error)]
pub enum RpcError {
    /// A field of the request is malformed or outside its limit.
    #[error("{rpc}: {message}")]
    Invalid {
        /// The RPC.
        rpc: &'static str,
        /// Which field, its value and its limit.
        message: String,
    },
    /// No checkpoint of that name.
    #[error("{rpc}: no checkpoint named `{name}`")]
    NoCheckpoint {
        /// The RPC.
        rpc: &'static str,
        /// The name asked for.
        name: String,
    },
    /// A lease this learner never granted.
    #[error("CompleteLease: lease {lease} was never granted")]
    UnknownLease {
        /// The lease id.
        lease: u64,
    },
    /// A lease granted to another actor.
    #[error("CompleteLease: lease {lease} was granted to another actor than `{actor}`")]
    NotYourLease {
        /// The lease id.
        lease: u64,
        /// The actor that reported it.
        actor: String,
    },
    /// An actor this learner does not know (it restarted without its state, or the actor
    /// never registered).
    #[error("{rpc}: actor `{actor}` is not registered with this learner; Register first")]
    NotRegistered {
        /// The RPC.
        rpc: &'static str,
        /// The actor id.
        actor: String,
    },
    /// A checkpoint of another kind than the call needs.
    #[error("{rpc}: checkpoint `{name}` is a {kind} model; {rpc} needs a {needs} checkpoint")]
    WrongKind {
        /// The RPC.
        rpc: &'static str,
        /// The checkpoint.
        name: String,
        /// Its kind.
        kind: String,
        /// The kind the call needs.
        needs: &'static str,
    },
    /// Loading or running a model failed.
    #[error("{rpc}: {source}")]
    Model {
        /// The RPC.
        rpc: &'static str,
        /// What the model layer said.
        source: pmp_model::Error,
    },
    /// A file of a checkpoint could not be read.
    #[error("{rpc}: reading {}: {source}", path.display())]
    Io {
        /// The RPC.
        rpc: &'static str,
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A bug: a task that died, a value that does not serialize.
    #[error("{rpc}: {message}")]
    Internal {
        /// The RPC.
        rpc: &'static str,
        /// What failed.
        message: String,
    },
}

impl RpcError {
    /// An invalid field.
    pub fn invalid(rpc: &'static str, message: impl Into<String>) -> RpcError {
        RpcError::Invalid { rpc, message: message.into() }
    }

    /// A model-layer error of `rpc`.
    pub fn model(rpc: &'static str) -> impl FnOnce(pmp_model::Error) -> RpcError {
        move |source| RpcError::Model { rpc, source }
    }

    /// The gRPC code of this error.
    pub fn code(&self) -> Code {
        use pmp_model::Error as M;
        match self {
            RpcError::Invalid { .. } => Code::InvalidArgument,
            RpcError::NoCheckpoint { .. } | RpcError::UnknownLease { .. } => Code::NotFound,
            RpcError::NotYourLease { .. } => Code::PermissionDenied,
            RpcError::NotRegistered { .. } | RpcError::WrongKind { .. } => Code::FailedPrecondition,
            RpcError::Model { source, .. } => match source {
                M::Invalid { .. } | M::Common(_) => Code::InvalidArgument,
                // A checkpoint that does not fit the model it names: not a bug of the
                // server, and not retryable.
                M::Checkpoint { .. } => Code::FailedPrecondition,
                M::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                    Code::NotFound
                }
                _ => Code::Internal,
            },
            RpcError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                Code::NotFound
            }
            RpcError::Io { .. } | RpcError::Internal { .. } => Code::Internal,
        }
    }
}

impl From<RpcError> for Status {
    fn from(e: RpcError) -> Status {
        Status::new(e.code(), e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_kind_of_failure_gets_the_code_a_client_can_act_on() {
        let gone = || std::io::Error::new(std::io::ErrorKind::NotFound, "gone");
        let cases: Vec<(RpcError, Code)> = vec![
            (RpcError::invalid("Act", "grids empty"), Code::InvalidArgument),
            (RpcError::NoCheckpoint { rpc: "GetCheckpoint", name: "x".into() }, Code::NotFound),
            (RpcError::UnknownLease { lease: 7 }, Code::NotFound),
            (RpcError::NotYourLease { lease: 7, actor: "a".into() }, Code::PermissionDenied),
            (
                RpcError::NotRegistered { rpc: "LeaseEpisodes", actor: "a".into() },
                Code::FailedPrecondition,
            ),
            (
                RpcError::WrongKind {
                    rpc: "Act",
                    name: "imitation-1".into(),
                    kind: "imitation".into(),
                    needs: "ddqn",
                },
                Code::FailedPrecondition,
            ),
            (
                RpcError::model("Act")(pmp_model::Error::checkpoint("c", "no head.q1")),
                Code::FailedPrecondition,
            ),
            (
                RpcError::model("Act")(pmp_model::Error::invalid("grid", "bad")),
                Code::InvalidArgument,
            ),
            (RpcError::model("Act")(pmp_model::Error::io("c/w", gone())), Code::NotFound),
            (
                RpcError::Io { rpc: "DownloadCheckpoint", path: "c/w".into(), source: gone() },
                Code::NotFound,
            ),
            (
                RpcError::Io {
                    rpc: "DownloadCheckpoint",
                    path: "c/w".into(),
                    source: std::io::Error::other("disk"),
                },
                Code::Internal,
            ),
            (RpcError::Internal { rpc: "Act", message: "task".into() }, Code::Internal),
        ];
        for (e, code) in cases {
            let text = e.to_string();
            let s = Status::from(e);
            assert_eq!(s.code(), code, "{text}");
            assert_eq!(s.message(), text);
        }
    }
}
