//! Forward kinematics and link-point Jacobians.
//!
//! Frame convention: a joint places its child link at `parent * origin * motion(q)`, where `motion`
//! is a rotation about the joint axis (revolute, continuous), a translation along it (prismatic), the
//! joint quaternion (spherical) or a full transform (floating). This matches URDF and pybullet's
//! link frames (`getLinkState(...)[4:6]`).
//!
//! Generalised velocity layout used by Jacobians and IK ([`Model::num_velocities`]): root linear
//! velocity (3, world frame), root angular velocity (3, world frame), then each joint's DoFs in
//! joint order: one per 1-DoF joint, the child-frame angular velocity (3) for spherical joints,
//! and joint-frame translation (3) + child-frame rotation (3) for floating joints.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use crate::error::{KinematicsError, Result};
use crate::model::{JointKind, Model};
use crate::pose::{Pose, quat_at};

/// Number of root DoFs at the front of the generalised velocity.
pub const ROOT_DOFS: usize = 6;

impl Model {
    /// Size of the generalised velocity: 6 root DoFs plus the joint DoFs.
    pub fn num_velocities(&self) -> usize {
        ROOT_DOFS + self.num_dofs
    }

    /// Motion transform of joint `joint` for the given pose values.
    #[inline]
    pub fn joint_motion(&self, joint: usize, values: &[f64]) -> Isometry3<f64> {
        let j = &self.joints[joint];
        let o = j.value_offset;
        match j.kind {
            JointKind::Fixed => Isometry3::identity(),
            JointKind::Revolute { axis, .. } | JointKind::Continuous { axis } => {
                Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&axis, values[o]))
            }
            JointKind::Prismatic { axis, .. } => {
                Isometry3::from_parts(Translation3::from(axis.into_inner() * values[o]), UnitQuaternion::identity())
            }
            JointKind::Spherical => Isometry3::from_parts(Translation3::identity(), quat_at(values, o)),
            JointKind::Floating => Isometry3::from_parts(
                Translation3::new(values[o], values[o + 1], values[o + 2]),
                quat_at(values, o + 3),
            ),
        }
    }

    /// World pose of every link for `pose`, written into `out` (one entry per link).
    ///
    /// Allocates nothing; `out` must have `links.len()` entries. The pose is not validated here
    /// (see [`Pose::validate`]) so that per-frame loops pay nothing extra.
    pub fn forward_kinematics(&self, pose: &Pose, out: &mut [Isometry3<f64>]) -> Result<()> {
        if out.len() != self.links.len() {
            return Err(KinematicsError::Dimension {
                what: "link pose buffer",
                expected: self.links.len(),
                got: out.len(),
            });
        }
        if pose.values.len() != self.num_values {
            return Err(KinematicsError::Dimension {
                what: "pose values",
                expected: self.num_values,
                got: pose.values.len(),
            });
        }
        out[0] = pose.root;
        for j in &self.joints {
            let parent = &out[j.parent_link];
            // parent * origin, skipping the rotation product for the common rotation-free origin.
            let mut frame = if j.origin.rotation.into_inner().w == 1.0 {
                Isometry3::from_parts(
                    Translation3::from(parent.translation.vector + parent.rotation * j.origin.translation.vector),
                    parent.rotation,
                )
            } else {
                parent * j.origin
            };
            let o = j.value_offset;
            match j.kind {
                JointKind::Fixed => {}
                JointKind::Revolute { axis, .. } | JointKind::Continuous { axis } => {
                    frame.rotation *= UnitQuaternion::from_axis_angle(&axis, pose.values[o]);
                }
                JointKind::Spherical => frame.rotation *= quat_at(&pose.values, o),
                JointKind::Prismatic { axis, .. } => {
                    frame.translation.vector += frame.rotation * (axis.into_inner() * pose.values[o]);
                }
                JointKind::Floating => {
                    let t = Vector3::new(pose.values[o], pose.values[o + 1], pose.values[o + 2]);
                    frame.translation.vector += frame.rotation * t;
                    frame.rotation *= quat_at(&pose.values, o + 3);
                }
            }
            out[j.child_link] = frame;
        }
        Ok(())
    }

    /// Convenience wrapper of [`Model::forward_kinematics`] that allocates its output.
    pub fn link_poses(&self, pose: &Pose) -> Result<Vec<Isometry3<f64>>> {
        let mut out = vec![Isometry3::identity(); self.links.len()];
        self.forward_kinematics(pose, &mut out)?;
        Ok(out)
    }

    /// World axes and origins of every generalised-velocity column for the current link poses.
    ///
    /// For each DoF `d`, `axes[d]` is the world direction of the motion and `origins[d]` the point it
    /// rotates about; `linear[d]` says whether it translates. A point `p` moves with column
    /// `axes[d]` (linear) or `axes[d] × (p − origins[d])` (angular).
    pub fn velocity_axes(&self, link_poses: &[Isometry3<f64>], axes: &mut DofAxes) {
        let n = self.num_velocities();
        axes.resize(n);
        let root = &link_poses[0];
        for k in 0..3 {
            axes.axis[k] = Vector3::ith(k, 1.0);
            axes.origin[k] = Point3::origin();
            axes.linear[k] = true;
            axes.axis[3 + k] = Vector3::ith(k, 1.0);
            axes.origin[3 + k] = Point3::from(root.translation.vector);
            axes.linear[3 + k] = false;
        }
        for j in &self.joints {
            let child = &link_poses[j.child_link];
            let d = ROOT_DOFS + j.dof_offset;
            let o = Point3::from(child.translation.vector);
            match j.kind {
                JointKind::Fixed => {}
                JointKind::Revolute { axis, .. } | JointKind::Continuous { axis } => {
                    axes.axis[d] = child.rotation * axis.into_inner();
                    axes.origin[d] = o;
                    axes.linear[d] = false;
                }
                JointKind::Prismatic { axis, .. } => {
                    axes.axis[d] = child.rotation * axis.into_inner();
                    axes.origin[d] = o;
                    axes.linear[d] = true;
                }
                JointKind::Spherical => {
                    for k in 0..3 {
                        axes.axis[d + k] = child.rotation * Vector3::ith(k, 1.0);
                        axes.origin[d + k] = o;
                        axes.linear[d + k] = false;
                    }
                }
                JointKind::Floating => {
                    let frame = (link_poses[j.parent_link] * j.origin).rotation;
                    for k in 0..3 {
                        axes.axis[d + k] = frame * Vector3::ith(k, 1.0);
                        axes.origin[d + k] = o;
                        axes.linear[d + k] = true;
                        axes.axis[d + 3 + k] = child.rotation * Vector3::ith(k, 1.0);
                        axes.origin[d + 3 + k] = o;
                        axes.linear[d + 3 + k] = false;
                    }
                }
            }
        }
    }

    /// Generalised-velocity columns that move `link` (root DoFs first, then the chain's joints).
    pub fn link_dofs(&self, link: usize) -> Vec<usize> {
        let mut dofs: Vec<usize> = (0..ROOT_DOFS).collect();
        for j in self.chain_to(link) {
            let joint = &self.joints[j];
            let d = ROOT_DOFS + joint.dof_offset;
            dofs.extend(d..d + joint.kind.num_dofs());
        }
        dofs
    }

    /// 3 x [`Model::num_velocities`] Jacobian of the world position of `point` (link frame) on `link`.
    ///
    /// Column-major output (`out[3 * d + r]`), zero for DoFs that do not move the link.
    pub fn point_jacobian(
        &self,
        link_poses: &[Isometry3<f64>],
        link: usize,
        point: &Point3<f64>,
        out: &mut [f64],
    ) -> Result<()> {
        let n = self.num_velocities();
        if out.len() != 3 * n {
            return Err(KinematicsError::Dimension { what: "jacobian buffer", expected: 3 * n, got: out.len() });
        }
        out.fill(0.0);
        let mut axes = DofAxes::default();
        self.velocity_axes(link_poses, &mut axes);
        let p = link_poses[link] * point;
        for d in self.link_dofs(link) {
            let c = axes.column(d, &p);
            out[3 * d..3 * d + 3].copy_from_slice(c.as_slice());
        }
        Ok(())
    }

    /// Applies a generalised displacement `dv` (same layout as velocities) to `pose`.
    ///
    /// Root: `p += dv[0..3]`, `R = exp(dv[3..6]) R` (world frame). Spherical: `q = q exp(dv)` (child
    /// frame). One-value joints are added and clamped to their limits.
    pub fn integrate(&self, pose: &mut Pose, dv: &[f64]) {
        pose.root.translation.vector += Vector3::new(dv[0], dv[1], dv[2]);
        pose.root.rotation = UnitQuaternion::from_scaled_axis(Vector3::new(dv[3], dv[4], dv[5])) * pose.root.rotation;
        for (i, j) in self.joints.iter().enumerate() {
            let d = ROOT_DOFS + j.dof_offset;
            let o = j.value_offset;
            match j.kind {
                JointKind::Fixed => {}
                JointKind::Revolute { lower, upper, .. } | JointKind::Prismatic { lower, upper, .. } => {
                    pose.values[o] = (pose.values[o] + dv[d]).clamp(lower, upper);
                }
                JointKind::Continuous { .. } => pose.values[o] += dv[d],
                JointKind::Spherical => {
                    let q = pose.joint_rotation(self, i)
                        * UnitQuaternion::from_scaled_axis(Vector3::new(dv[d], dv[d + 1], dv[d + 2]));
                    pose.set_joint_rotation(self, i, q);
                }
                JointKind::Floating => {
                    // Translation DoFs are in the joint frame, which the stored translation uses too.
                    for k in 0..3 {
                        pose.values[o + k] += dv[d + k];
                    }
                    let q = pose.joint_rotation(self, i)
                        * UnitQuaternion::from_scaled_axis(Vector3::new(dv[d + 3], dv[d + 4], dv[d + 5]));
                    pose.set_joint_rotation(self, i, q);
                }
            }
        }
    }
}

