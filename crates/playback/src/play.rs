//! Running a whole reference: the step loop, tracking errors, contact and fall events.

use mneme_kinematics::{JointKind, Model, Pose};
use nalgebra::UnitQuaternion;
use serde::{Deserialize, Serialize};

use crate::config::{PlaybackConfig, RootMode};
use crate::error::Result;
use crate::humanoid::Humanoid;
use crate::reference::{Reference, ReferenceScratch, ReferenceState};

/// The simulated state after one physics step.
#[derive(Debug, Clone)]
pub struct SimFrame {
    /// Time (s) from the reference start.
    pub time: f64,
    /// Simulated pose.
    pub pose: Pose,
    /// Mean tracking error over the moving joints at this step (rad).
    pub mean_error: f64,
}

/// Tracking error of one joint over a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointTracking {
    /// Joint name.
    pub joint: String,
    /// Root-mean-square angle between simulated and reference joint rotation (rad; m for prismatic).
    pub rms: f64,
    /// Largest error (rad).
    pub max: f64,
}

/// What happened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PlaybackEventKind {
    /// A link started touching the ground.
    ContactBegin {
        /// Link name.
        link: String,
    },
    /// A link stopped touching the ground.
    ContactEnd {
        /// Link name.
        link: String,
    },
    /// Free root: the root dropped below its reference height by more than the fall rule allows.
    Fall {
        /// How far below the reference the root was when the fall was declared (m).
        drop: f64,
    },
}

/// A timed playback event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlaybackEvent {
    /// Time (s) from the reference start.
    pub time: f64,
    /// The event.
    #[serde(flatten)]
    pub kind: PlaybackEventKind,
}

/// Everything a run produced.
#[derive(Debug, Clone)]
pub struct PlaybackResult {
    /// Physics rate (Hz).
    pub rate: f64,
    /// Root mode used.
    pub root: RootMode,
    /// One frame per physics step (the start state excluded).
    pub frames: Vec<SimFrame>,
    /// Per-joint tracking, moving joints in model order.
    pub tracking: Vec<JointTracking>,
    /// Mean over joints of the per-joint RMS error (rad).
    pub mean_rms: f64,
    /// RMS distance between simulated and reference root position (m).
    pub root_rms: f64,
    /// Contact and fall events in time order.
    pub events: Vec<PlaybackEvent>,
    /// Time of the first fall (free root only).
    pub fell_at: Option<f64>,
    /// Largest body speed seen (m/s).
    pub max_linear_speed: f64,
    /// Largest body angular speed seen (rad/s).
    pub max_angular_speed: f64,
    /// Rigid bodies simulated.
    pub bodies: usize,
    /// Generalised velocities of the multibody.
    pub dofs: usize,
    /// Collision shapes skipped (meshes).
    pub skipped_shapes: usize,
}

/// Angle (rad) of the rotation between `a` and `b`.
pub fn rotation_distance(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    let d = a.coords.dot(&b.coords).abs().min(1.0);
    2.0 * d.acos()
}

/// Error of each moving joint between `sim` and `reference`, into `out` (model joint order,
/// moving joints only): the rotation angle for spherical joints, the absolute difference otherwise.
pub fn joint_errors(model: &Model, sim: &Pose, reference: &Pose, out: &mut Vec<f64>) {
    out.clear();
    for (i, j) in model.moving_joints() {
        let o = j.value_offset;
        out.push(match j.kind {
            JointKind::Spherical | JointKind::Floating => {
                rotation_distance(&sim.joint_rotation(model, i), &reference.joint_rotation(model, i))
            }
            _ => (sim.values[o] - reference.values[o]).abs(),
        });
    }
}

