//! mneme: incremental, on-line learning of full-body motion primitives.
//!
//! This facade re-exports the member crates so that applications depend on one crate:
//! [`kinematics`] (URDF models, poses, features, clips, FK and IK) and [`eval`] (evaluation streams
//! built from real clips, stream file formats, metrics).

pub use mneme_eval as eval;
pub use mneme_hmm as hmm;
pub use mneme_kinematics as kinematics;

/// Directory of the bundled fixtures (real DeepMimic clips and pybullet's humanoid) in a source
/// checkout.
pub fn fixtures_dir() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}
