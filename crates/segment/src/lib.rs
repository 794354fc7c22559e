//! On-line segmentation of a motion stream into primitives.
//!
//! Frames (feature vectors, one per sample) are pushed one at a time; a segmenter answers with
//! [`SegmentBoundary`] events once a boundary is final, and [`Segmenter::flush`] settles the rest at
//! the end of the stream. Two segmenters share the [`Segmenter`] trait so that one harness compares
//! them:
//!
//! - [`KlSegmenter`]: Kohlmorgen and Lemm's on-line stochastic segmentation (a growing HMM whose
//!   states are Gaussian-kernel densities of sliding windows of the delay-embedded stream, decoded by
//!   on-line Viterbi with a switching cost), with Kulić's scaffolding by known primitives
//!   ([`KnownState`]) and by the segments it closed itself ([`SegmentState::Seen`]).
//!   Scale-dependent parameters calibrate themselves from a warm-up.
//! - [`WindowChangeDetector`]: a simple baseline that flags peaks of the standardised mean shift
//!   between two adjacent windows.
//!
//! [`offline`] holds an exhaustive dynamic program over the same cost as [`KlSegmenter`], the reference
//! the on-line decoder is tested against. Nothing here does I/O; errors are typed ([`SegmentError`]).

pub mod baseline;
pub mod error;
pub mod kl;
pub mod offline;
pub mod standardize;

pub use baseline::{WindowChangeConfig, WindowChangeDetector};
pub use error::{Result, SegmentError};
pub use kl::{KlCalibration, KlConfig, KlSegmenter, KnownState};
pub use standardize::{Scaling, Standardizer};

use serde::{Deserialize, Serialize};

/// Which model state a segment was assigned to by the decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum SegmentState {
    /// A window state of the stream itself: the window that ends at this frame.
    Window(usize),
    /// A known state set by the caller (its identifier).
    Known(u64),
    /// A segment the segmenter closed earlier and kept as a state (its serial number, counted from
    /// 0 since the segmenter was made); see `KlConfig::seen_states`.
    Seen(u64),
    /// No model state (baseline detectors, which do not assign states).
    Unassigned,
}

/// A final boundary between two segments.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SegmentBoundary {
    /// Estimated frame at which the new segment begins (the change itself).
    pub frame: usize,
    /// Frame at which the decoder switched state (for [`KlSegmenter`], `frame` plus the window lag).
    pub switch_frame: usize,
    /// Index of the frame being pushed when the boundary became final; `decided_at - frame` is the
    /// detection delay.
    pub decided_at: usize,
    /// How distinct the two sides are, in `[0, 2]` for [`KlSegmenter`] (the integrated squared
    /// distance between the two states' normalised densities; 2 = no overlap). For baselines, their
    /// own change statistic divided by its threshold.
    pub strength: f64,
    /// State of the segment that ends here.
    pub previous: SegmentState,
    /// State of the segment that begins here.
    pub next: SegmentState,
}

/// A streaming segmenter: push frames, collect boundaries as they become final.
pub trait Segmenter {
    /// Number of channels per frame.
    fn dim(&self) -> usize;

    /// Frames accepted since the stream began (the index the next frame will get).
    fn frames(&self) -> usize;

    /// Feeds one frame. Boundaries that became final are appended to `out` in increasing frame order.
    /// A frame with the wrong dimension or a non-finite value is rejected with a typed error and leaves
    /// the segmenter as it was.
    fn push(&mut self, frame: &[f64], out: &mut Vec<SegmentBoundary>) -> Result<()>;

    /// Ends the stream: appends every boundary still pending, then resets the stream (the next push is
    /// frame 0 of a new stream). Calibration and known states (for [`KlSegmenter`], seen states
    /// too) are kept.
    fn flush(&mut self, out: &mut Vec<SegmentBoundary>);
}

/// Checks a frame before it is accepted: `dim` values, all finite (`index` names it in the error).
pub fn check_frame(frame: &[f64], dim: usize, index: usize) -> Result<()> {
    if frame.len() != dim {
        return Err(SegmentError::Dimension { frame: index, expected: dim, got: frame.len() });
    }
    if let Some((channel, &value)) = frame.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(SegmentError::NonFinite { frame: index, channel, value });
    }
    Ok(())
}

/// Runs `segmenter` over a whole stream and returns every boundary (pushes, then flushes).
pub fn segment_all<S: Segmenter + ?Sized>(segmenter: &mut S, frames: &[Vec<f64>]) -> Result<Vec<SegmentBoundary>> {
    let mut out = Vec::new();
    for f in frames {
        segmenter.push(f, &mut out)?;
    }
    segmenter.flush(&mut out);
    Ok(out)
}
