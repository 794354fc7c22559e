//! Flat feature vectors from poses, and back.
//!
//! Learning works on a flat vector per frame. Ball joints become rotation vectors (log map relative
//! to the rest pose), unwrapped against the previous frame so that consecutive frames stay
//! continuous even past an angle of π; hinges stay as angles. The root is described without its
//! heading and horizontal position, which are not part of a primitive (algorithms.md §1):
//!
//! * `root_height`: root position along the model's up axis (m);
//! * `root_up_{x,y,z}`: the world up direction seen from the root frame (`Rᵀ up`), a continuous,
//!   heading-free description of tilt that has no singularity (unlike Euler angles or a
//!   heading/tilt split, which break when the body lies down or turns upside down);
//! * `root_vel_{x,y,z}`: root linear velocity in the root frame (m/s);
//! * `root_yaw_rate`: world angular velocity about the up axis (rad/s).
//!
//! Velocities are backward differences, zero on the first frame of a stream. A [`FeatureSpec::full`]
//! spec keeps the root position and rotation vector instead and is exactly invertible frame by frame;
//! the default heading-invariant spec is inverted by [`FeatureDecoder`], which integrates heading and
//! horizontal position from the velocity channels (exact for joints, height and tilt; heading and
//! position drift only by integration error).

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{KinematicsError, Result};
use crate::model::{JointKind, Model};
use crate::pose::Pose;

/// Which root channels a feature vector carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RootFeatures {
    /// Heading-invariant: height, up-in-body (3), body-frame velocity (3), yaw rate: 8 channels.
    HeadingInvariant,
    /// World position (3) and rotation vector (3): 6 channels, invertible per frame.
    Full,
    /// No root channels (fixed-base robots, or joint angles only).
    None,
}

/// Describes how a pose maps to a flat feature vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureSpec {
    /// Root channels.
    pub root: RootFeatures,
    /// Joints (indices into `model.joints`) whose DoFs are included, in order.
    pub joints: Vec<usize>,
    /// Channel names, one per feature.
    pub names: Vec<String>,
}

impl FeatureSpec {
    /// Heading-invariant root plus every moving joint: the default for learning.
    pub fn heading_invariant(model: &Model) -> Self {
        Self::new(model, RootFeatures::HeadingInvariant)
    }

    /// World root pose plus every moving joint: invertible frame by frame.
    pub fn full(model: &Model) -> Self {
        Self::new(model, RootFeatures::Full)
    }

    /// A spec with the given root channels and every moving joint.
    pub fn new(model: &Model, root: RootFeatures) -> Self {
        let joints: Vec<usize> = model.moving_joints().map(|(i, _)| i).collect();
        let mut names = Vec::new();
        match root {
            RootFeatures::HeadingInvariant => {
                names.push("root_height".to_string());
                for a in ["x", "y", "z"] {
                    names.push(format!("root_up_{a}"));
                }
                for a in ["x", "y", "z"] {
                    names.push(format!("root_vel_{a}"));
                }
                names.push("root_yaw_rate".to_string());
            }
            RootFeatures::Full => {
                for a in ["x", "y", "z"] {
                    names.push(format!("root_pos_{a}"));
                }
                for a in ["x", "y", "z"] {
                    names.push(format!("root_rot_{a}"));
                }
            }
            RootFeatures::None => {}
        }
        for &j in &joints {
            let joint = &model.joints[j];
            match joint.kind {
                JointKind::Spherical => {
                    for a in ["x", "y", "z"] {
                        names.push(format!("{}_r{a}", joint.name));
                    }
                }
                JointKind::Floating => {
                    for a in ["x", "y", "z"] {
                        names.push(format!("{}_p{a}", joint.name));
                    }
                    for a in ["x", "y", "z"] {
                        names.push(format!("{}_r{a}", joint.name));
                    }
                }
                _ => names.push(joint.name.clone()),
            }
        }
        Self { root, joints, names }
    }

    /// Number of channels.
    pub fn dim(&self) -> usize {
        self.names.len()
    }

    fn root_dim(&self) -> usize {
        match self.root {
            RootFeatures::HeadingInvariant => 8,
            RootFeatures::Full => 6,
            RootFeatures::None => 0,
        }
    }
}

/// Rotation vector of `q` chosen among its equivalent representations `(θ + 2πk)·axis` to be the
/// closest to `previous` (so sequences stay continuous through θ = π).
pub fn unwrap_rotation_vector(q: &UnitQuaternion<f64>, previous: &Vector3<f64>) -> Vector3<f64> {
    let (axis, angle) = match q.axis_angle() {
        Some((axis, angle)) => (axis.into_inner(), angle),
        None => match Unit::try_new(*previous, 1e-12) {
            Some(a) => (a.into_inner(), 0.0),
            None => return Vector3::zeros(),
        },
    };
    let tau = std::f64::consts::TAU;
    let mut best = axis * angle;
    let mut best_d = (best - previous).norm_squared();
    // The previous vector's magnitude bounds how many turns can be involved.
    let turns = (previous.norm() / tau).ceil() as i64 + 1;
    for k in -turns..=turns {
        if k == 0 {
            continue;
        }
        let cand = axis * (angle + tau * k as f64);
        let d = (cand - previous).norm_squared();
        if d < best_d {
            best = cand;
            best_d = d;
        }
    }
    best
}

