//! Writing MCAP files: recordings, learner output and snapshots, one typed method per channel.

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use base64::Engine;
use mneme_kinematics::nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use mneme_kinematics::{Model, Pose};
use mneme_learner::Memory;
use serde::Serialize;
use serde_json::Value;

use crate::foxglove::{
    self, Color, Duration, FrameTransform, FrameTransforms, RobotDescription, SceneEntity, SceneUpdate,
    SpherePrimitive, TextPrimitive, Time,
};
use crate::messages::{
    self, EventMessage, FeatureFrame, GroundTruthSegment, MarkerFrame, PoseFrame, SegmentMessage, Stamp,
};
use crate::{MEMORY_ENCODING, RECORDING_FORMAT, Result, SNAPSHOT_FORMAT, SNAPSHOT_METADATA, StorageError, topics};

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Compression {
    /// zstd (level 3): the smallest files; the default for recordings.
    #[default]
    Zstd,
    /// lz4: faster, larger.
    Lz4,
    /// No compression.
    None,
}

/// How a file is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriterOptions {
    /// Chunk compression.
    pub compression: Compression,
    /// Target uncompressed chunk size (bytes).
    pub chunk_size: u64,
    /// MCAP profile string in the header.
    pub profile: &'static str,
    /// Group messages in (compressed, CRC-checked, indexed) chunks; without, messages are written
    /// directly, which saves a copy of every byte (snapshots: one large message).
    pub chunked: bool,
    /// Record the CRC-32 of the whole data section (one more pass over every byte; snapshots
    /// carry a CRC-32 of their payload instead).
    pub data_crc: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self { compression: Compression::Zstd, chunk_size: 1 << 20, profile: "", chunked: true, data_crc: true }
    }
}

/// Converts seconds to MCAP nanoseconds; negative or non-finite times are errors.
pub fn nanos(seconds: f64) -> Result<u64> {
    if !(0.0..4.0e9).contains(&seconds) {
        return Err(StorageError::Time(seconds));
    }
    Ok((seconds * 1e9).round() as u64)
}

/// What a snapshot message was written with (also stored as the `mneme.snapshot` metadata record).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SnapshotInfo {
    /// Bytes of the CBOR payload.
    pub bytes: u64,
    /// CRC-32 (IEEE) of the payload.
    pub crc32: u32,
    /// Sequence number of the message on `/mneme/memory`.
    pub sequence: u32,
}

struct Visual {
    link_names: Vec<String>,
    root_link: String,
    links: Vec<Isometry3<f64>>,
}

/// A typed MCAP writer for mneme's channels (see the crate docs for the channel table).
pub struct McapWriter<W: Write + Seek> {
    inner: mcap::Writer<W>,
    channels: HashMap<&'static str, u16>,
    sequences: HashMap<u16, u32>,
    buf: Vec<u8>,
    visual: Option<Visual>,
}

/// Rotation from the model's axes to Foxglove's Z-up world: +90 degrees about x for a Y-up model.
fn to_world(model: &Model) -> UnitQuaternion<f64> {
    if model.up.y > 0.5 {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2)
    } else {
        UnitQuaternion::identity()
    }
}

fn vec3(v: &Vector3<f64>) -> foxglove::Vector3 {
    foxglove::Vector3 { x: v.x, y: v.y, z: v.z }
}

