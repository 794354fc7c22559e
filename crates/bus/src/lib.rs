//! The daemon's shared-memory interface on iceoryx2: fixed-size, `#[repr(C)]`, zero-copy payloads
//! with a version field, and the services they travel on.
//!
//! Services, all under one prefix (default `mneme`):
//!
//! | service | pattern | payload | direction |
//! |---|---|---|---|
//! | `<prefix>/poses` | publish-subscribe | [`PoseFrame`] (type name `mneme::PoseFrame`) | mocap -> daemon |
//! | `<prefix>/markers` | publish-subscribe | [`MarkerFrame`] (`mneme::MarkerFrame`) | mocap -> daemon |
//! | `<prefix>/wake` | event | (an event id, unused) | mocap -> daemon: "frames are waiting" |
//! | `<prefix>/events` | publish-subscribe | [`EventFrame`] (`mneme::EventFrame`) | daemon -> any number of subscribers |
//! | `<prefix>/control` | request-response | [`ControlRequest`] -> [`StatusReply`] | client <-> daemon |
//! | `<prefix>/query` | request-response | [`QueryRequest`] -> [`QueryReply`] | client <-> daemon: a primitive, the tree or the graph as JSON |
//! | `<prefix>/generate` | request-response | [`GenerateRequest`] -> [`GenerateReply`] | client <-> daemon: generate motion from the motion graph and perform it on the physics humanoid |
//!
//! Every payload starts with `version` ([`BUS_VERSION`]); a frame of another version is rejected and
//! counted. Pose values are laid out as root position (3), root orientation (w, x, y, z), then the
//! model's joint values ([`PoseFrame::from_pose`]); at most [`MAX_POSE_VALUES`]. The services are
//! opened with the QoS of [`pose_service`] and friends on both sides, so that publishers and the
//! daemon always agree.
//!
//! Between frames the daemon busy-polls around the time the next frame is due and otherwise sleeps
//! on `<prefix>/wake`: a publisher that notifies it after each send ([`InputPublisher`] does) wakes
//! it at once after a pause; one that does not is still read, at the daemon's next poll (`poll_us`,
//! though no sooner than a scheduler tick while the stream is paused) and then by the spin window.

use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;
use mneme_kinematics::nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use mneme_kinematics::{Model, Pose};
use thiserror::Error;

pub use iceoryx2;

/// The daemon's publisher of learner events.
pub type EventPublisher = Publisher<ipc::Service, EventFrame, ()>;

/// Version of every payload layout.
pub const BUS_VERSION: u16 = 1;
/// Most values in a pose frame (root 7 + joint values).
pub const MAX_POSE_VALUES: usize = 128;
/// Most markers in a marker frame.
pub const MAX_MARKERS: usize = 128;
/// Buffer of each subscriber (frames it can hold before the publisher must wait or drop).
pub const SUBSCRIBER_BUFFER: usize = 4096;

/// Errors of the bus layer.
#[derive(Debug, Error)]
pub enum BusError {
    /// iceoryx2 failed.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// A frame does not fit the model or the layout.
    #[error("frame: {0}")]
    Frame(String),
}

impl BusError {
    /// Wraps any iceoryx2 error.
    pub fn ipc(e: impl std::fmt::Debug) -> Self {
        Self::Ipc(format!("{e:?}"))
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, BusError>;

/// One pose of the tracked person (see the crate docs for the value layout).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("mneme::PoseFrame")]
pub struct PoseFrame {
    /// [`BUS_VERSION`].
    pub version: u16,
    /// Reserved (0).
    pub reserved: u16,
    /// Subject (person) id.
    pub subject: u32,
    /// Sequence number, +1 per frame of a stream.
    pub sequence: u64,
    /// Capture time (ns, any epoch, increasing).
    pub timestamp_ns: u64,
    /// Values used.
    pub len: u32,
    /// Padding (0).
    pub padding: u32,
    /// Root position, root orientation (w, x, y, z), joint values.
    pub values: [f64; MAX_POSE_VALUES],
}

impl Default for PoseFrame {
    fn default() -> Self {
        Self {
            version: BUS_VERSION,
            reserved: 0,
            subject: 0,
            sequence: 0,
            timestamp_ns: 0,
            len: 0,
            padding: 0,
            values: [0.0; MAX_POSE_VALUES],
        }
    }
}

impl PoseFrame {
    /// A frame of `pose`.
    pub fn from_pose(sequence: u64, timestamp_ns: u64, subject: u32, pose: &Pose) -> Result<Self> {
        let n = 7 + pose.values.len();
        if n > MAX_POSE_VALUES {
            return Err(BusError::Frame(format!("{n} values, at most {MAX_POSE_VALUES}")));
        }
        let mut f = Self { sequence, timestamp_ns, subject, len: n as u32, ..Self::default() };
        let t = pose.root.translation.vector;
        let q = pose.root.rotation;
        f.values[..7].copy_from_slice(&[t.x, t.y, t.z, q.w, q.i, q.j, q.k]);
        f.values[7..n].copy_from_slice(&pose.values);
        Ok(f)
    }

    /// The pose in this frame, into `pose` (no allocation once `pose` has the model's size).
    pub fn to_pose(&self, model: &Model, pose: &mut Pose) -> Result<()> {
        let n = self.len as usize;
        if n != 7 + model.num_values {
            return Err(BusError::Frame(format!("{n} values, the model takes {}", 7 + model.num_values)));
        }
        let v = &self.values[..n];
        let q = Quaternion::new(v[3], v[4], v[5], v[6]);
        let rotation = if (q.norm() - 1.0).abs() < 1e-9 {
            UnitQuaternion::new_unchecked(q)
        } else {
            UnitQuaternion::from_quaternion(q)
        };
        pose.root = Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), rotation);
        pose.values.clear();
        pose.values.extend_from_slice(&v[7..]);
        Ok(())
    }
}

