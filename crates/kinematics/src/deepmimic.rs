//! DeepMimic humanoid motion clips (`humanoid3d_*.txt`).
//!
//! Layout (verified against `pybullet_envs/deep_mimic/env/humanoid_pose_interpolator.py` in the
//! pybullet 3.2.7 wheel): JSON `{"Loop": "wrap"|"none", "Frames": [[...], ...]}`, each frame 44
//! numbers: frame duration (s), root position (3, metres, Y up), root quaternion, then chest, neck,
//! right hip (quaternions), right knee (rad), right ankle, right shoulder (quaternions), right elbow
//! (rad), left hip, left knee, left ankle, left shoulder, left elbow in the same pattern. Every
//! quaternion is (w, x, y, z) and local (child relative to parent); some are not unit length in the
//! files and are normalised here. Frame `i` starts at the sum of the durations before it; the last
//! frame's duration is usually 0.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::error::{KinematicsError, Result};
use crate::features::yaw_about;
use crate::model::Model;
use crate::pose::{Pose, set_quat_at};

/// Joints of a DeepMimic humanoid frame after the root, in file order, with their value counts.
pub const DEEPMIMIC_JOINTS: [(&str, usize); 12] = [
    ("chest", 4),
    ("neck", 4),
    ("right_hip", 4),
    ("right_knee", 1),
    ("right_ankle", 4),
    ("right_shoulder", 4),
    ("right_elbow", 1),
    ("left_hip", 4),
    ("left_knee", 1),
    ("left_ankle", 4),
    ("left_shoulder", 4),
    ("left_elbow", 1),
];

/// Numbers per DeepMimic frame: duration + root position + root quaternion + joints.
pub const DEEPMIMIC_FRAME_LEN: usize = 44;

/// What happens after a clip's last frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, Deserialize)]
pub enum LoopMode {
    /// The motion repeats; each cycle continues from where the previous one ended.
    Wrap,
    /// The motion plays once.
    Once,
}

/// A timed sequence of poses.
#[derive(Debug, Clone)]
pub struct Clip {
    /// Name (for DeepMimic files: the file stem without `humanoid3d_`).
    pub name: String,
    /// Loop behaviour.
    pub loop_mode: LoopMode,
    /// Start time of each frame (s), strictly increasing from 0.
    pub times: Vec<f64>,
    /// One pose per frame.
    pub poses: Vec<Pose>,
}

#[derive(Deserialize)]
struct RawClip {
    #[serde(rename = "Loop", default)]
    loop_mode: Option<String>,
    #[serde(rename = "Frames")]
    frames: Vec<Vec<f64>>,
}

/// Maps a DeepMimic frame onto `model`'s joints; checks the model has the humanoid's joints.
#[derive(Debug, Clone)]
pub struct DeepMimicLayout {
    joints: Vec<usize>,
}

impl DeepMimicLayout {
    /// Resolves the DeepMimic joint names in `model`.
    pub fn new(model: &Model) -> Result<Self> {
        let mut joints = Vec::with_capacity(DEEPMIMIC_JOINTS.len());
        for (name, n) in DEEPMIMIC_JOINTS {
            let j = model.joint_index(name)?;
            if model.joints[j].kind.num_values() != n {
                return Err(KinematicsError::UnsupportedJoint {
                    joint: name.into(),
                    reason: format!(
                        "DeepMimic needs {n} value(s), the model's joint has {}",
                        model.joints[j].kind.num_values()
                    ),
                });
            }
            joints.push(j);
        }
        Ok(Self { joints })
    }

    /// Converts one 44-number frame (duration first) into `pose`.
    pub fn frame_to_pose(&self, model: &Model, frame: &[f64], pose: &mut Pose) {
        pose.values.resize(model.num_values, 0.0);
        let quat = |at: usize| {
            UnitQuaternion::try_new(Quaternion::new(frame[at], frame[at + 1], frame[at + 2], frame[at + 3]), 1e-9)
                .unwrap_or_else(UnitQuaternion::identity)
        };
        pose.root = Isometry3::from_parts(Translation3::new(frame[1], frame[2], frame[3]), quat(4));
        let mut at = 8;
        for (&j, (_, n)) in self.joints.iter().zip(DEEPMIMIC_JOINTS) {
            let joint = &model.joints[j];
            if n == 4 {
                set_quat_at(&mut pose.values, joint.value_offset, &quat(at));
            } else {
                pose.values[joint.value_offset] = frame[at];
            }
            at += n;
        }
    }

    /// Converts `pose` back into the 43 numbers of a DeepMimic frame after the duration.
    pub fn pose_to_frame(&self, model: &Model, pose: &Pose, out: &mut Vec<f64>) {
        out.clear();
        out.extend_from_slice(pose.root.translation.vector.as_slice());
        let r = pose.root.rotation;
        out.extend_from_slice(&[r.w, r.i, r.j, r.k]);
        for (&j, (_, n)) in self.joints.iter().zip(DEEPMIMIC_JOINTS) {
            let o = model.joints[j].value_offset;
            out.extend_from_slice(&pose.values[o..o + n]);
        }
    }
}

impl Clip {
    /// Loads a DeepMimic clip file for `model` (the bundled humanoid or one with the same joints).
    pub fn load_deepmimic(model: &Model, path: impl AsRef<std::path::Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .map_err(|source| KinematicsError::Io { path: path.display().to_string(), source })?;
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let name = stem.strip_prefix("humanoid3d_").unwrap_or(&stem).to_string();
        Self::parse_deepmimic(model, &name, &text)
    }

