//! Helpers shared by the kinematics integration tests.
#![allow(dead_code)]

use mneme_kinematics::{Clip, LoadOptions, Model};
use std::path::PathBuf;

pub fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

pub fn humanoid() -> Model {
    Model::from_urdf_file(fixtures().join("humanoid.urdf"), LoadOptions::deepmimic_humanoid())
        .expect("bundled humanoid loads")
}

pub fn clip(model: &Model, name: &str) -> Clip {
    Clip::load_deepmimic(model, fixtures().join(format!("motions/humanoid3d_{name}.txt"))).expect("clip loads")
}