/// 3-D markers with validity flags.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("mneme::MarkerFrame")]
pub struct MarkerFrame {
    /// [`BUS_VERSION`].
    pub version: u16,
    /// Reserved (0).
    pub reserved: u16,
    /// Subject id.
    pub subject: u32,
    /// Sequence number.
    pub sequence: u64,
    /// Capture time (ns).
    pub timestamp_ns: u64,
    /// Markers used.
    pub count: u32,
    /// Padding (0).
    pub padding: u32,
    /// Positions (model units and axes).
    pub positions: [[f64; 3]; MAX_MARKERS],
    /// 1 where the marker was seen.
    pub valid: [u8; MAX_MARKERS],
}

impl MarkerFrame {
    /// A frame of marker positions (`valid` per marker).
    pub fn new(sequence: u64, timestamp_ns: u64, subject: u32, positions: &[[f64; 3]], valid: &[bool]) -> Result<Self> {
        if positions.len() > MAX_MARKERS || valid.len() != positions.len() {
            return Err(BusError::Frame(format!(
                "{} markers with {} flags, at most {MAX_MARKERS}",
                positions.len(),
                valid.len()
            )));
        }
        let mut f = Self { sequence, timestamp_ns, subject, count: positions.len() as u32, ..Self::default() };
        f.positions[..positions.len()].copy_from_slice(positions);
        for (o, v) in f.valid.iter_mut().zip(valid) {
            *o = u8::from(*v);
        }
        Ok(f)
    }
}

impl Default for MarkerFrame {
    fn default() -> Self {
        Self {
            version: BUS_VERSION,
            reserved: 0,
            subject: 0,
            sequence: 0,
            timestamp_ns: 0,
            count: 0,
            padding: 0,
            positions: [[0.0; 3]; MAX_MARKERS],
            valid: [0; MAX_MARKERS],
        }
    }
}

/// Kinds of [`EventFrame`].
pub mod event_kind {
    /// A segment closed: `primitive` (or -1), frames `a` to `b` (exclusive), decided at `frame`.
    pub const SEGMENT_CLOSED: u16 = 1;
    /// Recognised as `primitive`.
    pub const PRIMITIVE_RECOGNIZED: u16 = 2;
    /// New primitive `primitive` under `a`.
    pub const PRIMITIVE_CREATED: u16 = 3;
    /// Node `primitive` gained child `a`.
    pub const NODE_SPLIT: u16 = 4;
    /// Nodes merged into `primitive` (`a` of them).
    pub const NODE_MERGED: u16 = 5;
    /// Transition `primitive` -> `a`.
    pub const TRANSITION: u16 = 6;
    /// Early recognition and prediction: best `primitive` with probability `value` after `a` frames
    /// of the open segment; `b` the most likely next primitive (-1: none). Sent every
    /// `early_every` frames of the learner configuration.
    pub const EARLY_RECOGNITION: u16 = 7;
}

/// One learner event.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mneme::EventFrame")]
pub struct EventFrame {
    /// [`BUS_VERSION`].
    pub version: u16,
    /// [`event_kind`].
    pub kind: u16,
    /// Epoch of the learner.
    pub epoch: u32,
    /// Frame index (within the epoch) the event belongs to.
    pub frame: u64,
    /// Capture time of that frame (ns).
    pub timestamp_ns: u64,
    /// Main primitive or node (-1: none).
    pub primitive: i64,
    /// Second id or count (see [`event_kind`]).
    pub a: i64,
    /// Third id (see [`event_kind`]; -1 when unused).
    pub b: i64,
    /// A value (share, distance).
    pub value: f64,
}

