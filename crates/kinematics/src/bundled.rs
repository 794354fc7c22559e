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