/// Plays `reference` on a humanoid built from `model`: builds it at the reference's first state and
/// steps at `config.rate` until the reference ends.
pub fn play(model: &Model, reference: &Reference, config: &PlaybackConfig) -> Result<PlaybackResult> {
    config.validate()?;
    let dt = 1.0 / config.rate;
    let mut scratch = ReferenceScratch::new(model);
    let mut target = ReferenceState::new(model);
    reference.state(model, reference.start(), dt, &mut scratch, &mut target);
    let pinned_root = target.pose.root;
    if config.root == RootMode::Fixed {
        zero_root_motion(&mut target);
    }
    let mut humanoid = Humanoid::new(model, config, &target)?;
    let steps = (reference.duration() / dt).round() as usize;
    let moving: Vec<String> = model.moving_joints().map(|(_, j)| j.name.clone()).collect();
    let mut sum_sq = vec![0.0; moving.len()];
    let mut max_err = vec![0.0f64; moving.len()];
    let mut errors = Vec::with_capacity(moving.len());
    let mut frames = Vec::with_capacity(steps);
    let mut events = Vec::new();
    let mut contacts = Vec::new();
    let mut was_touching = vec![false; model.links.len()];
    let (mut root_sq, mut max_lin, mut max_ang) = (0.0, 0.0f64, 0.0f64);
    let mut below_since: Option<f64> = None;
    let mut fell_at = None;
    let mut sim = Pose::rest(model);
    for n in 1..=steps {
        let t = reference.start() + n as f64 * dt;
        reference.state(model, t, dt, &mut scratch, &mut target);
        if config.root == RootMode::Fixed {
            target.pose.root = pinned_root;
            zero_root_motion(&mut target);
        }
        humanoid.step(model, &target)?;
        humanoid.pose(model, &mut sim);
        joint_errors(model, &sim, &target.pose, &mut errors);
        for (k, e) in errors.iter().enumerate() {
            sum_sq[k] += e * e;
            max_err[k] = max_err[k].max(*e);
        }
        let root_err = (sim.root.translation.vector - target.pose.root.translation.vector).norm();
        root_sq += root_err * root_err;
        let (l, a) = humanoid.max_speeds();
        max_lin = max_lin.max(l);
        max_ang = max_ang.max(a);
        let time = n as f64 * dt;
        humanoid.ground_contacts(&mut contacts);
        for (link, (&now, before)) in contacts.iter().zip(was_touching.iter_mut()).enumerate() {
            // Merged links share a body: report the body-owning link only.
            if model.links[link].parent_joint.is_some_and(|j| matches!(model.joints[j].kind, JointKind::Fixed)) {
                continue;
            }
            if now != *before {
                let name = model.links[link].name.clone();
                let kind = if now {
                    PlaybackEventKind::ContactBegin { link: name }
                } else {
                    PlaybackEventKind::ContactEnd { link: name }
                };
                events.push(PlaybackEvent { time, kind });
                *before = now;
            }
        }
        if config.root == RootMode::Free && fell_at.is_none() {
            let drop = target.pose.root.translation.vector.dot(&model.up) - humanoid.root_height();
            if drop > config.fall.root_drop {
                let since = *below_since.get_or_insert(time);
                if time - since >= config.fall.duration {
                    fell_at = Some(time);
                    events.push(PlaybackEvent { time, kind: PlaybackEventKind::Fall { drop } });
                }
            } else {
                below_since = None;
            }
        }
        let mean_error = if errors.is_empty() { 0.0 } else { errors.iter().sum::<f64>() / errors.len() as f64 };
        frames.push(SimFrame { time, pose: sim.clone(), mean_error });
    }
    let count = steps.max(1) as f64;
    let tracking: Vec<JointTracking> = moving
        .into_iter()
        .zip(sum_sq.iter().zip(&max_err))
        .map(|(joint, (s, m))| JointTracking { joint, rms: (s / count).sqrt(), max: *m })
        .collect();
    let mean_rms = tracking.iter().map(|t| t.rms).sum::<f64>() / tracking.len().max(1) as f64;
    Ok(PlaybackResult {
        rate: config.rate,
        root: config.root,
        frames,
        tracking,
        mean_rms,
        root_rms: (root_sq / count).sqrt(),
        events,
        fell_at,
        max_linear_speed: max_lin,
        max_angular_speed: max_ang,
        bodies: humanoid.num_bodies(),
        dofs: humanoid.num_dofs(),
        skipped_shapes: humanoid.skipped_shapes(),
    })
}

fn zero_root_motion(target: &mut ReferenceState) {
    target.root_linear.fill(0.0);
    target.root_angular.fill(0.0);
}
