//! MCAP storage for mneme: pose recordings that Foxglove shows as a moving humanoid, the learner's
//! output (segments, events, labels), and memory snapshots that survive crashes.
//!
//! Files are chunked and compressed (zstd for recordings; snapshots, mostly floats that do not compress, are stored uncompressed) with a summary and
//! indexes, written with the `mcap` crate. Every channel has a registered schema:
//!
//! | topic | schema | encoding | content |
//! |---|---|---|---|
//! | `/mneme/pose` | `mneme.PoseFrame` | json | root position, root orientation (w,x,y,z), joint values in the model layout (channel metadata `layout`, `model`, `up`) |
//! | `/tf` | `foxglove.FrameTransforms` | json | `world` (Z up) -> root link -> every link, by forward kinematics |
//! | `/robot_description` | `foxglove.RobotDescription` | json | a viewer URDF (also attached as `robot_description.urdf`) |
//! | `/mneme/markers` | `mneme.MarkerFrame` | json | marker positions and validity (metadata `markers`: names) |
//! | `/markers` | `foxglove.SceneUpdate` | json | the markers as spheres |
//! | `/mneme/features` | `mneme.FeatureFrame` | json | the learner's feature vector (metadata `channels`) |
//! | `/mneme/segments` | `mneme.Segment` | json | each closed segment and its primitive |
//! | `/mneme/ground_truth` | `mneme.GroundTruthSegment` | json | labelled stretches of a built stream (metadata `labels`) |
//! | `/mneme/events` | `mneme.LearnerEvent` | json | learner events, externally tagged |
//! | `/labels` | `foxglove.SceneUpdate` | json | the current primitive as text above the humanoid |
//! | `/mneme/reference/pose` | `mneme.PoseFrame` | json | physics playback: the reference the simulation tracks (simulated poses are on `/mneme/pose` and `/tf`) |
//! | `/mneme/playback` | `mneme.PlaybackStep` | json | physics playback: per-joint tracking error, root error, links on the ground (metadata `joints`) |
//! | `/mneme/playback/events` | `mneme.PlaybackEvent` | json | physics playback: contact changes and falls |
//! | `/mneme/memory` | `mneme.Memory` | cbor | the whole learner memory, with a `mneme.snapshot` metadata record (format, memory version, bytes, CRC-32) |
//!
//! JSON schemas use schema encoding `jsonschema`. The Foxglove ones have Foxglove's titles and
//! fields exactly ([`foxglove`]); mneme's are in [`messages`]. Times are nanoseconds from the start
//! of the recording. A recording also carries a `mneme.recording` metadata record (rate, frames,
//! source).
//!
//! [`read_mcap`] reads indexed, unindexed and damaged files as far as their content allows.
//! [`SnapshotStore`] keeps crash-safe numbered snapshots and loads the newest valid one.

pub mod foxglove;
pub mod messages;
mod playback;
mod reader;
mod recording;
mod snapshot;
mod urdf;
mod writer;

use std::path::Path;

use thiserror::Error;

pub use playback::write_playback;
pub use reader::{AttachmentInfo, ChannelInfo, Damage, McapContents, StoredMessage, read_mcap};
pub use recording::{GroundTruth, PoseRecording, read_recording, write_recording};
pub use snapshot::{
    LoadedSnapshot, RejectedSnapshot, SnapshotStore, decode_snapshot, encode_snapshot, read_snapshot_file,
    write_atomic, write_snapshot_file,
};
pub use urdf::viewer_urdf;
pub use writer::{Compression, McapWriter, SnapshotInfo, WriterOptions, nanos, primitive_color};

/// Version of the recording channels' message formats (in the header's library string).
pub const RECORDING_FORMAT: &str = "mneme-recording/1";
/// Version of the snapshot message format (the `format` field of `mneme.snapshot`).
pub const SNAPSHOT_FORMAT: u32 = 1;
/// Name of the metadata record that describes a snapshot message.
pub const SNAPSHOT_METADATA: &str = "mneme.snapshot";
/// Name of the metadata record that describes a recording.
pub const RECORDING_METADATA: &str = "mneme.recording";
/// MCAP header profile of snapshot files.
pub const SNAPSHOT_PROFILE: &str = "mneme-snapshot";
/// Message encoding of `/mneme/memory`.
pub const MEMORY_ENCODING: &str = "cbor";

/// Topic names.
pub mod topics {
    /// Poses.
    pub const POSE: &str = "/mneme/pose";
    /// Link transforms.
    pub const TF: &str = "/tf";
    /// Robot description.
    pub const ROBOT_DESCRIPTION: &str = "/robot_description";
    /// Raw markers.
    pub const MARKERS: &str = "/mneme/markers";
    /// Markers as a scene.
    pub const MARKER_SCENE: &str = "/markers";
    /// Feature frames.
    pub const FEATURES: &str = "/mneme/features";
    /// Segments.
    pub const SEGMENTS: &str = "/mneme/segments";
    /// Ground truth.
    pub const GROUND_TRUTH: &str = "/mneme/ground_truth";
    /// Learner events.
    pub const EVENTS: &str = "/mneme/events";
    /// Primitive label above the humanoid.
    pub const LABELS: &str = "/labels";
    /// Memory snapshots.
    pub const MEMORY: &str = "/mneme/memory";
    /// The reference of a physics playback.
    pub const REFERENCE_POSE: &str = "/mneme/reference/pose";
    /// Per-frame tracking of a physics playback.
    pub const PLAYBACK: &str = "/mneme/playback";
    /// Contact and fall events of a physics playback.
    pub const PLAYBACK_EVENTS: &str = "/mneme/playback/events";
    /// The fixed frame (Z up).
    pub const WORLD_FRAME: &str = "world";
}

/// Errors of the storage layer.
#[derive(Debug, Error)]
pub enum StorageError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The mcap crate failed.
    #[error("mcap: {0}")]
    Mcap(#[from] mcap::McapError),
    /// JSON encoding failed.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    /// CBOR encoding failed.
    #[error("encoding the memory: {0}")]
    Encode(String),
    /// A message did not decode.
    #[error("{topic} message {sequence}: {reason}")]
    Decode {
        /// Topic.
        topic: String,
        /// Sequence number.
        sequence: u32,
        /// Why.
        reason: String,
    },
    /// The file is empty.
    #[error("empty file")]
    Empty,
    /// The file does not start with the MCAP magic.
    #[error("not an MCAP file (bad magic)")]
    NotMcap,
    /// A snapshot failed a check.
    #[error("corrupt snapshot: {0}")]
    Corrupt(String),
    /// A stored version this build does not read.
    #[error("unsupported {what} {found} (this build reads {supported})")]
    Version {
        /// What is versioned.
        what: &'static str,
        /// The stored version.
        found: u64,
        /// The versions this build reads (`1`, `1 to 2`).
        supported: String,
    },
    /// The file has no memory snapshot.
    #[error("no memory snapshot in the file")]
    NoMemory,
    /// Every snapshot of a store failed.
    #[error("no valid snapshot: {0}")]
    NoValidSnapshot(String),
    /// A time that cannot be a log time.
    #[error("time {0} s cannot be stored (negative, non-finite or too large)")]
    Time(f64),
    /// Bad pose or model.
    #[error(transparent)]
    Kinematics(#[from] mneme_kinematics::KinematicsError),
    /// A file does not fit what it is used with.
    #[error("{0}")]
    Mismatch(String),
    /// The API was used out of order.
    #[error("{0}")]
    Usage(&'static str),
}

impl StorageError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io { path: path.display().to_string(), source }
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, StorageError>;
