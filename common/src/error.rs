//! The error type of `pmp-common`: every variant says what was wrong and where.

use std::path::PathBuf;

/// Result alias of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Errors of the data layer, the environment and the configuration.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// File that could not be read or written.
        path: PathBuf,
        /// Underlying I/O error.
        source: std::io::Error,
    },
    /// A row of an NGSIM file is malformed.
    #[error("{}:{line}: {message}", file.display())]
    Row {
        /// File holding the row.
        file: PathBuf,
        /// One-based line number.
        line: u64,
        /// What is wrong, naming the field.
        message: String,
    },
    /// A vehicle's track is inconsistent (duplicate or missing frames).
    #[error("{}: vehicle {vehicle}: {message}", file.display())]
    Track {
        /// File holding the track.
        file: PathBuf,
        /// NGSIM `Vehicle_ID`.
        vehicle: u32,
        /// What is wrong, naming the frames and lines.
        message: String,
    },
    /// A window specification could not be understood.
    #[error("window `{spec}`: {message}")]
    Window {
        /// The specification as given.
        spec: String,
        /// What is wrong with it.
        message: String,
    },
    /// A value given by the user or a peer is out of its valid range.
    #[error("{what}: {message}")]
    Invalid {
        /// The option, field or argument.
        what: String,
        /// What is wrong with it.
        message: String,
    },
    /// A checkpoint is missing, of the wrong kind, damaged, or does not fit its manifest.
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint {
        /// The checkpoint directory.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A cache or model file does not match what it is read for.
    #[error("{}: {message}", path.display())]
    Format {
        /// File that was read.
        path: PathBuf,
        /// What did not match.
        message: String,
    },
}

impl Error {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }

    /// An invalid value of `what`.
    pub fn invalid(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Invalid { what: what.into(), message: message.into() }
    }
}
