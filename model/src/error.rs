//! The error type of `pmp-learner`.

use std::path::PathBuf;

/// Result alias of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Errors of training, inference and checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An error of the data layer, environment or configuration.
    #[error(transparent)]
    Common(#[from] pmp_common::Error),
    /// libtorch reported an error.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A checkpoint is missing, of the wrong kind, or does not fit the model.
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint {
        /// The checkpoint directory.
        path: PathBuf,
        /// What did not match.
        message: String,
    },
    /// A training batch gave a loss that is not finite; the update was not applied.
    #[error(
        "ddqn update {update}: the loss is {loss} (batch rewards {reward_min}..{reward_max}); update skipped"
    )]
    NonFiniteLoss {
        /// Updates made before this batch.
        update: u64,
        /// The loss.
        loss: f64,
        /// Smallest reward of the batch.
        reward_min: f64,
        /// Largest reward of the batch.
        reward_max: f64,
    },
    /// A value is out of its valid range.
    #[error("{what}: {message}")]
    Invalid {
        /// The option or field.
        what: String,
        /// What is wrong.
        message: String,
    },
}

impl Error {
    /// Wraps an I/O error with its path.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }

    /// A checkpoint error.
    pub fn checkpoint(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Checkpoint { path: path.into(), message: message.into() }
    }

    /// An invalid value.
    pub fn invalid(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Invalid { what: what.into(), message: message.into() }
    }
}
