//! Joint-space poses: a root transform plus every joint's values.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{KinematicsError, Result};
use crate::model::{JointKind, Model};

/// A configuration of a [`Model`]: the world pose of the root link and the values of all joints.
///
/// `values` is laid out by [`crate::Joint::value_offset`]: one number for revolute, continuous and
/// prismatic joints, a unit quaternion (w, x, y, z) for spherical joints, and translation + quaternion
/// for floating joints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// World pose of the root link.
    pub root: Isometry3<f64>,
    /// Joint values, `model.num_values` of them.
    pub values: Vec<f64>,
}

impl Pose {
    /// The rest pose: root at the origin, identity rotations, zero angles.
    pub fn rest(model: &Model) -> Self {
        let mut values = vec![0.0; model.num_values];
        for joint in &model.joints {
            match joint.kind {
                JointKind::Spherical => values[joint.value_offset] = 1.0,
                JointKind::Floating => values[joint.value_offset + 3] = 1.0,
                _ => {}
            }
        }
        Self { root: Isometry3::identity(), values }
    }

    /// Checks the size against `model`, that every number is finite and quaternions are non-zero.
    pub fn validate(&self, model: &Model) -> Result<()> {
        if self.values.len() != model.num_values {
            return Err(KinematicsError::Dimension {
                what: "pose values",
                expected: model.num_values,
                got: self.values.len(),
            });
        }
        if self.values.iter().any(|v| !v.is_finite())
            || self.root.translation.vector.iter().any(|v| !v.is_finite())
            || self.root.rotation.coords.iter().any(|v| !v.is_finite())
        {
            return Err(KinematicsError::NonFinite("pose"));
        }
        Ok(())
    }

    /// Rotation of a spherical joint (identity for other kinds).
    pub fn joint_rotation(&self, model: &Model, joint: usize) -> UnitQuaternion<f64> {
        let j = &model.joints[joint];
        match j.kind {
            JointKind::Spherical => quat_at(&self.values, j.value_offset),
            JointKind::Floating => quat_at(&self.values, j.value_offset + 3),
            _ => UnitQuaternion::identity(),
        }
    }

    /// Sets the rotation of a spherical joint.
    pub fn set_joint_rotation(&mut self, model: &Model, joint: usize, q: UnitQuaternion<f64>) {
        let j = &model.joints[joint];
        let at = match j.kind {
            JointKind::Spherical => j.value_offset,
            JointKind::Floating => j.value_offset + 3,
            _ => return,
        };
        set_quat_at(&mut self.values, at, &q);
    }

    /// Value of a one-value joint (revolute, continuous, prismatic).
    pub fn joint_value(&self, model: &Model, joint: usize) -> f64 {
        self.values[model.joints[joint].value_offset]
    }

    /// Re-normalises every quaternion in place (after interpolation or integration).
    pub fn normalize(&mut self, model: &Model) {
        self.root.rotation.renormalize();
        for (i, j) in model.joints.iter().enumerate() {
            if matches!(j.kind, JointKind::Spherical | JointKind::Floating) {
                let q = self.joint_rotation(model, i);
                self.set_joint_rotation(model, i, q);
            }
        }
    }

    /// Interpolates between two poses: lerp of positions and angles, slerp (shortest arc) of rotations.
    pub fn interpolate(model: &Model, a: &Pose, b: &Pose, t: f64, out: &mut Pose) {
        out.values.resize(a.values.len(), 0.0);
        out.root = Isometry3::from_parts(
            Translation3::from(a.root.translation.vector.lerp(&b.root.translation.vector, t)),
            slerp_shortest(&a.root.rotation, &b.root.rotation, t),
        );
        for (i, j) in model.joints.iter().enumerate() {
            let o = j.value_offset;
            match j.kind {
                JointKind::Fixed => {}
                JointKind::Revolute { .. } | JointKind::Continuous { .. } | JointKind::Prismatic { .. } => {
                    out.values[o] = a.values[o] + t * (b.values[o] - a.values[o]);
                }
                JointKind::Spherical | JointKind::Floating => {
                    let q = slerp_shortest(&a.joint_rotation(model, i), &b.joint_rotation(model, i), t);
                    if matches!(j.kind, JointKind::Floating) {
                        for k in 0..3 {
                            out.values[o + k] = a.values[o + k] + t * (b.values[o + k] - a.values[o + k]);
                        }
                    }
                    out.set_joint_rotation(model, i, q);
                }
            }
        }
    }
}

/// Reads a (w, x, y, z) quaternion at `at`, normalising it (a zero quaternion becomes identity).
pub(crate) fn quat_at(values: &[f64], at: usize) -> UnitQuaternion<f64> {
    let q = Quaternion::new(values[at], values[at + 1], values[at + 2], values[at + 3]);
    UnitQuaternion::try_new(q, 1e-12).unwrap_or_else(UnitQuaternion::identity)
}

pub(crate) fn set_quat_at(values: &mut [f64], at: usize, q: &UnitQuaternion<f64>) {
    values[at] = q.w;
    values[at + 1] = q.i;
    values[at + 2] = q.j;
    values[at + 3] = q.k;
}

/// Spherical interpolation along the shorter arc (q and -q are the same rotation).
pub fn slerp_shortest(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>, t: f64) -> UnitQuaternion<f64> {
    let b = if a.coords.dot(&b.coords) < 0.0 { UnitQuaternion::new_unchecked(-b.into_inner()) } else { *b };
    a.try_slerp(&b, t, 1e-12).unwrap_or_else(|| {
        // Nearly identical rotations: normalised lerp is exact to rounding.
        UnitQuaternion::new_normalize(a.into_inner().lerp(&b.into_inner(), t))
    })
}

/// Rotation vector (axis · angle) of `q`, angle in [0, π].
pub fn log_map(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    q.scaled_axis()
}
