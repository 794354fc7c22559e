//! Loading models and clips from command-line arguments.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use mneme_eval::LabeledClip;
use mneme_kinematics::nalgebra::Vector3;
use mneme_kinematics::{Clip, LoadOptions, Model};

/// The model named by `--urdf`, or the embedded bundled humanoid.
pub fn model(urdf: Option<&Path>, scale: f64, y_up: bool) -> Result<Model> {
    match urdf {
        None => Ok(mneme_kinematics::bundled_humanoid()?),
        Some(path) => {
            let up = if y_up { Vector3::y() } else { Vector3::z() };
            Model::from_urdf_file(path, LoadOptions { scale, up })
                .with_context(|| format!("loading {}", path.display()))
        }
    }
}

/// DeepMimic clips, labelled by their file stem (without `humanoid3d_`).
pub fn clips(model: &Model, paths: &[PathBuf]) -> Result<Vec<LabeledClip>> {
    paths
        .iter()
        .map(|p| {
            let clip = Clip::load_deepmimic(model, p).with_context(|| format!("loading clip {}", p.display()))?;
            Ok(LabeledClip { label: clip.name.clone(), clip })
        })
        .collect()
}