impl EventFrame {
    /// The frame of a learner event.
    pub fn of(event: &mneme_learner::LearnerEvent, epoch: u32, frame: u64, timestamp_ns: u64) -> Self {
        use mneme_learner::LearnerEvent as E;
        let id = |x: Option<u64>| x.map_or(-1, |v| v as i64);
        let mut b = -1;
        let (kind, primitive, a, value) = match event {
            E::SegmentClosed { segment, .. } => {
                b = segment.end as i64;
                (event_kind::SEGMENT_CLOSED, id(segment.primitive), segment.start as i64, 0.0)
            }
            E::PrimitiveRecognized { primitive, distances } => {
                (event_kind::PRIMITIVE_RECOGNIZED, *primitive as i64, 0, distances.last().copied().unwrap_or(0.0))
            }
            E::PrimitiveCreated { primitive, parent } => {
                (event_kind::PRIMITIVE_CREATED, *primitive as i64, *parent as i64, 0.0)
            }
            E::NodeSplit { node, child } => (event_kind::NODE_SPLIT, *node as i64, *child as i64, 0.0),
            E::NodeMerged { from, into } => (event_kind::NODE_MERGED, *into as i64, from.len() as i64, 0.0),
            E::TransitionObserved { from, to } => (event_kind::TRANSITION, *from as i64, *to as i64, 0.0),
            E::EarlyRecognition { frames, ranking, next, .. } => {
                b = next.map_or(-1, |n| n as i64);
                (
                    event_kind::EARLY_RECOGNITION,
                    ranking.first().map_or(-1, |r| r.0 as i64),
                    *frames as i64,
                    ranking.first().map_or(0.0, |r| r.1),
                )
            }
        };
        Self { version: BUS_VERSION, kind, epoch, frame, timestamp_ns, primitive, a, b, value }
    }
}

/// Control requests.
pub mod control {
    /// Reply with the status.
    pub const STATUS: u32 = 1;
    /// Write a snapshot now, then reply with the status.
    pub const SNAPSHOT: u32 = 2;
}

/// A request to the daemon.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mneme::ControlRequest")]
pub struct ControlRequest {
    /// [`BUS_VERSION`].
    pub version: u16,
    /// Reserved.
    pub reserved: u16,
    /// [`control`].
    pub kind: u32,
}

/// Reasons a frame is rejected (index into [`StatusReply::rejected`]).
pub mod reject {
    /// Unknown payload version.
    pub const VERSION: usize = 0;
    /// Wrong number of values for the model.
    pub const SIZE: usize = 1;
    /// NaN or infinite value, or a zero quaternion.
    pub const NON_FINITE: usize = 2;
    /// Time not after the previous frame's.
    pub const TIME_BACKWARDS: usize = 3;
    /// Sequence number already seen.
    pub const DUPLICATE: usize = 4;
    /// Number of reasons.
    pub const COUNT: usize = 5;
}

/// The daemon's status.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mneme::StatusReply")]
pub struct StatusReply {
    /// [`BUS_VERSION`].
    pub version: u16,
    /// Reserved.
    pub reserved: u16,
    /// 1 when the request was understood.
    pub ok: u32,
    /// Frames received on the poses service.
    pub received: u64,
    /// Frames handed to the learner.
    pub queued: u64,
    /// Frames the learner has processed.
    pub learned: u64,
    /// Frames dropped by the queue policy.
    pub dropped: u64,
    /// Rejected frames per [`reject`] reason.
    pub rejected: [u64; 8],
    /// Sequence gaps seen (frames missing upstream).
    pub gaps: u64,
    /// Gaps long enough to close the open segment.
    pub long_gaps: u64,
    /// Frames waiting in the queue.
    pub queue_len: u64,
    /// Segments closed.
    pub segments: u64,
    /// Primitives in the tree.
    pub primitives: u64,
    /// Transitions in the graph.
    pub edges: u64,
    /// Snapshots written since start.
    pub snapshots: u64,
    /// Sequence number of the last snapshot file (0: none).
    pub last_snapshot: u64,
    /// Seconds since start.
    pub uptime_s: f64,
    /// Frames whose timestamp was a wall-clock time (within a minute of the daemon's clock), the
    /// ones the latency percentiles are measured on (`mneme publish --stamp-now` sends such).
    pub latency_samples: u64,
    /// Publish-to-ingest latency, median (ns; upper edge of a 1/8-octave bucket).
    pub latency_p50_ns: u64,
    /// 99th percentile (ns).
    pub latency_p99_ns: u64,
    /// 99.9th percentile (ns).
    pub latency_p999_ns: u64,
    /// Largest latency seen (ns).
    pub latency_max_ns: u64,
    /// Resident memory of the daemon (bytes, from /proc/self/status; 0 where unavailable).
    pub rss_bytes: u64,
}

