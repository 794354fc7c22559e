//! Typed errors of the playback crate.

use thiserror::Error;

/// Everything that can stop a playback.
#[derive(Debug, Error)]
pub enum PlaybackError {
    /// A setting is out of range.
    #[error("playback config: {0}")]
    Config(String),
    /// The model has something the simulator cannot build.
    #[error("cannot simulate the model: {0}")]
    Model(String),
    /// The reference trajectory is unusable (too short, times not increasing, bad poses).
    #[error("reference trajectory: {0}")]
    Reference(String),
    /// The simulation produced a non-finite state; the run stops there.
    #[error("simulation diverged at t = {time:.4} s (step {step}): {what}")]
    Diverged {
        /// Simulated time (s).
        time: f64,
        /// Step index.
        step: usize,
        /// What became non-finite.
        what: String,
    },
    /// A kinematics computation failed.
    #[error(transparent)]
    Kinematics(#[from] mneme_kinematics::KinematicsError),
}

/// Result alias of the crate.
pub type Result<T, E = PlaybackError> = std::result::Result<T, E>;
