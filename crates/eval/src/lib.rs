//! Evaluation material for mneme: streams built from real clips with exact ground truth, the stream
//! file formats (CSV, NPY, labels JSON) every command reads, and (in later issues) the metrics that
//! score segmenters and learners against that ground truth.
//!
//! Nothing here prints; every function returns a typed [`EvalError`] on bad input.

pub mod clustering;
pub mod dtw;
pub mod error;
pub mod io;
pub mod metrics;
pub mod stream;

pub use clustering::{ClusterScores, cluster_scores, hungarian};
pub use dtw::{DtwAlignment, dtw};
pub use error::{EvalError, Result};
pub use io::{FeatureTable, StreamLabels, read_csv, read_npy, write_csv, write_npy};
pub use metrics::{BoundaryCounts, BoundaryScores, Detection, TOLERANCES, count_boundaries, match_boundaries};
pub use stream::{LabeledClip, SegmentTruth, Stream, StreamConfig, build_stream, shuffled_order};