impl StatusReply {
    /// The status as the JSON document `mneme status --json` prints (and the Python client
    /// returns): counters, rejections by reason, latency percentiles, RSS.
    pub fn to_json(&self) -> serde_json::Value {
        let r = self.rejected;
        serde_json::json!({
            "received": self.received, "queued": self.queued, "learned": self.learned, "dropped": self.dropped,
            "rejected": {"version": r[reject::VERSION], "size": r[reject::SIZE], "non_finite": r[reject::NON_FINITE],
                         "time_backwards": r[reject::TIME_BACKWARDS], "duplicate": r[reject::DUPLICATE]},
            "gaps": self.gaps, "long_gaps": self.long_gaps, "queue_len": self.queue_len, "segments": self.segments,
            "primitives": self.primitives, "edges": self.edges, "snapshots": self.snapshots,
            "last_snapshot": self.last_snapshot, "uptime_s": self.uptime_s,
            "latency": {"samples": self.latency_samples, "p50_ns": self.latency_p50_ns, "p99_ns": self.latency_p99_ns,
                        "p999_ns": self.latency_p999_ns, "max_ns": self.latency_max_ns},
            "rss_bytes": self.rss_bytes,
        })
    }
}

/// Names of the [`event_kind`] codes (`"segment_closed"`, ...; `"unknown"` for others).
pub fn event_kind_name(kind: u16) -> &'static str {
    match kind {
        event_kind::SEGMENT_CLOSED => "segment_closed",
        event_kind::PRIMITIVE_RECOGNIZED => "primitive_recognized",
        event_kind::PRIMITIVE_CREATED => "primitive_created",
        event_kind::NODE_SPLIT => "node_split",
        event_kind::NODE_MERGED => "node_merged",
        event_kind::TRANSITION => "transition",
        event_kind::EARLY_RECOGNITION => "early_recognition",
        _ => "unknown",
    }
}

/// Bytes of the JSON document of a [`QueryReply`].
pub const QUERY_BYTES: usize = 65536;

/// What a [`QueryRequest`] asks for.
pub mod query {
    /// One primitive (or any tree node) by id: `mneme_learner::PrimitiveSummary`.
    pub const PRIMITIVE: u32 = 1;
    /// Every tree node: a list of `mneme_learner::NodeSummary`.
    pub const TREE: u32 = 2;
    /// The motion graph: `mneme_learner::GraphSummary`.
    pub const GRAPH: u32 = 3;
}

/// Outcomes of a query ([`QueryReply::status`]).
pub mod query_status {
    /// The document is complete.
    pub const OK: u32 = 0;
    /// Unknown version or kind.
    pub const BAD_REQUEST: u32 = 1;
    /// No node with that id.
    pub const UNKNOWN_ID: u32 = 2;
    /// The document did not fit in [`super::QUERY_BYTES`] and was cut.
    pub const TRUNCATED: u32 = 3;
}

/// A question about the daemon's memory.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mneme::QueryRequest")]
pub struct QueryRequest {
    /// [`BUS_VERSION`].
    pub version: u16,
    /// Reserved.
    pub reserved: u16,
    /// [`query`].
    pub kind: u32,
    /// The primitive, for [`query::PRIMITIVE`].
    pub id: u64,
}

/// The answer: a JSON document (UTF-8) in `json[..len]`.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("mneme::QueryReply")]
pub struct QueryReply {
    /// [`BUS_VERSION`].
    pub version: u16,
    /// Reserved.
    pub reserved: u16,
    /// [`query_status`].
    pub status: u32,
    /// Bytes used in `json`.
    pub len: u32,
    /// Reserved.
    pub reserved2: u32,
    /// The document (an error message when `status` is not OK or TRUNCATED).
    pub json: [u8; QUERY_BYTES],
}

impl QueryReply {
    /// A reply holding `text` (cut to [`QUERY_BYTES`], with status TRUNCATED, when longer).
    pub fn with_text(status: u32, text: &str) -> Self {
        let mut reply =
            Self { version: BUS_VERSION, reserved: 0, status, len: 0, reserved2: 0, json: [0; QUERY_BYTES] };
        let mut end = text.len().min(QUERY_BYTES);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        if end < text.len() && status == query_status::OK {
            reply.status = query_status::TRUNCATED;
        }
        reply.json[..end].copy_from_slice(&text.as_bytes()[..end]);
        reply.len = end as u32;
        reply
    }

    /// The text it holds.
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.json[..(self.len as usize).min(QUERY_BYTES)]).into_owned()
    }
}