fn quat(q: &UnitQuaternion<f64>) -> foxglove::Quaternion {
    foxglove::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

/// A qualitative palette for primitive ids (shared with the report).
pub fn primitive_color(id: u64) -> [f64; 3] {
    const PALETTE: [[f64; 3]; 10] = [
        [0.122, 0.467, 0.706],
        [1.0, 0.498, 0.055],
        [0.173, 0.627, 0.173],
        [0.839, 0.153, 0.157],
        [0.580, 0.404, 0.741],
        [0.549, 0.337, 0.294],
        [0.890, 0.467, 0.761],
        [0.498, 0.498, 0.498],
        [0.737, 0.741, 0.133],
        [0.090, 0.745, 0.812],
    ];
    PALETTE[(id % PALETTE.len() as u64) as usize]
}

impl<W: Write + Seek> McapWriter<W> {
    /// Starts a file on `w`.
    pub fn new(w: W, options: WriterOptions) -> Result<Self> {
        Self::with_buffer(w, options, Vec::new())
    }

    /// Starts a file on `w`, encoding messages in `buffer` (reused across files by callers that
    /// write large messages repeatedly, such as periodic snapshots; see [`Self::finish_with_buffer`]).
    pub fn with_buffer(w: W, options: WriterOptions, buffer: Vec<u8>) -> Result<Self> {
        let compression = match options.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        };
        let inner = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(options.chunk_size))
            .profile(options.profile)
            .use_chunks(options.chunked)
            .calculate_data_section_crc(options.data_crc)
            .library(format!("mneme {} ({RECORDING_FORMAT})", env!("CARGO_PKG_VERSION")))
            .create(w)?;
        Ok(Self { inner, channels: HashMap::new(), sequences: HashMap::new(), buf: buffer, visual: None })
    }

    fn channel(
        &mut self,
        topic: &'static str,
        schema_name: &str,
        schema: fn() -> Value,
        encoding: &str,
        metadata: impl FnOnce() -> BTreeMap<String, String>,
    ) -> Result<u16> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let text = serde_json::to_vec(&schema())?;
        let schema_id = self.inner.add_schema(schema_name, "jsonschema", &text)?;
        let id = self.inner.add_channel(schema_id, topic, encoding, &metadata())?;
        self.channels.insert(topic, id);
        Ok(id)
    }

    fn put(&mut self, channel: u16, log_time: u64) -> Result<u32> {
        let buf = std::mem::take(&mut self.buf);
        let written = self.put_bytes(channel, log_time, &buf);
        self.buf = buf;
        written
    }

    /// Writes `data` as the next message on `channel`; returns its sequence number.
    fn put_bytes(&mut self, channel: u16, log_time: u64, data: &[u8]) -> Result<u32> {
        let seq = self.sequences.entry(channel).or_insert(0);
        *seq += 1;
        let sequence = *seq;
        self.inner.write_to_known_channel(
            &mcap::records::MessageHeader { channel_id: channel, sequence, log_time, publish_time: log_time },
            data,
        )?;
        Ok(sequence)
    }

    fn put_json<T: Serialize>(&mut self, channel: u16, log_time: u64, message: &T) -> Result<u32> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, message)?;
        self.put(channel, log_time)
    }

    /// Declares the recorded model: writes `/robot_description` (a viewer URDF, see
    /// [`crate::viewer_urdf`]) and the same URDF as the attachment `robot_description.urdf`, and
    /// makes [`Self::write_pose`] also write `/tf`.
    pub fn add_robot(&mut self, model: &Model, log_time: u64) -> Result<()> {
        let urdf = crate::viewer_urdf(model);
        let ch = self.channel(
            topics::ROBOT_DESCRIPTION,
            "foxglove.RobotDescription",
            foxglove::robot_description_schema,
            "json",
            BTreeMap::new,
        )?;
        let description = RobotDescription {
            url: String::new(),
            format: "urdf".into(),
            data: base64::engine::general_purpose::STANDARD.encode(urdf.as_bytes()),
        };
        self.put_json(ch, log_time, &description)?;
        self.inner.attach(&mcap::Attachment {
            log_time,
            create_time: log_time,
            name: "robot_description.urdf".into(),
            media_type: "application/xml".into(),
            data: std::borrow::Cow::Borrowed(urdf.as_bytes()),
        })?;
        self.visual = Some(Visual {
            link_names: model.links.iter().map(|l| l.name.clone()).collect(),
            root_link: model.links[0].name.clone(),
            links: vec![Isometry3::identity(); model.links.len()],
        });
        Ok(())
    }

    /// Writes one pose on `/mneme/pose` and, once [`Self::add_robot`] was called, its link
    /// transforms on `/tf` (`world` -> root link -> every link, by forward kinematics).
    pub fn write_pose(&mut self, model: &Model, log_time: u64, index: u64, pose: &Pose) -> Result<()> {
        pose.validate(model)?;
        let layout = || pose_layout(model);
        let ch = self.channel(topics::POSE, "mneme.PoseFrame", messages::pose_schema, "json", layout)?;
        let frame = pose_frame(log_time, index, pose);
        self.put_json(ch, log_time, &frame)?;
        if self.visual.is_some() {
            self.write_transforms(model, log_time, pose)?;
        }
        Ok(())
    }

    /// Writes the reference pose of a physics playback on `/mneme/reference/pose` (same message and
    /// layout metadata as `/mneme/pose`, no transforms).
    pub fn write_reference_pose(&mut self, model: &Model, log_time: u64, index: u64, pose: &Pose) -> Result<()> {
        pose.validate(model)?;
        let layout = || pose_layout(model);
        let ch = self.channel(topics::REFERENCE_POSE, "mneme.PoseFrame", messages::pose_schema, "json", layout)?;
        let frame = pose_frame(log_time, index, pose);
        self.put_json(ch, log_time, &frame)?;
        Ok(())
    }

    /// Writes one playback tracking frame on `/mneme/playback` (`joints` names the errors; used once).
    pub fn write_playback_step(&mut self, step: &messages::PlaybackStep, joints: &[String]) -> Result<()> {
        let meta = || BTreeMap::from([("joints".to_string(), serde_json::to_string(joints).unwrap_or_default())]);
        let ch = self.channel(topics::PLAYBACK, "mneme.PlaybackStep", messages::playback_step_schema, "json", meta)?;
        self.put_json(ch, step.timestamp.nanos(), step)?;
        Ok(())
    }

    /// Writes one playback event on `/mneme/playback/events`.
    pub fn write_playback_event(&mut self, event: &messages::PlaybackEventMessage) -> Result<()> {
        let ch = self.channel(
            topics::PLAYBACK_EVENTS,
            "mneme.PlaybackEvent",
            messages::playback_event_schema,
            "json",
            BTreeMap::new,
        )?;
        self.put_json(ch, event.timestamp.nanos(), event)?;
        Ok(())
    }

    /// Writes the link transforms of `pose` on `/tf` (needs [`Self::add_robot`]).
    pub fn write_transforms(&mut self, model: &Model, log_time: u64, pose: &Pose) -> Result<()> {
        let ch = self.channel(
            topics::TF,
            "foxglove.FrameTransforms",
            foxglove::frame_transforms_schema,
            "json",
            BTreeMap::new,
        )?;
        let Some(visual) = self.visual.as_mut() else {
            return Err(StorageError::Usage("write_transforms needs add_robot first"));
        };
        model.forward_kinematics(pose, &mut visual.links)?;
        let timestamp = Time::from_nanos(log_time);
        let root = visual.links[0];
        let to_world = to_world(model);
        let mut transforms = Vec::with_capacity(visual.links.len());
        transforms.push(FrameTransform {
            timestamp,
            parent_frame_id: topics::WORLD_FRAME,
            child_frame_id: &visual.root_link,
            translation: vec3(&(to_world * root.translation.vector)),
            rotation: quat(&(to_world * root.rotation)),
        });
        for joint in &model.joints {
            let local = visual.links[joint.parent_link].inv_mul(&visual.links[joint.child_link]);
            transforms.push(FrameTransform {
                timestamp,
                parent_frame_id: &visual.link_names[joint.parent_link],
                child_frame_id: &visual.link_names[joint.child_link],
                translation: vec3(&local.translation.vector),
                rotation: quat(&local.rotation),
            });
        }
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, &FrameTransforms { transforms: &transforms })?;
        self.put(ch, log_time)?;
        Ok(())
    }

    /// Writes one feature frame on `/mneme/features` (`channels` names the values; used once).
    pub fn write_features(&mut self, log_time: u64, index: u64, values: &[f64], channels: &[String]) -> Result<()> {
        let meta = || BTreeMap::from([("channels".to_string(), serde_json::to_string(channels).unwrap_or_default())]);
        let ch = self.channel(topics::FEATURES, "mneme.FeatureFrame", messages::feature_schema, "json", meta)?;
        let frame = FeatureFrame { timestamp: Stamp::from_nanos(log_time), index, values: values.to_vec() };
        self.put_json(ch, log_time, &frame)?;
        Ok(())
    }

    /// Writes a marker frame on `/mneme/markers` and as spheres on `/markers`
    /// (`foxglove.SceneUpdate`, invalid markers grey).
    pub fn write_markers(
        &mut self,
        model: &Model,
        log_time: u64,
        index: u64,
        positions: &[Point3<f64>],
        valid: &[bool],
        names: &[String],
    ) -> Result<()> {
        if positions.len() != valid.len() || positions.len() != names.len() {
            return Err(StorageError::Usage("marker positions, flags and names must have one entry per marker"));
        }
        let meta = || BTreeMap::from([("markers".to_string(), serde_json::to_string(names).unwrap_or_default())]);
        let ch = self.channel(topics::MARKERS, "mneme.MarkerFrame", messages::marker_schema, "json", meta)?;
        let frame = MarkerFrame {
            timestamp: Stamp::from_nanos(log_time),
            index,
            positions: positions.iter().map(|p| [p.x, p.y, p.z]).collect(),
            valid: valid.to_vec(),
        };
        self.put_json(ch, log_time, &frame)?;
        let scene = self.channel(
            topics::MARKER_SCENE,
            "foxglove.SceneUpdate",
            foxglove::scene_update_schema,
            "json",
            BTreeMap::new,
        )?;
        let to_world = to_world(model);
        let d = 0.04 * model.scale.max(1e-9) / 0.25;
        let spheres = positions
            .iter()
            .zip(valid)
            .map(|(p, ok)| SpherePrimitive {
                pose: foxglove::Pose {
                    position: vec3(&(to_world * p.coords)),
                    orientation: foxglove::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 },
                },
                size: foxglove::Vector3 { x: d, y: d, z: d },
                color: if *ok {
                    Color { r: 0.1, g: 0.8, b: 0.3, a: 1.0 }
                } else {
                    Color { r: 0.5, g: 0.5, b: 0.5, a: 0.4 }
                },
            })
            .collect();
        let update = SceneUpdate {
            deletions: Vec::new(),
            entities: vec![entity("markers", topics::WORLD_FRAME, log_time, spheres, Vec::new())],
        };
        self.put_json(scene, log_time, &update)?;
        Ok(())
    }

    /// Writes a closed segment on `/mneme/segments`.
    pub fn write_segment(&mut self, segment: &SegmentMessage) -> Result<()> {
        let ch = self.channel(topics::SEGMENTS, "mneme.Segment", messages::segment_schema, "json", BTreeMap::new)?;
        self.put_json(ch, segment.timestamp.nanos(), segment)?;
        Ok(())
    }

    /// Writes a ground-truth segment on `/mneme/ground_truth` (`names` lists every label once).
    pub fn write_ground_truth(&mut self, segment: &GroundTruthSegment, names: &[String]) -> Result<()> {
        let meta = || BTreeMap::from([("labels".to_string(), serde_json::to_string(names).unwrap_or_default())]);
        let ch = self.channel(
            topics::GROUND_TRUTH,
            "mneme.GroundTruthSegment",
            messages::ground_truth_schema,
            "json",
            meta,
        )?;
        self.put_json(ch, segment.timestamp.nanos(), segment)?;
        Ok(())
    }

    /// Writes a learner event on `/mneme/events`.
    pub fn write_event(&mut self, event: &EventMessage) -> Result<()> {
        let ch = self.channel(topics::EVENTS, "mneme.LearnerEvent", messages::event_schema, "json", BTreeMap::new)?;
        self.put_json(ch, event.timestamp.nanos(), event)?;
        Ok(())
    }

    /// Writes a text label that follows the root link on `/labels` (`foxglove.SceneUpdate`), e.g. the
    /// primitive being performed; `color_key` picks its colour.
    pub fn write_label(&mut self, log_time: u64, text: &str, color_key: Option<u64>) -> Result<()> {
        let ch =
            self.channel(topics::LABELS, "foxglove.SceneUpdate", foxglove::scene_update_schema, "json", BTreeMap::new)?;
        let frame = self.visual.as_ref().map_or(topics::WORLD_FRAME.to_string(), |v| v.root_link.clone());
        let [r, g, b] = color_key.map_or([0.9, 0.9, 0.9], primitive_color);
        let text = TextPrimitive {
            pose: foxglove::Pose {
                position: foxglove::Vector3 { x: 0.0, y: 0.45, z: 0.0 },
                orientation: foxglove::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 },
            },
            billboard: true,
            font_size: 18.0,
            scale_invariant: true,
            color: Color { r, g, b, a: 1.0 },
            text: text.to_string(),
        };
        let mut e = entity("primitive", &frame, log_time, Vec::new(), vec![text]);
        e.frame_locked = true;
        self.put_json(ch, log_time, &SceneUpdate { deletions: Vec::new(), entities: vec![e] })?;
        Ok(())
    }

    /// Writes the whole memory on `/mneme/memory` (CBOR) followed by a `mneme.snapshot` metadata
    /// record with its format, memory version, length and CRC-32.
    pub fn write_memory(&mut self, log_time: u64, memory: &Memory) -> Result<SnapshotInfo> {
        let ch =
            self.channel(topics::MEMORY, "mneme.Memory", messages::memory_schema, MEMORY_ENCODING, BTreeMap::new)?;
        self.buf.clear();
        // Most of a memory is stored frames and model parameters: reserve for them up front so that
        // the buffer is not regrown (and its pages faulted in) several times.
        let floats = memory.tree.stored_frames() * memory.dim * 3 / 2 + 1024 * memory.tree.exemplars().len();
        self.buf.reserve(8 * floats + (1 << 20));
        ciborium::into_writer(memory, &mut self.buf).map_err(|e| StorageError::Encode(e.to_string()))?;
        let bytes = self.buf.len() as u64;
        // The message goes out while another thread computes its CRC-32; the metadata record that
        // carries the CRC follows the message (readers match the two by sequence number).
        let buf = std::mem::take(&mut self.buf);
        let (written, crc32) = std::thread::scope(|scope| {
            let crc = scope.spawn(|| crc32fast::hash(&buf));
            let written = self.put_bytes(ch, log_time, &buf);
            (written, crc.join().expect("CRC-32 thread"))
        });
        self.buf = buf;
        let sequence = written?;
        let metadata = mcap::records::Metadata {
            name: SNAPSHOT_METADATA.into(),
            metadata: BTreeMap::from([
                ("format".to_string(), SNAPSHOT_FORMAT.to_string()),
                ("memory_version".to_string(), memory.version.to_string()),
                ("bytes".to_string(), bytes.to_string()),
                ("crc32".to_string(), crc32.to_string()),
                ("sequence".to_string(), sequence.to_string()),
                ("log_time".to_string(), log_time.to_string()),
            ]),
        };
        self.inner.write_metadata(&metadata)?;
        Ok(SnapshotInfo { bytes, crc32, sequence })
    }

    /// Writes a free-form metadata record.
    pub fn write_metadata(&mut self, name: &str, metadata: BTreeMap<String, String>) -> Result<()> {
        self.inner.write_metadata(&mcap::records::Metadata { name: name.into(), metadata })?;
        Ok(())
    }

    /// Finishes the file (summary, indexes, footer) and returns the sink.
    pub fn finish(self) -> Result<W> {
        Ok(self.finish_with_buffer()?.0)
    }

    /// Finishes the file and returns the sink and the encoding buffer.
    pub fn finish_with_buffer(mut self) -> Result<(W, Vec<u8>)> {
        self.inner.finish()?;
        Ok((self.inner.into_inner(), self.buf))
    }
}

