//! Physics playback: a rapier articulated humanoid that performs recorded and generated motion.
//!
//! The [`Humanoid`] is a reduced-coordinate multibody built from the URDF [`mneme_kinematics::Model`]
//! (masses, inertias, collision shapes, spherical and revolute joints with limits). PD motors with
//! velocity feed-forward track a timed joint-space [`Reference`] at a fixed physics rate,
//! independent of the trajectory's rate. The root is pinned, follows the reference, or is free on a
//! ground plane ([`RootMode`]). [`play`] runs a whole reference and returns the simulated poses,
//! per-joint tracking errors and contact and fall events; writing them to MCAP is the caller's
//! business (the CLI uses `mneme-mcap`).

mod config;
mod error;
mod humanoid;
mod play;
mod reference;

pub use config::{FallRule, JointGains, PlaybackConfig, RootMode};
pub use error::{PlaybackError, Result};
pub use humanoid::Humanoid;
pub use play::{
    JointTracking, PlaybackEvent, PlaybackEventKind, PlaybackResult, SimFrame, joint_errors, play, rotation_distance,
};
pub use reference::{Reference, ReferenceScratch, ReferenceState};
