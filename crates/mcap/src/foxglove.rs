//! Foxglove's well-known schemas, as JSON messages (schema encoding `jsonschema`, message encoding
//! `json`), so that Foxglove shows the humanoid, markers and labels without a plugin.
//!
//! The serde types carry exactly the fields of Foxglove's schemas (`foxglove.FrameTransforms`,
//! `foxglove.SceneUpdate`, `foxglove.RobotDescription`); the JSON Schema documents registered with
//! each channel are built here with the same titles, field names, types and `required` lists
//! (checked against the `foxglove-schemas-protobuf` package in the Python tests).

use serde::Serialize;
use serde_json::{Value, json};

/// `time`: seconds and nanoseconds since the epoch of the recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Time {
    /// Whole seconds.
    pub sec: u32,
    /// Nanoseconds, below 1e9.
    pub nsec: u32,
}

impl Time {
    /// From nanoseconds.
    pub fn from_nanos(ns: u64) -> Self {
        Self { sec: (ns / 1_000_000_000) as u32, nsec: (ns % 1_000_000_000) as u32 }
    }
}

/// `foxglove.Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `foxglove.Quaternion` (x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

/// `foxglove.Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Pose {
    /// Position.
    pub position: Vector3,
    /// Orientation.
    pub orientation: Quaternion,
}

/// `foxglove.Color` (components in [0, 1]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Color {
    /// Red.
    pub r: f64,
    /// Green.
    pub g: f64,
    /// Blue.
    pub b: f64,
    /// Alpha.
    pub a: f64,
}

/// `foxglove.FrameTransform`: the pose of `child_frame_id` in `parent_frame_id`.
#[derive(Debug, Clone, Serialize)]
pub struct FrameTransform<'a> {
    /// Time of the transform.
    pub timestamp: Time,
    /// Parent frame.
    pub parent_frame_id: &'a str,
    /// Child frame.
    pub child_frame_id: &'a str,
    /// Child origin in the parent frame.
    pub translation: Vector3,
    /// Child orientation in the parent frame.
    pub rotation: Quaternion,
}

/// `foxglove.FrameTransforms`.
#[derive(Debug, Clone, Serialize)]
pub struct FrameTransforms<'a> {
    /// The transforms.
    pub transforms: &'a [FrameTransform<'a>],
}

/// `foxglove.SpherePrimitive`.
#[derive(Debug, Clone, Serialize)]
pub struct SpherePrimitive {
    /// Centre and orientation.
    pub pose: Pose,
    /// Diameters along each axis.
    pub size: Vector3,
    /// Colour.
    pub color: Color,
}

/// `foxglove.TextPrimitive`.
#[derive(Debug, Clone, Serialize)]
pub struct TextPrimitive {
    /// Position of the text.
    pub pose: Pose,
    /// Always face the camera.
    pub billboard: bool,
    /// Height of a line.
    pub font_size: f64,
    /// `font_size` in pixels (true) or world units (false).
    pub scale_invariant: bool,
    /// Colour.
    pub color: Color,
    /// The text.
    pub text: String,
}

/// `foxglove.KeyValuePair`.
#[derive(Debug, Clone, Serialize)]
pub struct KeyValuePair {
    /// Key.
    pub key: String,
    /// Value.
    pub value: String,
}

/// `duration` (seconds may be negative in Foxglove's schema; zero = forever).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Duration {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds.
    pub nsec: u32,
}

/// An empty array of a primitive type mneme does not emit (arrows, cubes, cylinders, lines,
/// triangles, models): Foxglove requires the field.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Unused;

