//! Kinematic models of the bodies mneme watches.
//!
//! This crate loads a URDF into a kinematic tree ([`Model`]), holds joint-space poses ([`Pose`]),
//! converts them to the flat feature vectors the learner works on ([`FeatureSpec`],
//! [`FeatureExtractor`], [`FeatureDecoder`]), reads DeepMimic motion clips ([`Clip`]), computes
//! forward kinematics and link-point Jacobians, and turns mocap markers back into joint values with an
//! on-line IK solver ([`MarkerSet`], [`IkSolver`]). It does no I/O beyond reading the files it is
//! asked to load, and allocates nothing in its per-frame paths.
//!
//! Conventions for the bundled humanoid (pybullet's `humanoid.urdf`): authored in 4x metres and
//! loaded with scale 0.25 ([`LoadOptions::deepmimic_humanoid`]); Y is up, X forward, Z to the
//! character's right (the right hip sits at +Z); quaternions are stored (w, x, y, z).

pub mod bundled;
pub mod deepmimic;
pub mod error;
pub mod features;
pub mod fk;
pub mod ik;
pub mod markers;
pub mod model;
pub mod pose;

/// The nalgebra version this crate's public types use.
pub use nalgebra;

pub use bundled::{BUNDLED_HUMANOID_URDF, FIXTURE_CLIP_NAMES, bundled_humanoid};
pub use deepmimic::{Clip, DeepMimicLayout, LoopMode, planar_alignment};
pub use error::{KinematicsError, Result};
pub use features::{FeatureDecoder, FeatureExtractor, FeatureSpec, RootFeatures, unwrap_rotation_vector, yaw_about};
pub use fk::{DofAxes, ROOT_DOFS};
pub use ik::{IkConfig, IkReport, IkSolver};
pub use markers::{Marker, MarkerSet};
pub use model::{Collision, Inertial, Joint, JointKind, Link, LoadOptions, Model, Shape};
pub use pose::{Pose, slerp_shortest};