fn entity(
    id: &str,
    frame: &str,
    log_time: u64,
    spheres: Vec<SpherePrimitive>,
    texts: Vec<TextPrimitive>,
) -> SceneEntity {
    SceneEntity {
        timestamp: Time::from_nanos(log_time),
        frame_id: frame.to_string(),
        id: id.to_string(),
        lifetime: Duration { sec: 0, nsec: 0 },
        frame_locked: false,
        metadata: Vec::new(),
        arrows: [],
        cubes: [],
        spheres,
        cylinders: [],
        lines: [],
        triangles: [],
        texts,
        models: [],
    }
}

/// Channel metadata of a pose channel: model name, value layout and up axis.
fn pose_layout(model: &Model) -> BTreeMap<String, String> {
    let joints: Vec<Value> = model
        .joints
        .iter()
        .filter(|j| j.kind.num_values() > 0)
        .map(|j| {
            serde_json::json!({"joint": j.name, "kind": format!("{:?}", j.kind).split([' ', '{']).next().unwrap_or(""),
                         "offset": j.value_offset, "count": j.kind.num_values()})
        })
        .collect();
    BTreeMap::from([
        ("model".to_string(), model.name.clone()),
        ("layout".to_string(), Value::Array(joints).to_string()),
        ("up".to_string(), format!("{} {} {}", model.up.x, model.up.y, model.up.z)),
    ])
}

fn pose_frame(log_time: u64, index: u64, pose: &Pose) -> PoseFrame {
    let r = pose.root.rotation;
    PoseFrame {
        timestamp: Stamp::from_nanos(log_time),
        index,
        root_position: pose.root.translation.vector.into(),
        root_orientation: [r.w, r.i, r.j, r.k],
        values: pose.values.clone(),
    }
}