/// `foxglove.SceneEntity` with the primitive kinds mneme uses (spheres, texts); the others are
/// present and empty.
#[derive(Debug, Clone, Serialize)]
pub struct SceneEntity {
    /// Time of the entity.
    pub timestamp: Time,
    /// Frame the primitives are expressed in.
    pub frame_id: String,
    /// Entity id: replaces an earlier entity with the same id on the topic.
    pub id: String,
    /// Lifetime (zero = until replaced).
    pub lifetime: Duration,
    /// Follow `frame_id` as it moves.
    pub frame_locked: bool,
    /// Free-form metadata.
    pub metadata: Vec<KeyValuePair>,
    /// Unused.
    pub arrows: [Unused; 0],
    /// Unused.
    pub cubes: [Unused; 0],
    /// Spheres.
    pub spheres: Vec<SpherePrimitive>,
    /// Unused.
    pub cylinders: [Unused; 0],
    /// Unused.
    pub lines: [Unused; 0],
    /// Unused.
    pub triangles: [Unused; 0],
    /// Texts.
    pub texts: Vec<TextPrimitive>,
    /// Unused.
    pub models: [Unused; 0],
}

/// `foxglove.SceneEntityDeletion`.
#[derive(Debug, Clone, Serialize)]
pub struct SceneEntityDeletion {
    /// Delete entities older than this.
    pub timestamp: Time,
    /// 0 = matching id, 1 = all.
    #[serde(rename = "type")]
    pub kind: u8,
    /// Id for `kind` 0.
    pub id: String,
}

/// `foxglove.SceneUpdate`.
#[derive(Debug, Clone, Serialize)]
pub struct SceneUpdate {
    /// Deletions.
    pub deletions: Vec<SceneEntityDeletion>,
    /// Entities added or replaced.
    pub entities: Vec<SceneEntity>,
}

/// `foxglove.RobotDescription` (`data` base64-encoded, as JSON carries bytes).
#[derive(Debug, Clone, Serialize)]
pub struct RobotDescription {
    /// Location of the description (empty: embedded).
    pub url: String,
    /// `urdf`.
    pub format: String,
    /// The description, base64.
    pub data: String,
}

fn number() -> Value {
    json!({"type": "number"})
}

fn object(title: &str, properties: Value, required: &[&str]) -> Value {
    json!({"title": title, "type": "object", "properties": properties, "required": required})
}

