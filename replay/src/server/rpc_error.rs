//! Why a replay call failed, and the one place that turns it into a gRPC status.
//!
//! Every handler of [`super::ReplayService`] returns [`RpcError`]; `From<RpcError> for
//! Status` picks the code, so a client can act on it:
//!
//! | code | the client should |
//! |---|---|
//! | `INVALID_ARGUMENT` | fix the request (a field out of its limit, a transition the table cannot hold) |
//! | `FAILED_PRECONDITION` | fix its state first (renumber from `pmp-expected-sequence`, follow the learner's phase) |
//! | `RESOURCE_EXHAUSTED` | send smaller messages |
//! | `DEADLINE_EXCEEDED` | retry: the rate limiter held the call for its whole timeout |
//! | `UNAVAILABLE` | retry later: the server is shutting down or cannot write its log (nothing was changed) |
//! | `INTERNAL` | report it: a bug or a dead task |

use tonic::Status;

use crate::state::Refused;
use crate::store::StoreError;
use crate::wal::WalError;

/// The failure of one replay RPC; every variant names the RPC (`Insert`, `Sample`, …).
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
    /// A transition or priority the table cannot hold.
    #[error("{rpc}: {context}{source}")]
    Store {
        /// The RPC.
        rpc: &'static str,
        /// Where in the request (may be empty), ending in `: `.
        context: String,
        /// What the table refused.
        source: StoreError,
    },
    /// The request does not fit the table's state (a phase it does not follow, an embedding
    /// size other than the configured one).
    #[error("{rpc}: {context}{source}")]
    Refused {
        /// The RPC.
        rpc: &'static str,
        /// Where in the request (may be empty), ending in `: `.
        context: String,
        /// What the table refused.
        source: Refused,
    },
    /// A state the caller must change first, said in words.
    #[error("{rpc}: {message}")]
    Precondition {
        /// The RPC.
        rpc: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A batch's sequence number skips ahead of the stream's; the answer carries the number
    /// expected in the `pmp-expected-sequence` metadata so the sender can renumber.
    #[error(
        "{rpc}: InsertBatch.sequence {sequence} of actor `{actor}` skips ahead; expected {expected}"
    )]
    SkipsAhead {
        /// The RPC.
        rpc: &'static str,
        /// The stream (actor id).
        actor: String,
        /// The sequence number sent.
        sequence: u64,
        /// The sequence number expected.
        expected: u64,
    },
    /// A message over the transport's size limit.
    #[error("{rpc}: {message}")]
    TooLarge {
        /// The RPC.
        rpc: &'static str,
        /// The limit and the transport's words.
        message: String,
    },
    /// The rate limiter held the call for its whole timeout.
    #[error("{rpc}: {message}")]
    Timeout {
        /// The RPC.
        rpc: &'static str,
        /// How long, and the limiter's state.
        message: String,
    },
    /// The change was not made (or not made durable): the replay log cannot be written.
    #[error("{rpc}: {what}, the replay log cannot be written: {source}")]
    Log {
        /// The RPC.
        rpc: &'static str,
        /// What this means for the request.
        what: String,
        /// The log's error.
        source: WalError,
    },
    /// The server is shutting down.
    #[error("{rpc}: the replay server is shutting down")]
    ShuttingDown {
        /// The RPC.
        rpc: &'static str,
    },
    /// A bug: a poisoned lock, a task that died.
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

    /// The gRPC code of this error.
    pub fn code(&self) -> tonic::Code {
        use tonic::Code;
        match self {
            RpcError::Invalid { .. } | RpcError::Store { .. } => Code::InvalidArgument,
            RpcError::Refused { source: Refused::Store(_), .. } => Code::InvalidArgument,
            RpcError::Refused { .. } | RpcError::Precondition { .. } => Code::FailedPrecondition,
            RpcError::SkipsAhead { .. } => Code::FailedPrecondition,
            RpcError::TooLarge { .. } => Code::ResourceExhausted,
            RpcError::Timeout { .. } => Code::DeadlineExceeded,
            RpcError::Log { .. } | RpcError::ShuttingDown { .. } => Code::Unavailable,
            RpcError::Internal { .. } => Code::Internal,
        }
    }
}

impl From<RpcError> for Status {
    fn from(e: RpcError) -> Status {
        let mut status = Status::new(e.code(), e.to_string());
        if let RpcError::SkipsAhead { expected, .. } = e
            && let Ok(v) = expected.to_string().parse()
        {
            status.metadata_mut().insert(pmp_proto::EXPECTED_SEQUENCE, v);
        }
        status
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_kind_of_failure_gets_the_code_a_client_can_act_on() {
        let cases: Vec<(RpcError, tonic::Code)> = vec![
            (RpcError::invalid("Sample", "batch_size 0"), tonic::Code::InvalidArgument),
            (
                RpcError::Store {
                    rpc: "Insert",
                    context: String::new(),
                    source: StoreError::ZeroCapacity,
                },
                tonic::Code::InvalidArgument,
            ),
            (
                RpcError::Refused {
                    rpc: "Insert",
                    context: String::new(),
                    source: Refused::PhaseAhead { batch: 3, table: 1 },
                },
                tonic::Code::FailedPrecondition,
            ),
            (
                RpcError::Refused {
                    rpc: "Insert",
                    context: String::new(),
                    source: Refused::Store(StoreError::ZeroCapacity),
                },
                tonic::Code::InvalidArgument,
            ),
            (
                RpcError::TooLarge { rpc: "Insert", message: "big".into() },
                tonic::Code::ResourceExhausted,
            ),
            (
                RpcError::Timeout { rpc: "Sample", message: "held".into() },
                tonic::Code::DeadlineExceeded,
            ),
            (RpcError::ShuttingDown { rpc: "Sample" }, tonic::Code::Unavailable),
            (RpcError::Internal { rpc: "Reset", message: "task".into() }, tonic::Code::Internal),
        ];
        for (e, code) in cases {
            let text = e.to_string();
            let s = Status::from(e);
            assert_eq!(s.code(), code, "{text}");
            assert_eq!(s.message(), text);
        }
    }

    #[test]
    fn a_sequence_gap_carries_the_expected_number_in_metadata() {
        let s = Status::from(RpcError::SkipsAhead {
            rpc: "Insert",
            actor: "a".into(),
            sequence: 9,
            expected: 4,
        });
        assert_eq!(s.code(), tonic::Code::FailedPrecondition);
        assert_eq!(
            s.metadata().get(pmp_proto::EXPECTED_SEQUENCE).and_then(|v| v.to_str().ok()),
            Some("4")
        );
        assert!(s.message().contains("skips ahead; expected 4"), "{}", s.message());
    }
}
