//! Errors of the plotting and rendering functions.

use std::path::PathBuf;

/// Result with the crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// What can go wrong when plotting or rendering.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The output's extension names no format this function writes.
    #[error("{}: unsupported output format (expected {expected})", path.display())]
    Format {
        /// The output path.
        path: PathBuf,
        /// The extensions accepted, e.g. `.png or .svg`.
        expected: &'static str,
    },
    /// An argument is unusable (empty data, a value that is not finite, a zero size…).
    #[error("invalid {what}: {message}")]
    Invalid {
        /// What was invalid.
        what: String,
        /// Why.
        message: String,
    },
    /// The drawing library failed.
    #[error("drawing failed: {0}")]
    Draw(String),
    /// Encoding the image (PNG, GIF) failed.
    #[error("{}: encoding failed: {message}", path.display())]
    Encode {
        /// The output path.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// The environment refused (an unknown episode, a step past the end…).
    #[error(transparent)]
    Env(#[from] pmp_common::Error),
    /// The embedded font could not be registered.
    #[error("font: {0}")]
    Font(String),
}

impl Error {
    /// An [`Error::Invalid`].
    pub fn invalid(what: impl Into<String>, message: impl Into<String>) -> Error {
        Error::Invalid { what: what.into(), message: message.into() }
    }

    /// An [`Error::Io`] on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Error {
        Error::Io { path: path.into(), source }
    }

    /// An [`Error::Draw`] from any displayable drawing error.
    pub(crate) fn draw(e: impl std::fmt::Display) -> Error {
        Error::Draw(e.to_string())
    }
}
