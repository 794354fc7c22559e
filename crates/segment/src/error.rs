//! Typed errors of the segmentation crate.

use thiserror::Error;

/// Everything that can go wrong when configuring or feeding a segmenter.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SegmentError {
    /// A frame has the wrong number of channels.
    #[error("frame {frame} has {got} channels, the segmenter expects {expected}")]
    Dimension {
        /// Index the frame would have had.
        frame: usize,
        /// Channels the segmenter was built for.
        expected: usize,
        /// Channels given.
        got: usize,
    },
    /// A frame holds NaN or an infinity.
    #[error("frame {frame}: channel {channel} is not finite ({value})")]
    NonFinite {
        /// Index the frame would have had.
        frame: usize,
        /// First bad channel.
        channel: usize,
        /// Its value.
        value: f64,
    },
    /// A configuration value is out of range.
    #[error("invalid segmenter configuration: {0}")]
    Config(String),
    /// A known state cannot be built from what was given.
    #[error("known state {id}: {reason}")]
    KnownState {
        /// Caller's identifier of the state.
        id: u64,
        /// What is wrong.
        reason: String,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, SegmentError>;
