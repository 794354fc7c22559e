//! The timed joint-space trajectory that playback tracks, sampled at any time.
//!
//! Between frames the pose is interpolated (slerp for rotations, lerp otherwise, as pybullet does
//! for DeepMimic clips). Velocities are central differences over one physics step, so they equal
//! the slope of the interpolated trajectory.

use mneme_kinematics::{Clip, JointKind, Model, Pose};
use nalgebra::Vector3;

use crate::error::{PlaybackError, Result};

/// A reference motion: strictly increasing times and one pose per time.
#[derive(Debug, Clone)]
pub struct Reference {
    times: Vec<f64>,
    poses: Vec<Pose>,
}

/// The reference state at one instant in the simulator's conventions.
#[derive(Debug, Clone)]
pub struct ReferenceState {
    /// Pose.
    pub pose: Pose,
    /// Joint velocities, laid out by [`mneme_kinematics::Joint::dof_offset`]; a spherical joint's
    /// angular velocity is expressed in its parent-side joint frame.
    pub joint_velocity: Vec<f64>,
    /// Root linear velocity (world, m/s).
    pub root_linear: Vector3<f64>,
    /// Root angular velocity (world, rad/s).
    pub root_angular: Vector3<f64>,
}

impl ReferenceState {
    /// A zeroed state for `model` (rest pose, no motion).
    pub fn new(model: &Model) -> Self {
        Self {
            pose: Pose::rest(model),
            joint_velocity: vec![0.0; model.num_dofs],
            root_linear: Vector3::zeros(),
            root_angular: Vector3::zeros(),
        }
    }
}

/// Scratch poses for [`Reference::state`], so sampling allocates nothing.
#[derive(Debug, Clone)]
pub struct ReferenceScratch {
    a: Pose,
    b: Pose,
}

impl ReferenceScratch {
    /// Scratch for `model`.
    pub fn new(model: &Model) -> Self {
        let p = Pose::rest(model);
        Self { a: p.clone(), b: p }
    }
}

impl Reference {
    /// A reference from frames; times must be finite and strictly increasing, poses valid.
    pub fn new(model: &Model, times: Vec<f64>, mut poses: Vec<Pose>) -> Result<Self> {
        if times.len() != poses.len() {
            return Err(PlaybackError::Reference(format!("{} times for {} poses", times.len(), poses.len())));
        }
        if times.len() < 2 {
            return Err(PlaybackError::Reference(format!("needs at least 2 frames, got {}", times.len())));
        }
        for (i, w) in times.windows(2).enumerate() {
            if !(w[0].is_finite() && w[1].is_finite() && w[1] > w[0]) {
                return Err(PlaybackError::Reference(format!(
                    "times must be finite and strictly increasing (frame {}: {} then {})",
                    i + 1,
                    w[0],
                    w[1]
                )));
            }
        }
        for (i, p) in poses.iter_mut().enumerate() {
            p.validate(model).map_err(|e| PlaybackError::Reference(format!("frame {i}: {e}")))?;
            p.normalize(model);
        }
        Ok(Self { times, poses })
    }

    /// The clip's frames as a reference (times from zero).
    pub fn from_clip(model: &Model, clip: &Clip) -> Result<Self> {
        let t0 = clip.times.first().copied().unwrap_or(0.0);
        Self::new(model, clip.times.iter().map(|t| t - t0).collect(), clip.poses.clone())
    }

    /// Frames at a constant rate starting at time zero.
    pub fn at_rate(model: &Model, rate: f64, poses: Vec<Pose>) -> Result<Self> {
        if !(rate.is_finite() && rate > 0.0) {
            return Err(PlaybackError::Reference(format!("rate must be positive, got {rate}")));
        }
        let times = (0..poses.len()).map(|i| i as f64 / rate).collect();
        Self::new(model, times, poses)
    }

    /// First frame time.
    pub fn start(&self) -> f64 {
        self.times[0]
    }

    /// Last frame time.
    pub fn end(&self) -> f64 {
        self.times[self.times.len() - 1]
    }

    /// Duration (s).
    pub fn duration(&self) -> f64 {
        self.end() - self.start()
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.times.len()
    }

    /// Always false (a reference has at least two frames).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Frame times.
    pub fn times(&self) -> &[f64] {
        &self.times
    }

    /// Frame poses.
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    /// The interpolated pose at `t` (clamped to the ends), into `out`.
    pub fn sample(&self, model: &Model, t: f64, out: &mut Pose) {
        let t = t.clamp(self.start(), self.end());
        let i = self.times.partition_point(|&x| x <= t).clamp(1, self.times.len() - 1);
        let (t0, t1) = (self.times[i - 1], self.times[i]);
        let s = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
        Pose::interpolate(model, &self.poses[i - 1], &self.poses[i], s, out);
    }

    /// Pose and velocities at `t`; `h` is the physics step (s).
    pub fn state(&self, model: &Model, t: f64, h: f64, scratch: &mut ReferenceScratch, out: &mut ReferenceState) {
        self.sample(model, t, &mut out.pose);
        // Velocities from t ± h/2, so they are the slope of the interpolated segment.
        self.sample(model, t - 0.5 * h, &mut scratch.a);
        self.sample(model, t + 0.5 * h, &mut scratch.b);
        velocities(model, &scratch.a, &scratch.b, h, out);
    }
}

fn root_twist(a: &Pose, b: &Pose, h: f64) -> (Vector3<f64>, Vector3<f64>) {
    let lin = (b.root.translation.vector - a.root.translation.vector) / h;
    let ang = (b.root.rotation * a.root.rotation.inverse()).scaled_axis() / h;
    (lin, ang)
}

/// Velocities of the motion from `a` to `b` over `h` seconds, in the simulator's conventions.
fn velocities(model: &Model, a: &Pose, b: &Pose, h: f64, out: &mut ReferenceState) {
    let (lin, ang) = root_twist(a, b, h);
    out.root_linear = lin;
    out.root_angular = ang;
    for (i, j) in model.joints.iter().enumerate() {
        let (o, d) = (j.value_offset, j.dof_offset);
        match j.kind {
            JointKind::Fixed => {}
            JointKind::Revolute { .. } | JointKind::Continuous { .. } | JointKind::Prismatic { .. } => {
                out.joint_velocity[d] = (b.values[o] - a.values[o]) / h;
            }
            JointKind::Spherical | JointKind::Floating => {
                // Parent-side frame: q_b = exp(ω h) q_a.
                let w = (b.joint_rotation(model, i) * a.joint_rotation(model, i).inverse()).scaled_axis() / h;
                let d = if matches!(j.kind, JointKind::Floating) { d + 3 } else { d };
                out.joint_velocity[d..d + 3].copy_from_slice(w.as_slice());
            }
        }
    }
}
