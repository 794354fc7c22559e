//! mneme: incremental, on-line learning of full-body motion primitives.
//!
//! This facade re-exports the member crates so that applications depend on one crate:
//! [`kinematics`] (URDF models, poses, features, clips, FK and IK) and [`eval`] (evaluation streams
//! built from real clips, stream file formats, metrics), [`hmm`] (Gaussian and categorical HMMs) and
//! [`segment`] (on-line segmentation), [`tree`] and [`graph`] (the primitive tree and motion graph),
//! [`learner`] (the on-line pipeline and its memory), [`mcap`] (recordings and snapshots) and
//! [`playback`] (a rapier humanoid that performs motion).

pub use mneme_eval as eval;
pub use mneme_graph as graph;
pub use mneme_hmm as hmm;
pub use mneme_kinematics as kinematics;
pub use mneme_learner as learner;
pub use mneme_mcap as mcap;
pub use mneme_playback as playback;
pub use mneme_segment as segment;
pub use mneme_tree as tree;

/// Directory of the bundled fixtures (real DeepMimic clips and pybullet's humanoid) in a source
/// checkout.
pub fn fixtures_dir() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

/// The bundled DeepMimic clips with these names (`"walk"`, `"punch"`, …), each labelled by its name,
/// loaded for `model` (normally [`kinematics::bundled_humanoid`]).
pub fn fixture_clips(
    model: &kinematics::Model,
    names: &[&str],
) -> Result<Vec<eval::LabeledClip>, kinematics::KinematicsError> {
    names
        .iter()
        .map(|n| {
            let path = fixtures_dir().join(format!("motions/humanoid3d_{n}.txt"));
            Ok(eval::LabeledClip { label: n.to_string(), clip: kinematics::Clip::load_deepmimic(model, path)? })
        })
        .collect()
}

pub use kinematics::FIXTURE_CLIP_NAMES;
