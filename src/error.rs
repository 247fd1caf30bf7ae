//! The library's error type. Every fallible public function returns [`Result`].

use std::path::PathBuf;

/// Everything that can go wrong in the library, with a message a user can act on.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Input data (features, matches, pairs) is not valid for the operation.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// A model configuration is inconsistent or names an unknown preset.
    #[error("invalid model configuration: {0}")]
    Config(String),
    /// A weights file does not fit the model it describes.
    #[error("weights file {path}: {msg}")]
    Weights { path: PathBuf, msg: String },
    /// A file could not be read or written. (The OS error is part of the message, not a
    /// separate `source`, so that an error chain prints it once.)
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    /// A tensor operation failed (a bug, or memory exhaustion).
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            error: source,
        }
    }
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, Error>;