    /// Parses DeepMimic JSON text. Malformed frames are typed errors naming the frame.
    pub fn parse_deepmimic(model: &Model, name: &str, text: &str) -> Result<Self> {
        let err = |reason: String| KinematicsError::Clip { clip: name.to_string(), reason };
        let raw: RawClip = serde_json::from_str(text).map_err(|e| err(format!("not DeepMimic JSON: {e}")))?;
        let loop_mode = match raw.loop_mode.as_deref() {
            Some("wrap") => LoopMode::Wrap,
            Some("none") | None => LoopMode::Once,
            Some(other) => return Err(err(format!("unknown Loop value '{other}'"))),
        };
        if raw.frames.is_empty() {
            return Err(err("no frames".into()));
        }
        let layout = DeepMimicLayout::new(model)?;
        let mut times = Vec::with_capacity(raw.frames.len());
        let mut poses = Vec::with_capacity(raw.frames.len());
        let mut t = 0.0;
        for (i, frame) in raw.frames.iter().enumerate() {
            if frame.len() != DEEPMIMIC_FRAME_LEN {
                return Err(err(format!("frame {i} has {} numbers, expected {DEEPMIMIC_FRAME_LEN}", frame.len())));
            }
            if let Some(k) = frame.iter().position(|v| !v.is_finite()) {
                return Err(err(format!("frame {i} value {k} is not finite")));
            }
            if frame[0] < 0.0 {
                return Err(err(format!("frame {i} has a negative duration {}", frame[0])));
            }
            if i + 1 < raw.frames.len() && frame[0] == 0.0 {
                return Err(err(format!("frame {i} has zero duration but is not the last frame")));
            }
            let mut pose = Pose::rest(model);
            layout.frame_to_pose(model, frame, &mut pose);
            times.push(t);
            poses.push(pose);
            t += frame[0];
        }
        Ok(Clip { name: name.to_string(), loop_mode, times, poses })
    }

    /// Time of the last frame (s): the clip spans `[0, duration]`.
    pub fn duration(&self) -> f64 {
        *self.times.last().unwrap_or(&0.0)
    }

    /// Mean frame rate (Hz) of the clip's own frames.
    pub fn mean_rate(&self) -> f64 {
        if self.times.len() < 2 { 0.0 } else { (self.times.len() - 1) as f64 / self.duration() }
    }

    /// Pose at time `t` within `[0, duration]` (clamped), slerping rotations and lerping angles.
    pub fn sample(&self, model: &Model, t: f64, out: &mut Pose) {
        let n = self.times.len();
        if n == 1 || t <= 0.0 {
            out.clone_from(&self.poses[0]);
            return;
        }
        if t >= self.duration() {
            out.clone_from(&self.poses[n - 1]);
            return;
        }
        // First frame whose start is after t.
        let hi = self.times.partition_point(|&s| s <= t).min(n - 1);
        let lo = hi - 1;
        let f = (t - self.times[lo]) / (self.times[hi] - self.times[lo]);
        Pose::interpolate(model, &self.poses[lo], &self.poses[hi], f, out);
    }

    /// Planar transform (rotation about up, horizontal translation) from the first frame's root to the
    /// last frame's root: how much one cycle of a looping clip moves and turns the body.
    pub fn cycle_offset(&self, model: &Model) -> Isometry3<f64> {
        let first = &self.poses[0].root;
        let last = &self.poses[self.poses.len() - 1].root;
        planar_alignment(model, first, last)
    }

    /// Pose at any time `t >= 0`: looping clips continue cycle after cycle (each cycle shifted by
    /// [`Clip::cycle_offset`]); others hold their last frame.
    pub fn sample_looped(&self, model: &Model, t: f64, out: &mut Pose) {
        let d = self.duration();
        if self.loop_mode == LoopMode::Once || d <= 0.0 || t <= d {
            self.sample(model, t, out);
            return;
        }
        let cycles = (t / d).floor();
        let local = t - cycles * d;
        self.sample(model, local, out);
        let step = self.cycle_offset(model);
        let mut offset = Isometry3::identity();
        for _ in 0..cycles as usize {
            offset = step * offset;
        }
        out.root = offset * out.root;
    }

    /// The clip resampled at a fixed rate (Hz) over its whole duration.
    pub fn resample(&self, model: &Model, rate: f64) -> Result<Clip> {
        if !(rate.is_finite() && rate > 0.0) {
            return Err(KinematicsError::Clip { clip: self.name.clone(), reason: format!("invalid rate {rate}") });
        }
        let n = (self.duration() * rate + 1e-9).floor() as usize + 1;
        let mut times = Vec::with_capacity(n);
        let mut poses = Vec::with_capacity(n);
        let mut pose = Pose::rest(model);
        for k in 0..n {
            let t = k as f64 / rate;
            self.sample(model, t, &mut pose);
            times.push(t);
            poses.push(pose.clone());
        }
        Ok(Clip { name: self.name.clone(), loop_mode: self.loop_mode, times, poses })
    }
}

/// The planar transform (rotation about `model.up` through the origin, then translation
/// perpendicular to up) that maps root pose `from` onto root pose `to` in heading and horizontal
/// position; height and tilt are left alone.
pub fn planar_alignment(model: &Model, from: &Isometry3<f64>, to: &Isometry3<f64>) -> Isometry3<f64> {
    let up = model.up;
    let yaw = yaw_about(&(to.rotation * from.rotation.inverse()), &up);
    let rot = UnitQuaternion::from_axis_angle(&up, yaw);
    let horizontal = |v: Vector3<f64>| v - up.into_inner() * v.dot(&up);
    let shift = horizontal(to.translation.vector) - horizontal(rot * from.translation.vector);
    Isometry3::from_parts(Translation3::from(shift), rot)
}
