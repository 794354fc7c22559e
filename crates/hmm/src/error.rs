//! Typed errors of the HMM crate.

use thiserror::Error;

/// Everything that can go wrong when building, training or using an HMM.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum HmmError {
    /// An array has the wrong size.
    #[error("dimension mismatch for {what}: expected {expected}, got {got}")]
    Dimension {
        /// What was checked.
        what: &'static str,
        /// Required size.
        expected: usize,
        /// Given size.
        got: usize,
    },
    /// A value is NaN or infinite.
    #[error("non-finite value in {what} at index {index}")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Flat index of the first bad value.
        index: usize,
    },
    /// A sequence has no frames.
    #[error("sequence {index} is empty")]
    EmptySequence {
        /// Index of the sequence.
        index: usize,
    },
    /// A probability vector or matrix row is not stochastic.
    #[error("{what} is not stochastic: {detail}")]
    NotStochastic {
        /// Which parameter.
        what: &'static str,
        /// What is wrong.
        detail: String,
    },
    /// A parameter is out of its valid range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// A sequence has probability zero under the model (e.g. a symbol no state emits, or a path
    /// the topology forbids).
    #[error("sequence {sequence} has zero probability under the model")]
    ZeroProbability {
        /// Index of the sequence.
        sequence: usize,
    },
    /// A covariance matrix could not be made positive definite.
    #[error("covariance of state {state} is not positive definite")]
    NotPositiveDefinite {
        /// The state.
        state: usize,
    },
    /// A symbol is outside the model's alphabet.
    #[error("symbol {symbol} at index {index} is outside the alphabet of {alphabet} symbols")]
    SymbolOutOfRange {
        /// The symbol.
        symbol: usize,
        /// Where it was found.
        index: usize,
        /// Alphabet size.
        alphabet: usize,
    },
    /// A serialised model has a format version this build cannot read.
    #[error("unsupported HMM format version {found} (this build reads version {supported})")]
    UnsupportedVersion {
        /// Version found in the data.
        found: u32,
        /// Version this build writes and reads.
        supported: u32,
    },
}

/// Result alias of the HMM crate.
pub type Result<T> = std::result::Result<T, HmmError>;
