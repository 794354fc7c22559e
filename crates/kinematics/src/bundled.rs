//! The bundled humanoid (pybullet 3.2.7's `humanoid.urdf`, see fixtures/README.md), embedded so that
//! binaries and bindings work without a source checkout.

use crate::error::Result;
use crate::model::{LoadOptions, Model};

/// The bundled URDF text exactly as shipped (CRLF line endings and a trailing NUL byte).
pub const BUNDLED_HUMANOID_URDF: &str = include_str!("../../../fixtures/humanoid.urdf");

/// The bundled DeepMimic humanoid loaded in metres, Y up ([`LoadOptions::deepmimic_humanoid`]).
pub fn bundled_humanoid() -> Result<Model> {
    Model::from_urdf_str(BUNDLED_HUMANOID_URDF, LoadOptions::deepmimic_humanoid())
}

/// Names of the 15 DeepMimic clips for this humanoid kept in the repository's `fixtures/motions`
/// (`humanoid3d_<name>.txt`), in file order.
pub const FIXTURE_CLIP_NAMES: [&str; 15] = [
    "backflip",
    "cartwheel",
    "crawl",
    "dance_a",
    "dance_b",
    "getup_facedown",
    "getup_faceup",
    "jump",
    "kick",
    "punch",
    "roll",
    "run",
    "spin",
    "spinkick",
    "walk",
];
