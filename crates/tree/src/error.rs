//! Typed errors of the tree crate.

use thiserror::Error;

/// Everything that can go wrong when building or using the tree.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum TreeError {
    /// A configuration value is out of range.
    #[error("invalid tree configuration: {0}")]
    Config(String),
    /// A segment cannot be encoded (too short, wrong size, non-finite).
    #[error("segment rejected: {0}")]
    Segment(String),
    /// The HMM layer failed.
    #[error(transparent)]
    Hmm(#[from] mneme_hmm::HmmError),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, TreeError>;