/// Most primitives a [`GenerateReply`] lists (a longer walk is truncated in the reply, not in the file).
pub const MAX_WALK: usize = 64;
/// Bytes of the text fields of a [`GenerateReply`] (UTF-8, NUL-padded).
pub const TEXT_BYTES: usize = 256;

/// Outcomes of a generate request ([`GenerateReply::status`]).
pub mod generate_status {
    /// Generated, played and written.
    pub const OK: u32 = 0;
    /// Unknown version or out-of-range fields.
    pub const BAD_REQUEST: u32 = 1;
    /// The memory has no transitions to walk yet.
    pub const NOTHING_LEARNED: u32 = 2;
    /// Generation, playback or writing failed (see the message).
    pub const FAILED: u32 = 3;
}

/// Root modes of a generate request (see `mneme_playback::RootMode`).
pub mod root_mode {
    /// Pinned pelvis.
    pub const FIXED: u32 = 0;
    /// Pelvis servoed along the generated root motion.
    pub const KINEMATIC: u32 = 1;
    /// Free on the ground.
    pub const FREE: u32 = 2;
}

/// Generate `steps` primitives from the motion graph and perform them on the physics humanoid.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("mneme::GenerateRequest")]
pub struct GenerateRequest {
    /// [`BUS_VERSION`].
    pub version: u16,
    /// Reserved.
    pub reserved: u16,
    /// [`root_mode`].
    pub root: u32,
    /// Primitives to generate (1..=1000).
    pub steps: u32,
    /// Reserved.
    pub reserved2: u32,
    /// Start primitive; `u64::MAX` for the one with the most observed transitions out.
    pub start: u64,
    /// Seed of a sampled walk; `u64::MAX` to follow the most probable transitions.
    pub seed: u64,
}

impl Default for GenerateRequest {
    fn default() -> Self {
        Self {
            version: BUS_VERSION,
            reserved: 0,
            root: root_mode::KINEMATIC,
            steps: 10,
            reserved2: 0,
            start: u64::MAX,
            seed: u64::MAX,
        }
    }
}

/// What a generate request produced.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("mneme::GenerateReply")]
pub struct GenerateReply {
    /// [`BUS_VERSION`].
    pub version: u16,
    /// Reserved.
    pub reserved: u16,
    /// [`generate_status`].
    pub status: u32,
    /// Primitives walked (the first [`MAX_WALK`] are in `walk`).
    pub walk_len: u32,
    /// Reserved.
    pub reserved2: u32,
    /// The primitives walked.
    pub walk: [u64; MAX_WALK],
    /// Physics steps simulated.
    pub steps: u64,
    /// Duration of the generated motion (s).
    pub duration_s: f64,
    /// Mean over joints of the per-joint tracking RMS (rad).
    pub mean_rms: f64,
    /// Root position tracking RMS (m).
    pub root_rms: f64,
    /// Time of the first fall (s), negative when there was none.
    pub fell_at_s: f64,
    /// Simulated time over wall time.
    pub realtime_factor: f64,
    /// The playback MCAP written (UTF-8, NUL-padded).
    pub path: [u8; TEXT_BYTES],
    /// What went wrong, for a failed request (UTF-8, NUL-padded).
    pub message: [u8; TEXT_BYTES],
}

impl Default for GenerateReply {
    fn default() -> Self {
        Self {
            version: BUS_VERSION,
            reserved: 0,
            status: generate_status::FAILED,
            walk_len: 0,
            reserved2: 0,
            walk: [0; MAX_WALK],
            steps: 0,
            duration_s: 0.0,
            mean_rms: 0.0,
            root_rms: 0.0,
            fell_at_s: -1.0,
            realtime_factor: 0.0,
            path: [0; TEXT_BYTES],
            message: [0; TEXT_BYTES],
        }
    }
}

/// Writes `text` into a NUL-padded field, cut at a character boundary if too long.
pub fn set_text(field: &mut [u8; TEXT_BYTES], text: &str) {
    let mut end = text.len().min(TEXT_BYTES);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    field.fill(0);
    field[..end].copy_from_slice(&text.as_bytes()[..end]);
}

/// Reads a NUL-padded text field.
pub fn text(field: &[u8; TEXT_BYTES]) -> String {
    let end = field.iter().position(|&b| b == 0).unwrap_or(TEXT_BYTES);
    String::from_utf8_lossy(&field[..end]).into_owned()
}

/// Service names under a prefix.
#[derive(Debug, Clone)]
pub struct ServiceNames {
    /// `<prefix>/poses`.
    pub poses: String,
    /// `<prefix>/markers`.
    pub markers: String,
    /// `<prefix>/wake`.
    pub wake: String,
    /// `<prefix>/events`.
    pub events: String,
    /// `<prefix>/control`.
    pub control: String,
    /// `<prefix>/generate`.
    pub generate: String,
    /// `<prefix>/query`.
    pub query: String,
}

