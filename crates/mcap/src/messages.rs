//! mneme's own message types (JSON, schema encoding `jsonschema`), one per channel, with their
//! schemas. Field names are the wire format: changing one changes [`crate::RECORDING_FORMAT`].

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

/// Seconds and nanoseconds (the `time` of Foxglove's schemas), for mneme's JSON messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Stamp {
    /// Whole seconds.
    pub sec: u32,
    /// Nanoseconds.
    pub nsec: u32,
}

impl Stamp {
    /// From nanoseconds.
    pub fn from_nanos(ns: u64) -> Self {
        Self { sec: (ns / 1_000_000_000) as u32, nsec: (ns % 1_000_000_000) as u32 }
    }
    /// Back to nanoseconds.
    pub fn nanos(&self) -> u64 {
        self.sec as u64 * 1_000_000_000 + self.nsec as u64
    }
}

/// `mneme.PoseFrame` on `/mneme/pose`: one joint-space pose of the recorded model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseFrame {
    /// Time of the frame.
    pub timestamp: Stamp,
    /// Frame index within the recording.
    pub index: u64,
    /// Root position (model units, the model's own axes, e.g. Y up for the bundled humanoid).
    pub root_position: [f64; 3],
    /// Root orientation, (w, x, y, z).
    pub root_orientation: [f64; 4],
    /// Joint values in the model's layout (channel metadata `layout`: joint name, kind, offset).
    pub values: Vec<f64>,
}

/// `mneme.FeatureFrame` on `/mneme/features`: the feature vector the learner saw.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureFrame {
    /// Time of the frame.
    pub timestamp: Stamp,
    /// Frame index within the epoch.
    pub index: u64,
    /// Values (channel metadata `channels`: their names).
    pub values: Vec<f64>,
}

/// `mneme.MarkerFrame` on `/mneme/markers`: 3-D marker positions with validity flags.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MarkerFrame {
    /// Time of the frame.
    pub timestamp: Stamp,
    /// Frame index.
    pub index: u64,
    /// Positions (model units and axes), one per marker (channel metadata `markers`: names).
    pub positions: Vec<[f64; 3]>,
    /// Whether each marker was seen.
    pub valid: Vec<bool>,
}

/// `mneme.Segment` on `/mneme/segments`: a closed segment and the primitive it became.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentMessage {
    /// Time of the segment's end.
    pub timestamp: Stamp,
    /// Epoch (presentation of the recording).
    pub epoch: u32,
    /// First frame (within the epoch).
    pub start: u64,
    /// One past the last frame.
    pub end: u64,
    /// Start time (s, within the recording).
    pub start_time: f64,
    /// End time (s).
    pub end_time: f64,
    /// Frame at which the boundary was decided.
    pub decided_at: u64,
    /// Primitive (leaf) it belongs to, if any.
    pub primitive: Option<u64>,
    /// Node it was placed in, if inserted.
    pub node: Option<u64>,
    /// Exemplar it became, if inserted.
    pub exemplar: Option<u64>,
}

/// `mneme.GroundTruthSegment` on `/mneme/ground_truth`: a labelled stretch of a recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruthSegment {
    /// Time of the segment's start.
    pub timestamp: Stamp,
    /// First frame.
    pub start: u64,
    /// One past the last frame.
    pub end: u64,
    /// Label index.
    pub label: u64,
    /// Label name (the clip it came from).
    pub name: String,
}

/// `mneme.LearnerEvent` on `/mneme/events`: one event of the learner, as the learner's serde
/// form (externally tagged: `{"SegmentClosed": {...}}`, `{"PrimitiveCreated": {...}}`, ...).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventMessage {
    /// Time of the frame that caused it.
    pub timestamp: Stamp,
    /// Epoch.
    pub epoch: u32,
    /// Frame index within the epoch.
    pub frame: u64,
    /// The event.
    pub event: mneme_learner::LearnerEvent,
}

