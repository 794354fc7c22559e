//! Typed errors of the eval crate.

use thiserror::Error;

/// Errors from building streams and reading or writing stream files.
#[derive(Debug, Error)]
pub enum EvalError {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// File involved.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A file is not in the expected format; `location` says where (line, byte offset).
    #[error("{what} format error at {location}: {reason}")]
    Format {
        /// Which format (`CSV`, `NPY`, `labels`).
        what: &'static str,
        /// Where in the file.
        location: String,
        /// What is wrong.
        reason: String,
    },
    /// A stream configuration is invalid.
    #[error("invalid stream configuration: {0}")]
    Config(String),
    /// Input a metric cannot use (empty, non-finite, wrong size).
    #[error("{0}")]
    Input(String),
    /// An error from the kinematics layer (clip sampling, features).
    #[error(transparent)]
    Kinematics(#[from] mneme_kinematics::KinematicsError),
}

/// Result alias of the eval crate.
pub type Result<T> = std::result::Result<T, EvalError>;