/// Yaw (rotation angle about `up`) of the twist part of `q`: the rotation about `up` closest to `q`.
///
/// Undefined only for rotations by π about a horizontal axis, where 0 is returned.
pub fn yaw_about(q: &UnitQuaternion<f64>, up: &Unit<Vector3<f64>>) -> f64 {
    let v = Vector3::new(q.i, q.j, q.k);
    let s = v.dot(up);
    if s.abs() < 1e-15 && q.w.abs() < 1e-15 { 0.0 } else { 2.0 * s.atan2(q.w) }
}

/// Streaming pose-to-feature converter (keeps the previous frame for continuity and velocities).
#[derive(Debug, Clone)]
pub struct FeatureExtractor {
    spec: FeatureSpec,
    up: Unit<Vector3<f64>>,
    previous_root: Option<Isometry3<f64>>,
    previous: Vec<f64>,
}

impl FeatureExtractor {
    /// A new extractor for `spec` on `model`.
    pub fn new(model: &Model, spec: FeatureSpec) -> Self {
        let dim = spec.dim();
        Self { spec, up: model.up, previous_root: None, previous: vec![0.0; dim] }
    }

    /// The spec this extractor produces.
    pub fn spec(&self) -> &FeatureSpec {
        &self.spec
    }

    /// Forgets the previous frame (the next frame starts a new stream).
    pub fn reset(&mut self) {
        self.previous_root = None;
        self.previous.fill(0.0);
    }

    /// Converts one pose, `dt` seconds after the previous one, into `out` (`spec.dim()` values).
    ///
    /// Allocates nothing. `dt` must be positive once a previous frame exists.
    pub fn push(&mut self, model: &Model, pose: &Pose, dt: f64, out: &mut [f64]) -> Result<()> {
        if out.len() != self.spec.dim() {
            return Err(KinematicsError::Dimension {
                what: "feature buffer",
                expected: self.spec.dim(),
                got: out.len(),
            });
        }
        pose.validate(model)?;
        let has_previous = self.previous_root.is_some();
        if has_previous && !(dt > 0.0 && dt.is_finite()) {
            return Err(KinematicsError::TimeOrder { index: 0, previous: 0.0, next: dt });
        }
        let root = pose.root;
        let mut c = 0;
        match self.spec.root {
            RootFeatures::HeadingInvariant => {
                out[0] = root.translation.vector.dot(&self.up);
                let up_body = root.rotation.inverse() * self.up.into_inner();
                out[1..4].copy_from_slice(up_body.as_slice());
                match self.previous_root {
                    Some(prev) => {
                        let v = (root.translation.vector - prev.translation.vector) / dt;
                        let vb = root.rotation.inverse() * v;
                        out[4..7].copy_from_slice(vb.as_slice());
                        let w = (root.rotation * prev.rotation.inverse()).scaled_axis() / dt;
                        out[7] = w.dot(&self.up);
                    }
                    None => out[4..8].fill(0.0),
                }
                c = 8;
            }
            RootFeatures::Full => {
                out[0..3].copy_from_slice(root.translation.vector.as_slice());
                let prev = Vector3::new(self.previous[3], self.previous[4], self.previous[5]);
                let r = unwrap_rotation_vector(&root.rotation, &prev);
                out[3..6].copy_from_slice(r.as_slice());
                c = 6;
            }
            RootFeatures::None => {}
        }
        for &j in &self.spec.joints {
            let joint = &model.joints[j];
            match joint.kind {
                JointKind::Spherical | JointKind::Floating => {
                    if matches!(joint.kind, JointKind::Floating) {
                        out[c..c + 3].copy_from_slice(&pose.values[joint.value_offset..joint.value_offset + 3]);
                        c += 3;
                    }
                    let prev = Vector3::new(self.previous[c], self.previous[c + 1], self.previous[c + 2]);
                    let r = unwrap_rotation_vector(&pose.joint_rotation(model, j), &prev);
                    out[c..c + 3].copy_from_slice(r.as_slice());
                    c += 3;
                }
                JointKind::Fixed => {}
                _ => {
                    out[c] = pose.values[joint.value_offset];
                    c += 1;
                }
            }
        }
        debug_assert_eq!(c, self.spec.dim());
        self.previous.copy_from_slice(out);
        self.previous_root = Some(root);
        Ok(())
    }

    /// Features of a whole timed sequence (one row per pose); `times` must increase strictly.
    pub fn extract_all(model: &Model, spec: &FeatureSpec, times: &[f64], poses: &[Pose]) -> Result<Vec<Vec<f64>>> {
        if times.len() != poses.len() {
            return Err(KinematicsError::Dimension { what: "times", expected: poses.len(), got: times.len() });
        }
        let mut ex = FeatureExtractor::new(model, spec.clone());
        let mut rows = Vec::with_capacity(poses.len());
        for (i, pose) in poses.iter().enumerate() {
            let dt = if i == 0 { 0.0 } else { times[i] - times[i - 1] };
            if i > 0 && dt <= 0.0 {
                return Err(KinematicsError::TimeOrder { index: i, previous: times[i - 1], next: times[i] });
            }
            let mut row = vec![0.0; spec.dim()];
            ex.push(model, pose, dt, &mut row)?;
            rows.push(row);
        }
        Ok(rows)
    }
}