fn stamp() -> Value {
    json!({"type": "object", "title": "time", "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    }, "required": ["sec", "nsec"]})
}

fn numbers(n: Option<usize>) -> Value {
    match n {
        Some(n) => json!({"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}),
        None => json!({"type": "array", "items": {"type": "number"}}),
    }
}

fn nullable_id() -> Value {
    json!({"type": ["integer", "null"], "minimum": 0})
}

fn schema(title: &str, description: &str, properties: Value) -> Value {
    let required: Vec<String> = properties.as_object().map(|m| m.keys().cloned().collect()).unwrap_or_default();
    json!({"title": title, "description": description, "type": "object", "properties": properties, "required": required})
}

/// `mneme.PlaybackStep` on `/mneme/playback`: tracking of one physics playback frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlaybackStep {
    /// Time of the frame.
    pub timestamp: Stamp,
    /// Frame index.
    pub index: u64,
    /// Error of each moving joint (rad; channel metadata `joints` names them).
    pub joint_errors: Vec<f64>,
    /// Mean of `joint_errors`.
    pub mean_error: f64,
    /// Distance between simulated and reference root position (m).
    pub root_error: f64,
    /// Links touching the ground.
    pub contacts: Vec<String>,
}

/// `mneme.PlaybackEvent` on `/mneme/playback/events`: a contact change or a fall.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlaybackEventMessage {
    /// Time of the event.
    pub timestamp: Stamp,
    /// `contact_begin`, `contact_end` or `fall`.
    pub kind: String,
    /// The link, for contact events.
    pub link: Option<String>,
    /// How far the root was below its reference (m), for falls.
    pub drop: Option<f64>,
}

/// Schema of `mneme.PlaybackStep`.
pub fn playback_step_schema() -> Value {
    schema(
        "mneme.PlaybackStep",
        "Tracking of one physics playback frame: per-joint errors (rad), their mean, the root position error (m) and the links on the ground",
        json!({
            "timestamp": stamp(), "index": {"type": "integer", "minimum": 0},
            "joint_errors": numbers(None), "mean_error": {"type": "number"}, "root_error": {"type": "number"},
            "contacts": {"type": "array", "items": {"type": "string"}},
        }),
    )
}

/// Schema of `mneme.PlaybackEvent`.
pub fn playback_event_schema() -> Value {
    schema(
        "mneme.PlaybackEvent",
        "A physics playback event: a link starts or stops touching the ground, or the humanoid falls",
        json!({
            "timestamp": stamp(),
            "kind": {"type": "string", "enum": ["contact_begin", "contact_end", "fall"]},
            "link": {"type": ["string", "null"]}, "drop": {"type": ["number", "null"]},
        }),
    )
}

/// Schema of `mneme.PoseFrame`.
pub fn pose_schema() -> Value {
    schema(
        "mneme.PoseFrame",
        "A joint-space pose: root position, root orientation (w, x, y, z), joint values in the model's layout",
        json!({
            "timestamp": stamp(), "index": {"type": "integer", "minimum": 0},
            "root_position": numbers(Some(3)), "root_orientation": numbers(Some(4)), "values": numbers(None),
        }),
    )
}

/// Schema of `mneme.FeatureFrame`.
pub fn feature_schema() -> Value {
    schema(
        "mneme.FeatureFrame",
        "The feature vector the learner saw for one frame",
        json!({"timestamp": stamp(), "index": {"type": "integer", "minimum": 0}, "values": numbers(None)}),
    )
}

/// Schema of `mneme.MarkerFrame`.
pub fn marker_schema() -> Value {
    schema(
        "mneme.MarkerFrame",
        "3-D marker positions (model units and axes) with validity flags",
        json!({
            "timestamp": stamp(), "index": {"type": "integer", "minimum": 0},
            "positions": {"type": "array", "items": numbers(Some(3))},
            "valid": {"type": "array", "items": {"type": "boolean"}},
        }),
    )
}

/// Schema of `mneme.Segment`.
pub fn segment_schema() -> Value {
    schema(
        "mneme.Segment",
        "A closed segment of the stream and the primitive it became",
        json!({
            "timestamp": stamp(), "epoch": {"type": "integer", "minimum": 0},
            "start": {"type": "integer", "minimum": 0}, "end": {"type": "integer", "minimum": 0},
            "start_time": {"type": "number"}, "end_time": {"type": "number"},
            "decided_at": {"type": "integer", "minimum": 0},
            "primitive": nullable_id(), "node": nullable_id(), "exemplar": nullable_id(),
        }),
    )
}

/// Schema of `mneme.GroundTruthSegment`.
pub fn ground_truth_schema() -> Value {
    schema(
        "mneme.GroundTruthSegment",
        "A labelled stretch of a recording (exact ground truth of a built stream)",
        json!({
            "timestamp": stamp(), "start": {"type": "integer", "minimum": 0}, "end": {"type": "integer", "minimum": 0},
            "label": {"type": "integer", "minimum": 0}, "name": {"type": "string"},
        }),
    )
}

/// Schema of `mneme.LearnerEvent`.
pub fn event_schema() -> Value {
    let kinds = [
        "SegmentClosed",
        "PrimitiveRecognized",
        "PrimitiveCreated",
        "NodeSplit",
        "NodeMerged",
        "TransitionObserved",
        "EarlyRecognition",
    ];
    let one_of: Vec<Value> = kinds
        .iter()
        .map(|k| json!({"type": "object", "properties": {*k: {"type": "object"}}, "required": [k]}))
        .collect();
    schema(
        "mneme.LearnerEvent",
        "One event of the learner, externally tagged by its kind",
        json!({
            "timestamp": stamp(), "epoch": {"type": "integer", "minimum": 0},
            "frame": {"type": "integer", "minimum": 0}, "event": {"oneOf": one_of},
        }),
    )
}

/// Schema of `mneme.Memory` (the message itself is CBOR; this documents its top level).
pub fn memory_schema() -> Value {
    schema(
        "mneme.Memory",
        "The learner's whole memory (CBOR, RFC 8949): the serde form of mneme_learner::Memory",
        json!({
            "version": {"type": "integer"}, "dim": {"type": "integer"},
            "channels": {"type": "array", "items": {"type": "string"}}, "config": {"type": "object"},
            "calibration": {"type": ["object", "null"]}, "tree": {"type": "object"}, "graph": {"type": "object"},
            "segments": {"type": "array"}, "epochs": {"type": "integer"}, "counters": {"type": "object"},
        }),
    )
}