impl Model {
    /// Generalised displacement `dv` taking pose `a` to pose `b`: the inverse of [`Model::integrate`]
    /// (exact for rotations up to π, limits aside).
    pub fn difference(&self, a: &Pose, b: &Pose, dv: &mut [f64]) {
        let dp = b.root.translation.vector - a.root.translation.vector;
        let dr = (b.root.rotation * a.root.rotation.inverse()).scaled_axis();
        dv[0..3].copy_from_slice(dp.as_slice());
        dv[3..6].copy_from_slice(dr.as_slice());
        for (i, j) in self.joints.iter().enumerate() {
            let d = ROOT_DOFS + j.dof_offset;
            let o = j.value_offset;
            match j.kind {
                JointKind::Fixed => {}
                JointKind::Revolute { .. } | JointKind::Continuous { .. } | JointKind::Prismatic { .. } => {
                    dv[d] = b.values[o] - a.values[o];
                }
                JointKind::Spherical | JointKind::Floating => {
                    let mut d = d;
                    if matches!(j.kind, JointKind::Floating) {
                        for k in 0..3 {
                            dv[d + k] = b.values[o + k] - a.values[o + k];
                        }
                        d += 3;
                    }
                    let r = (a.joint_rotation(self, i).inverse() * b.joint_rotation(self, i)).scaled_axis();
                    dv[d..d + 3].copy_from_slice(r.as_slice());
                }
            }
        }
    }
}

/// Per-DoF world axes, origins and kinds; reusable scratch for Jacobian assembly.
#[derive(Debug, Clone, Default)]
pub struct DofAxes {
    /// World direction of each DoF.
    pub axis: Vec<Vector3<f64>>,
    /// Point each angular DoF rotates about.
    pub origin: Vec<Point3<f64>>,
    /// Whether each DoF translates.
    pub linear: Vec<bool>,
}

impl DofAxes {
    fn resize(&mut self, n: usize) {
        self.axis.resize(n, Vector3::zeros());
        self.origin.resize(n, Point3::origin());
        self.linear.resize(n, false);
    }

    /// Jacobian column of DoF `d` for a world point `p`.
    #[inline]
    pub fn column(&self, d: usize, p: &Point3<f64>) -> Vector3<f64> {
        if self.linear[d] { self.axis[d] } else { self.axis[d].cross(&(p - self.origin[d])) }
    }
}