/// Streaming feature-to-pose converter: the inverse of [`FeatureExtractor`].
///
/// For heading-invariant features it integrates heading (from the yaw rate) and horizontal position
/// (from the body-frame velocity), starting from [`FeatureDecoder::with_start`]; the tilt is the
/// shortest rotation taking the observed body-frame up vector to the world up.
#[derive(Debug, Clone)]
pub struct FeatureDecoder {
    spec: FeatureSpec,
    up: Unit<Vector3<f64>>,
    heading: f64,
    position: Vector3<f64>,
}

impl FeatureDecoder {
    /// A decoder starting at the world origin with zero heading.
    pub fn new(model: &Model, spec: FeatureSpec) -> Self {
        Self { spec, up: model.up, heading: 0.0, position: Vector3::zeros() }
    }

    /// Sets the starting horizontal position and heading (rad about up).
    pub fn with_start(mut self, position: Vector3<f64>, heading: f64) -> Self {
        self.position = position;
        self.heading = heading;
        self
    }

    /// Starts from a root pose: its position and the heading its orientation has in the decoder's
    /// decomposition (`R = yaw(h) · tilt`, tilt the shortest rotation taking `Rᵀ up` to up).
    pub fn with_start_root(self, root: &Isometry3<f64>) -> Self {
        let up_body = root.rotation.inverse() * self.up.into_inner();
        let tilt = shortest_rotation(&up_body, &self.up);
        let heading = yaw_about(&(root.rotation * tilt.inverse()), &self.up);
        let position = root.translation.vector;
        self.with_start(position, heading)
    }

    /// Converts one feature vector, `dt` seconds after the previous one, into `pose`.
    pub fn push(&mut self, model: &Model, features: &[f64], dt: f64, pose: &mut Pose) -> Result<()> {
        if features.len() != self.spec.dim() {
            return Err(KinematicsError::Dimension {
                what: "feature vector",
                expected: self.spec.dim(),
                got: features.len(),
            });
        }
        if features.iter().any(|v| !v.is_finite()) {
            return Err(KinematicsError::NonFinite("feature vector"));
        }
        pose.values.resize(model.num_values, 0.0);
        let up = self.up.into_inner();
        match self.spec.root {
            RootFeatures::HeadingInvariant => {
                self.heading += features[7] * dt;
                let up_body = Vector3::new(features[1], features[2], features[3]);
                let tilt = shortest_rotation(&up_body, &up);
                let rotation = UnitQuaternion::from_axis_angle(&self.up, self.heading) * tilt;
                let vb = Vector3::new(features[4], features[5], features[6]);
                self.position += rotation * vb * dt;
                // Height is observed directly: replace the integrated vertical component.
                self.position += up * (features[0] - self.position.dot(&up));
                pose.root = Isometry3::from_parts(Translation3::from(self.position), rotation);
            }
            RootFeatures::Full => {
                pose.root = Isometry3::from_parts(
                    Translation3::new(features[0], features[1], features[2]),
                    UnitQuaternion::from_scaled_axis(Vector3::new(features[3], features[4], features[5])),
                );
            }
            RootFeatures::None => pose.root = Isometry3::identity(),
        }
        let mut c = self.spec.root_dim();
        for &j in &self.spec.joints {
            let joint = &model.joints[j];
            match joint.kind {
                JointKind::Spherical | JointKind::Floating => {
                    if matches!(joint.kind, JointKind::Floating) {
                        pose.values[joint.value_offset..joint.value_offset + 3].copy_from_slice(&features[c..c + 3]);
                        c += 3;
                    }
                    let q =
                        UnitQuaternion::from_scaled_axis(Vector3::new(features[c], features[c + 1], features[c + 2]));
                    pose.set_joint_rotation(model, j, q);
                    c += 3;
                }
                JointKind::Fixed => {}
                _ => {
                    pose.values[joint.value_offset] = features[c];
                    c += 1;
                }
            }
        }
        Ok(())
    }
}

/// Shortest rotation taking direction `from` to direction `to` (π about a perpendicular axis when
/// they are opposite).
fn shortest_rotation(from: &Vector3<f64>, to: &Vector3<f64>) -> UnitQuaternion<f64> {
    if let Some(q) = UnitQuaternion::rotation_between(from, to) {
        return q;
    }
    if from.norm() < 1e-12 || to.norm() < 1e-12 {
        return UnitQuaternion::identity();
    }
    // Opposite vectors: any perpendicular axis works.
    let a = if from.x.abs() < 0.9 { Vector3::x() } else { Vector3::z() };
    let axis = Unit::new_normalize(from.cross(&a));
    UnitQuaternion::from_axis_angle(&axis, std::f64::consts::PI)
}