impl ServiceNames {
    /// The names under `prefix`.
    pub fn new(prefix: &str) -> Self {
        Self {
            poses: format!("{prefix}/poses"),
            markers: format!("{prefix}/markers"),
            wake: format!("{prefix}/wake"),
            events: format!("{prefix}/events"),
            control: format!("{prefix}/control"),
            generate: format!("{prefix}/generate"),
            query: format!("{prefix}/query"),
        }
    }
}

fn name(s: &str) -> Result<ServiceName> {
    ServiceName::new(s).map_err(BusError::ipc)
}

/// A node that handles termination signals itself (its `wait` reports them) when `signals`.
pub fn node(signals: bool) -> Result<Node<ipc::Service>> {
    // iceoryx2 logs to stdout; keep it to errors unless IOX2_LOG_LEVEL says otherwise.
    set_log_level_from_env_or(LogLevel::Error);
    let mode = if signals { SignalHandlingMode::HandleTerminationRequests } else { SignalHandlingMode::Disabled };
    NodeBuilder::new().signal_handling_mode(mode).create::<ipc::Service>().map_err(BusError::ipc)
}

/// An input service (poses, markers): no overflow, so a full subscriber makes publishers wait or
/// drop, by their own back-pressure strategy.
fn input_service<T: std::fmt::Debug + ZeroCopySend>(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<PubSubFactory<ipc::Service, T, ()>> {
    node.service_builder(&name(service)?)
        .publish_subscribe::<T>()
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .max_publishers(8)
        .max_subscribers(8)
        .open_or_create()
        .map_err(BusError::ipc)
}

/// The poses service (see [`input_service`]).
pub fn pose_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<PubSubFactory<ipc::Service, PoseFrame, ()>> {
    input_service(node, &names.poses)
}

/// The markers service (the same QoS as the poses service).
pub fn marker_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<PubSubFactory<ipc::Service, MarkerFrame, ()>> {
    input_service(node, &names.markers)
}

/// The wake-up event service of the input services: publishers notify it after sending, the
/// daemon's ingest waits on it (with its poll period as the timeout).
pub fn wake_service(node: &Node<ipc::Service>, names: &ServiceNames) -> Result<EventFactory<ipc::Service>> {
    node.service_builder(&name(&names.wake)?)
        .event()
        .max_notifiers(32)
        .max_listeners(4)
        .open_or_create()
        .map_err(BusError::ipc)
}

/// The daemon's side of [`wake_service`].
pub fn wake_listener(factory: &EventFactory<ipc::Service>) -> Result<Listener<ipc::Service>> {
    factory.listener_builder().create().map_err(BusError::ipc)
}

/// How long a new [`InputPublisher`] lets running subscribers connect to it before its first
/// frame. With iceoryx2 0.10 a subscriber that already runs when a publisher appears can miss
/// every sample sent before it has attached to the new publisher, although the sends report
/// delivery: a daemon started first and `mneme publish --speed max` right after lost all 318
/// frames of a recording in 8 of 18 runs here, none in 22 runs with a 200 ms pause. The daemon
/// attaches at its next poll (a few milliseconds; the wake-up sent on creation shortens it).
pub const CONNECT_SETTLE: std::time::Duration = std::time::Duration::from_millis(200);

/// A publisher of poses and marker frames that wakes the daemon after each send: lossless (it waits
/// while the daemon's buffer is full) and ingested at once rather than at the daemon's next poll.
/// Its first frame waits until [`CONNECT_SETTLE`] has passed since it was created.
pub struct InputPublisher {
    poses: PubSubFactory<ipc::Service, PoseFrame, ()>,
    markers: PubSubFactory<ipc::Service, MarkerFrame, ()>,
    pose_publisher: Publisher<ipc::Service, PoseFrame, ()>,
    marker_publisher: Publisher<ipc::Service, MarkerFrame, ()>,
    wake: Notifier<ipc::Service>,
    /// When the first frame may go out, and whether that time has been waited for.
    settled_at: std::time::Instant,
    settled: std::sync::atomic::AtomicBool,
}

impl InputPublisher {
    /// Opens (or creates) the input services under `names` on `node`.
    pub fn new(node: &Node<ipc::Service>, names: &ServiceNames) -> Result<Self> {
        let poses = pose_service(node, names)?;
        let markers = marker_service(node, names)?;
        let pose_publisher = pose_publisher(&poses)?;
        let marker_publisher = markers
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(BusError::ipc)?;
        let wake = wake_service(node, names)?.notifier_builder().create().map_err(BusError::ipc)?;
        let publisher = Self {
            poses,
            markers,
            pose_publisher,
            marker_publisher,
            wake,
            settled_at: std::time::Instant::now() + CONNECT_SETTLE,
            settled: std::sync::atomic::AtomicBool::new(false),
        };
        // Wakes a waiting daemon, whose next poll attaches it to the new publishers.
        publisher.notify();
        Ok(publisher)
    }

    /// Waits (once) until subscribers have had [`CONNECT_SETTLE`] to attach. The first send does
    /// it anyway; a caller that stamps frames with their send time calls it first, so that the
    /// wait does not count as latency.
    pub fn settle(&self) {
        if !self.settled.load(std::sync::atomic::Ordering::Relaxed) {
            let now = std::time::Instant::now();
            if self.settled_at > now {
                std::thread::sleep(self.settled_at - now);
            }
            self.settled.store(true, std::sync::atomic::Ordering::Relaxed);
        }
    }

    /// Sends one pose frame and wakes the daemon.
    pub fn send_pose(&self, frame: PoseFrame) -> Result<()> {
        self.settle();
        self.pose_publisher.send_copy(frame).map_err(BusError::ipc)?;
        self.notify();
        Ok(())
    }

    /// Sends one marker frame and wakes the daemon.
    pub fn send_markers(&self, frame: MarkerFrame) -> Result<()> {
        self.settle();
        self.marker_publisher.send_copy(frame).map_err(BusError::ipc)?;
        self.notify();
        Ok(())
    }

    /// Sends one pose frame stamped by `stamp` (wall-clock nanoseconds) in shared memory right
    /// before the send, after the sample was loaned and filled, then wakes the daemon. The stamp
    /// then times the publish itself (the send, the daemon noticing and taking the sample), not
    /// the publisher's loan and copy, which the daemon's latency figures should not include.
    pub fn send_pose_stamped(&self, frame: PoseFrame, stamp: impl FnOnce() -> u64) -> Result<()> {
        self.settle();
        send_stamped(&self.pose_publisher, frame, |f| &mut f.timestamp_ns, stamp)?;
        self.notify();
        Ok(())
    }

    /// [`Self::send_pose_stamped`] for a marker frame.
    pub fn send_markers_stamped(&self, frame: MarkerFrame, stamp: impl FnOnce() -> u64) -> Result<()> {
        self.settle();
        send_stamped(&self.marker_publisher, frame, |f| &mut f.timestamp_ns, stamp)?;
        self.notify();
        Ok(())
    }

    /// Subscribers of the poses service (the daemon is one).
    pub fn pose_subscribers(&self) -> usize {
        self.poses.dynamic_config().number_of_subscribers()
    }

    /// Subscribers of the markers service.
    pub fn marker_subscribers(&self) -> usize {
        self.markers.dynamic_config().number_of_subscribers()
    }

    /// Wakes the daemon. A failed wake-up (say, of a daemon that was killed) is no error: the
    /// frame was delivered and is read at the next poll.
    fn notify(&self) {
        let _ = self.wake.notify();
    }
}

/// The events service (overflowing: slow subscribers lose the oldest events, never the daemon).
pub fn event_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<PubSubFactory<ipc::Service, EventFrame, ()>> {
    node.service_builder(&name(&names.events)?)
        .publish_subscribe::<EventFrame>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .max_subscribers(16)
        .open_or_create()
        .map_err(BusError::ipc)
}

/// A request-response service of the daemon by name, with both sides' types.
fn request_response<Req, Res>(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<ReqResFactory<ipc::Service, Req, (), Res, ()>>
where
    Req: std::fmt::Debug + ZeroCopySend + 'static,
    Res: std::fmt::Debug + ZeroCopySend + 'static,
{
    node.service_builder(&name(service)?).request_response::<Req, Res>().open_or_create().map_err(BusError::ipc)
}

/// The control service.
pub fn control_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<ReqResFactory<ipc::Service, ControlRequest, (), StatusReply, ()>> {
    request_response(node, &names.control)
}

/// The generate service (request-response; a request may take seconds: the daemon answers when the
/// motion has been generated, played and written).
pub fn generate_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<ReqResFactory<ipc::Service, GenerateRequest, (), GenerateReply, ()>> {
    request_response(node, &names.generate)
}

/// The query service (request-response).
pub fn query_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<ReqResFactory<ipc::Service, QueryRequest, (), QueryReply, ()>> {
    request_response(node, &names.query)
}

/// Sends `request` on the request-response service `service` and waits up to `timeout` for the
/// one reply.
fn request_once<Req, Res>(service: &str, request: Req, timeout: std::time::Duration) -> Result<Res>
where
    Req: std::fmt::Debug + ZeroCopySend + Copy + 'static,
    Res: std::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    let node = node(false)?;
    let factory = request_response::<Req, Res>(&node, service)?;
    let client = factory.client_builder().create().map_err(BusError::ipc)?;
    let started = std::time::Instant::now();
    let pending = client.send_copy(request).map_err(BusError::ipc)?;
    while started.elapsed() < timeout {
        if let Some(reply) = pending.receive().map_err(BusError::ipc)? {
            return Ok(*reply);
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    Err(BusError::Ipc(format!("no reply on {service} within {timeout:?} (is mnemed running?)")))
}

/// Sends one query and waits up to `timeout` for the reply.
pub fn request_query(prefix: &str, request: QueryRequest, timeout: std::time::Duration) -> Result<QueryReply> {
    request_once(&ServiceNames::new(prefix).query, request, timeout)
}

/// Sends one generate request and waits up to `timeout` for the reply.
pub fn request_generate(prefix: &str, request: GenerateRequest, timeout: std::time::Duration) -> Result<GenerateReply> {
    request_once(&ServiceNames::new(prefix).generate, request, timeout)
}

/// A publisher of poses that waits for the daemon when its buffer is full (lossless replay).
pub fn pose_publisher(
    factory: &PubSubFactory<ipc::Service, PoseFrame, ()>,
) -> Result<Publisher<ipc::Service, PoseFrame, ()>> {
    factory
        .publisher_builder()
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(BusError::ipc)
}

/// A subscriber of poses.
pub fn pose_subscriber(
    factory: &PubSubFactory<ipc::Service, PoseFrame, ()>,
) -> Result<Subscriber<ipc::Service, PoseFrame, ()>> {
    factory.subscriber_builder().buffer_size(SUBSCRIBER_BUFFER).create().map_err(BusError::ipc)
}

/// Sends one control request and waits up to `timeout` for the reply.
pub fn request_status(prefix: &str, kind: u32, timeout: std::time::Duration) -> Result<StatusReply> {
    let request = ControlRequest { version: BUS_VERSION, reserved: 0, kind };
    request_once(&ServiceNames::new(prefix).control, request, timeout)
}

/// Loans a sample, writes `frame` into it, sets the field `time` points at to `stamp()` and
/// sends it (see [`InputPublisher::send_pose_stamped`]).
fn send_stamped<T: Copy + std::fmt::Debug + ZeroCopySend>(
    publisher: &Publisher<ipc::Service, T, ()>,
    frame: T,
    time: impl FnOnce(&mut T) -> &mut u64,
    stamp: impl FnOnce() -> u64,
) -> Result<()> {
    let mut sample = publisher.loan_uninit().map_err(BusError::ipc)?.write_payload(frame);
    *time(sample.payload_mut()) = stamp();
    sample.send().map_err(BusError::ipc)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_input_publisher_delivers_every_frame_in_order() {
        let names = ServiceNames::new(&format!("mneme_bus_test_{}", std::process::id()));
        let node = node(false).unwrap();
        let poses = pose_subscriber(&pose_service(&node, &names).unwrap()).unwrap();
        let markers = marker_service(&node, &names).unwrap().subscriber_builder().create().unwrap();
        let publisher = InputPublisher::new(&node, &names).unwrap();
        publisher.settle();
        // The subscribers attach to the new publishers when they next look.
        assert!(poses.receive().unwrap().is_none() && markers.receive().unwrap().is_none());
        let xyz = [[0.1, 0.2, 0.3], [f64::NAN, 0.0, 0.0]];
        for k in 0..6u64 {
            let frame = PoseFrame { sequence: k, timestamp_ns: 1000 + k, len: 3, ..PoseFrame::default() };
            publisher.send_pose(frame).unwrap();
            publisher.send_markers(MarkerFrame::new(k, 2000 + k, 7, &xyz, &[true, false]).unwrap()).unwrap();
            if k == 2 {
                // A pause, as between the frames of a rig.
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
        }
        let mut got = Vec::new();
        while let Some(sample) = poses.receive().unwrap() {
            got.push((sample.sequence, sample.timestamp_ns, sample.len));
        }
        assert_eq!(got, (0..6).map(|k| (k, 1000 + k, 3)).collect::<Vec<_>>());
        let mut got = Vec::new();
        while let Some(sample) = markers.receive().unwrap() {
            assert_eq!((sample.count, sample.subject, sample.valid[0], sample.valid[1]), (2, 7, 1, 0));
            assert_eq!(sample.positions[0], [0.1, 0.2, 0.3]);
            got.push(sample.sequence);
        }
        assert_eq!(got, (0..6).collect::<Vec<_>>());
    }
}