fn time(title: &str) -> Value {
    json!({"type": "object", "title": title, "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    }})
}

fn duration() -> Value {
    json!({"type": "object", "title": "duration", "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    }})
}

/// Schema of `foxglove.Vector3` (also used for `foxglove.Point3` with its own title).
pub(crate) fn vector3(title: &str) -> Value {
    object(title, json!({"x": number(), "y": number(), "z": number()}), &["x", "y", "z"])
}

fn quaternion() -> Value {
    object(
        "foxglove.Quaternion",
        json!({"x": number(), "y": number(), "z": number(), "w": number()}),
        &["x", "y", "z", "w"],
    )
}

fn pose() -> Value {
    object(
        "foxglove.Pose",
        json!({"position": vector3("foxglove.Vector3"), "orientation": quaternion()}),
        &["position", "orientation"],
    )
}

fn color() -> Value {
    object("foxglove.Color", json!({"r": number(), "g": number(), "b": number(), "a": number()}), &["r", "g", "b", "a"])
}

fn array(items: Value) -> Value {
    json!({"type": "array", "items": items})
}

fn with_meta(mut schema: Value) -> Value {
    schema["$comment"] = json!(
        "Field-for-field the Foxglove schema of this title (https://docs.foxglove.dev/docs/sdk/schemas), written by mneme"
    );
    schema
}

/// JSON Schema of `foxglove.FrameTransforms`.
pub fn frame_transforms_schema() -> Value {
    let transform = object(
        "foxglove.FrameTransform",
        json!({
            "timestamp": time("time"),
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": vector3("foxglove.Vector3"),
            "rotation": quaternion(),
        }),
        &["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
    );
    with_meta(object("foxglove.FrameTransforms", json!({"transforms": array(transform)}), &["transforms"]))
}

/// JSON Schema of `foxglove.RobotDescription`.
pub fn robot_description_schema() -> Value {
    with_meta(object(
        "foxglove.RobotDescription",
        json!({
            "url": {"type": "string"},
            "format": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
        }),
        &["url", "format", "data"],
    ))
}

/// JSON Schema of `foxglove.SceneUpdate` (every primitive kind described, as in Foxglove's).
pub fn scene_update_schema() -> Value {
    let deletion = object(
        "foxglove.SceneEntityDeletion",
        json!({
            "timestamp": time("time"),
            "type": {"title": "foxglove.SceneEntityDeletionType", "oneOf": [
                {"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}
            ]},
            "id": {"type": "string"},
        }),
        &["timestamp", "type", "id"],
    );
    let arrow = object(
        "foxglove.ArrowPrimitive",
        json!({"pose": pose(), "shaft_length": number(), "shaft_diameter": number(), "head_length": number(),
               "head_diameter": number(), "color": color()}),
        &["pose", "shaft_length", "shaft_diameter", "head_length", "head_diameter", "color"],
    );
    let cube = object(
        "foxglove.CubePrimitive",
        json!({"pose": pose(), "size": vector3("foxglove.Vector3"), "color": color()}),
        &["pose", "size", "color"],
    );
    let sphere = object(
        "foxglove.SpherePrimitive",
        json!({"pose": pose(), "size": vector3("foxglove.Vector3"), "color": color()}),
        &["pose", "size", "color"],
    );
    let cylinder = object(
        "foxglove.CylinderPrimitive",
        json!({"pose": pose(), "size": vector3("foxglove.Vector3"), "bottom_scale": number(), "top_scale": number(),
               "color": color()}),
        &["pose", "size", "bottom_scale", "top_scale", "color"],
    );
    let indices = array(json!({"type": "integer", "minimum": 0}));
    let line = object(
        "foxglove.LinePrimitive",
        json!({
            "type": {"title": "foxglove.LineType", "oneOf": [
                {"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1}, {"title": "LINE_LIST", "const": 2}
            ]},
            "pose": pose(), "thickness": number(), "scale_invariant": {"type": "boolean"},
            "points": array(vector3("foxglove.Point3")), "color": color(), "colors": array(color()),
            "indices": indices.clone(),
        }),
        &["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"],
    );
    let triangles = object(
        "foxglove.TriangleListPrimitive",
        json!({"pose": pose(), "points": array(vector3("foxglove.Point3")), "color": color(),
               "colors": array(color()), "indices": indices}),
        &["pose", "points", "color", "colors", "indices"],
    );
    let text = object(
        "foxglove.TextPrimitive",
        json!({"pose": pose(), "billboard": {"type": "boolean"}, "font_size": number(),
               "scale_invariant": {"type": "boolean"}, "color": color(), "text": {"type": "string"}}),
        &["pose", "billboard", "font_size", "scale_invariant", "color", "text"],
    );
    let model = object(
        "foxglove.ModelPrimitive",
        json!({"pose": pose(), "scale": vector3("foxglove.Vector3"), "color": color(),
               "override_color": {"type": "boolean"}, "url": {"type": "string"}, "media_type": {"type": "string"},
               "data": {"type": "string", "contentEncoding": "base64"}}),
        &["pose", "scale", "color", "override_color", "url", "media_type", "data"],
    );
    let key_value = object(
        "foxglove.KeyValuePair",
        json!({"key": {"type": "string"}, "value": {"type": "string"}}),
        &["key", "value"],
    );
    let entity = object(
        "foxglove.SceneEntity",
        json!({
            "timestamp": time("time"), "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": duration(), "frame_locked": {"type": "boolean"}, "metadata": array(key_value),
            "arrows": array(arrow), "cubes": array(cube), "spheres": array(sphere), "cylinders": array(cylinder),
            "lines": array(line), "triangles": array(triangles), "texts": array(text), "models": array(model),
        }),
        &[
            "timestamp",
            "frame_id",
            "id",
            "lifetime",
            "frame_locked",
            "metadata",
            "arrows",
            "cubes",
            "spheres",
            "cylinders",
            "lines",
            "triangles",
            "texts",
            "models",
        ],
    );
    with_meta(object(
        "foxglove.SceneUpdate",
        json!({"deletions": array(deletion), "entities": array(entity)}),
        &["deletions", "entities"],
    ))
}
