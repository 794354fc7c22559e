//! Typed errors of the kinematics crate.

use thiserror::Error;

/// Everything that can go wrong when loading a model or clip, or computing with them.
#[derive(Debug, Error)]
pub enum KinematicsError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// Path that was read.
        path: String,
        /// Underlying I/O error.
        source: std::io::Error,
    },
    /// The URDF text is not well-formed XML or does not match the URDF schema.
    #[error("malformed URDF: {0}")]
    UrdfParse(String),
    /// The URDF parsed, but describes something this crate cannot model.
    #[error("URDF joint '{joint}': {reason}")]
    UnsupportedJoint {
        /// Name of the offending joint.
        joint: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The URDF's links and joints do not form one tree.
    #[error("URDF structure: {0}")]
    BadTree(String),
    /// A number in the model is NaN, infinite or out of range.
    #[error("URDF {element} '{name}': {reason}")]
    BadValue {
        /// Kind of element (`joint`, `link`).
        element: &'static str,
        /// Its name.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// A pose, feature vector or marker array has the wrong size for the model.
    #[error("dimension mismatch for {what}: expected {expected}, got {got}")]
    Dimension {
        /// What was being checked.
        what: &'static str,
        /// Size the model needs.
        expected: usize,
        /// Size that was given.
        got: usize,
    },
    /// A value is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// A DeepMimic clip is malformed.
    #[error("DeepMimic clip {clip}: {reason}")]
    Clip {
        /// Clip name or path.
        clip: String,
        /// What is wrong, naming the frame where it applies.
        reason: String,
    },
    /// A name (joint, link, channel) was not found in the model.
    #[error("no {kind} named '{name}' in the model")]
    UnknownName {
        /// What kind of thing was looked up.
        kind: &'static str,
        /// The missing name.
        name: String,
    },
    /// Timestamps are not strictly increasing.
    #[error("time goes backwards at index {index}: {previous} then {next}")]
    TimeOrder {
        /// Index of the offending sample.
        index: usize,
        /// Previous time (s).
        previous: f64,
        /// Offending time (s).
        next: f64,
    },
}

/// Result alias of the kinematics crate.
pub type Result<T> = std::result::Result<T, KinematicsError>;
