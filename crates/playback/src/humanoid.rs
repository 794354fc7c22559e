//! The rapier world of one humanoid: a reduced-coordinate multibody built from the [`Model`].
//!
//! Mapping from the model:
//! - Links joined by fixed joints are merged into one rigid body (masses, inertias and shapes
//!   combined), so the bundled humanoid's 16 links become 13 bodies.
//! - Every moving joint becomes a multibody joint whose parent frame is the URDF joint origin and
//!   whose child frame is the child link frame, so rapier's joint coordinates are exactly the
//!   model's joint values: the spherical joint rotation is the pose quaternion, the revolute angle
//!   the pose angle (revolute frames are turned so that rapier's X axis is the URDF axis).
//! - Masses and inertias come from the URDF `<inertial>` (colliders carry no density);
//!   collision shapes from `<collision>` (spheres, boxes, capsules along z, cylinders along z;
//!   meshes are skipped and counted). Directly joined links never collide with each other.
//!
//! Motors: each DoF gets a rapier motor with a position target, a velocity target (feed-forward),
//! stiffness, damping and a torque limit. Rapier measures a spherical joint's angular "positions"
//! as the time integral of its angular velocity, which drifts away from the actual rotation (the
//! integral of angular velocity is not a rotation); a position target given in those coordinates
//! makes the joint settle at the wrong rotation. So targets are never given as absolute angles:
//! each step the rotation error `log(q* q⁻¹)` is computed from the actual joint rotation and the
//! target set to `coordinate + error`, which makes the motor's spring act on the true error.

use mneme_kinematics::{JointKind, Model, Pose, Shape};
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use rapier3d_f64::prelude::*;

use crate::config::{PlaybackConfig, RootMode};
use crate::error::{PlaybackError, Result};
use crate::reference::ReferenceState;

const HUMANOID_GROUP: Group = Group::GROUP_1;
const GROUND_GROUP: Group = Group::GROUP_2;

/// Converts a nalgebra vector to rapier's.
fn v(p: &Vector3<f64>) -> Vector {
    Vector::new(p.x, p.y, p.z)
}

fn vn(p: Vector) -> Vector3<f64> {
    Vector3::new(p.x, p.y, p.z)
}

fn q(r: &UnitQuaternion<f64>) -> Rotation {
    Rotation::from_xyzw(r.i, r.j, r.k, r.w).normalize()
}

fn qn(r: Rotation) -> UnitQuaternion<f64> {
    UnitQuaternion::new_normalize(nalgebra::Quaternion::new(r.w, r.x, r.y, r.z))
}

fn iso(p: &Isometry3<f64>) -> rapier3d_f64::math::Pose {
    rapier3d_f64::math::Pose::from_parts(v(&p.translation.vector), q(&p.rotation))
}

fn ison(p: &rapier3d_f64::math::Pose) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(vn(p.translation)), qn(p.rotation))
}

/// One simulated DoF group (a moving joint of the model).
#[derive(Debug, Clone)]
struct SimJoint {
    /// Index in `model.joints`.
    joint: usize,
    /// Multibody link id of the child body.
    link: usize,
    /// Angular (spherical), one angular (revolute/continuous) or one linear (prismatic).
    kind: SimJointKind,
    gains: crate::config::JointGains,
    limits: Option<(f64, f64)>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SimJointKind {
    Spherical,
    Angle,
    Slide,
}

/// A humanoid in a rapier world, stepping at a fixed rate.
pub struct Humanoid {
    world: PhysicsWorld,
    mb: MultibodyIndex,
    /// Rigid body of each model link (merged through fixed joints) and the link's frame in it.
    link_body: Vec<(RigidBodyHandle, Isometry3<f64>)>,
    bodies: Vec<RigidBodyHandle>,
    joints: Vec<SimJoint>,
    root: RigidBodyHandle,
    root_mode: RootMode,
    root_gains: crate::config::JointGains,
    ground: Option<ColliderHandle>,
    up: Vector3<f64>,
    dt: f64,
    time: f64,
    steps: usize,
    skipped_shapes: usize,
    /// Scratch: generalised velocity buffer for initial conditions.
    scratch: Vec<f64>,
}

impl std::fmt::Debug for Humanoid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Humanoid")
            .field("bodies", &self.bodies.len())
            .field("joints", &self.joints.len())
            .field("root_mode", &self.root_mode)
            .field("time", &self.time)
            .finish()
    }
}

impl Humanoid {
    /// Builds the humanoid at `start` (pose and velocities) under `config`.
    pub fn new(model: &Model, config: &PlaybackConfig, start: &ReferenceState) -> Result<Self> {
        config.validate()?;
        start.pose.validate(model)?;
        let mut world = PhysicsWorld::new();
        world.gravity = v(&(-config.gravity * model.up.into_inner()));
        world.integration_parameters.dt = 1.0 / config.rate;
        world.integration_parameters.num_solver_iterations = config.solver_iterations;
        world.integration_parameters.num_internal_pgs_iterations = config.pgs_iterations;

        // Group links into bodies through fixed joints.
        let n = model.links.len();
        let mut owner = vec![0usize; n]; // body-owning link of every link
        let mut offset = vec![Isometry3::identity(); n];
        for j in &model.joints {
            if matches!(j.kind, JointKind::Fixed) {
                owner[j.child_link] = owner[j.parent_link];
                offset[j.child_link] = offset[j.parent_link] * j.origin;
            } else {
                if matches!(j.kind, JointKind::Floating) {
                    return Err(PlaybackError::Model(format!(
                        "joint '{}' is floating: only the root may float",
                        j.name
                    )));
                }
                owner[j.child_link] = j.child_link;
            }
        }
        let link_poses = model.link_poses(&start.pose)?;
        let filter = GROUND_GROUP | if config.self_collision { HUMANOID_GROUP } else { Group::NONE };
        let groups = InteractionGroups::new(HUMANOID_GROUP, filter, InteractionTestMode::And);
        let mut body_of_link: Vec<Option<RigidBodyHandle>> = vec![None; n];
        let mut bodies = Vec::new();
        let mut skipped_shapes = 0;
        for owner_link in (0..n).filter(|&l| owner[l] == l) {
            let members: Vec<usize> = (0..n).filter(|&l| owner[l] == owner_link).collect();
            let mut mass = MassProperties::default();
            for &l in &members {
                if let Some(inertial) = &model.links[l].inertial {
                    if !(inertial.mass.is_finite() && inertial.mass > 0.0) {
                        return Err(PlaybackError::Model(format!(
                            "link '{}' has mass {}",
                            model.links[l].name, inertial.mass
                        )));
                    }
                    let frame = offset[l] * inertial.origin;
                    let r = frame.rotation.to_rotation_matrix();
                    let inertia: Matrix3<f64> = r.matrix() * inertial.inertia * r.matrix().transpose();
                    let m3 = rapier3d_f64::math::Matrix::from_cols_array(&[
                        inertia[(0, 0)],
                        inertia[(1, 0)],
                        inertia[(2, 0)],
                        inertia[(0, 1)],
                        inertia[(1, 1)],
                        inertia[(2, 1)],
                        inertia[(0, 2)],
                        inertia[(1, 2)],
                        inertia[(2, 2)],
                    ]);
                    mass += MassProperties::with_inertia_matrix(v(&frame.translation.vector), inertial.mass, m3);
                }
            }
            if mass.mass() <= 0.0 || !mass.mass().is_finite() {
                return Err(PlaybackError::Model(format!(
                    "link '{}' (with its fixed children) has no mass: multibody links need an <inertial>",
                    model.links[owner_link].name
                )));
            }
            let builder = if owner_link == 0 {
                match config.root {
                    RootMode::Fixed => RigidBodyBuilder::fixed(),
                    // Servoed by root motors (see `set_root_motors`).
                    RootMode::Kinematic | RootMode::Free => RigidBodyBuilder::dynamic(),
                }
            } else {
                RigidBodyBuilder::dynamic()
            };
            let rb =
                builder.pose(iso(&link_poses[owner_link])).additional_mass_properties(mass).can_sleep(false).build();
            let handle = world.bodies.insert(rb);
            for &l in &members {
                for c in &model.links[l].collisions {
                    let Some(shape) = collider_for(&c.shape) else {
                        skipped_shapes += 1;
                        continue;
                    };
                    let (builder, turn) = shape;
                    let at = offset[l] * c.origin * turn;
                    let col = builder
                        .position(iso(&at))
                        .density(0.0)
                        .friction(config.friction)
                        .collision_groups(groups)
                        .build();
                    world.colliders.insert_with_parent(col, handle, &mut world.bodies);
                }
            }
            for &l in &members {
                body_of_link[l] = Some(handle);
            }
            bodies.push(handle);
        }
        let link_body: Vec<(RigidBodyHandle, Isometry3<f64>)> =
            (0..n).map(|l| (body_of_link[l].expect("every link has a body"), offset[l])).collect();

        // Joints.
        let mut joints = Vec::new();
        let mut handles = Vec::new();
        for (ji, j) in model.joints.iter().enumerate() {
            let (kind, axis) = match j.kind {
                JointKind::Fixed => continue,
                JointKind::Spherical => (SimJointKind::Spherical, Vector3::x_axis()),
                JointKind::Revolute { axis, .. } | JointKind::Continuous { axis } => (SimJointKind::Angle, axis),
                JointKind::Prismatic { axis, .. } => (SimJointKind::Slide, axis),
                JointKind::Floating => unreachable!("rejected above"),
            };
            let limits = j.kind.limits();
            if let Some((lo, hi)) = limits
                && !(lo.is_finite() && hi.is_finite() && lo <= hi)
            {
                return Err(PlaybackError::Model(format!("joint '{}' has limits [{lo}, {hi}]", j.name)));
            }
            let (parent_body, parent_offset) = link_body[j.parent_link];
            let child_body = link_body[j.child_link].0;
            // Rapier's first free axis is X: turn the frames so that X is the joint axis.
            let turn = UnitQuaternion::rotation_between(&Vector3::x(), &axis)
                .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI));
            let turn = Isometry3::from_parts(Translation3::identity(), turn);
            let (frame1, frame2) = match kind {
                SimJointKind::Spherical => (parent_offset * j.origin, Isometry3::identity()),
                _ => (parent_offset * j.origin * turn, turn),
            };
            let mask = match kind {
                SimJointKind::Spherical => JointAxesMask::LOCKED_SPHERICAL_AXES,
                SimJointKind::Angle => JointAxesMask::LOCKED_REVOLUTE_AXES,
                SimJointKind::Slide => JointAxesMask::LOCKED_PRISMATIC_AXES,
            };
            let mut data = GenericJointBuilder::new(mask)
                .local_frame1(iso(&frame1))
                .local_frame2(iso(&frame2))
                .contacts_enabled(false)
                .build();
            if let Some((lo, hi)) = limits {
                let axis = if kind == SimJointKind::Slide { JointAxis::LinX } else { JointAxis::AngX };
                data.set_limits(axis, [lo, hi]);
            }
            let handle = world
                .multibody_joints
                .insert(parent_body, child_body, data, true)
                .ok_or_else(|| PlaybackError::Model(format!("rapier refused joint '{}'", j.name)))?;
            handles.push(handle);
            joints.push(SimJoint { joint: ji, link: 0, kind, gains: config.gains_for(&j.name), limits });
        }
        if joints.is_empty() {
            return Err(PlaybackError::Model("the model has no moving joint".into()));
        }
        let Some((mb, _)) = world.multibody_joints.rigid_body_link(link_body[0].0).map(|l| (l.multibody, l.id)) else {
            return Err(PlaybackError::Model("the root link is not part of the multibody".into()));
        };
        for (sj, h) in joints.iter_mut().zip(&handles) {
            let (_, link) =
                world.multibody_joints.get(*h).ok_or_else(|| PlaybackError::Model("lost a joint".into()))?;
            sj.link = link;
        }
        let ground = if config.has_ground() {
            let g = world.bodies.insert(RigidBodyBuilder::fixed().build());
            let col = ColliderBuilder::halfspace(rapier3d_f64::na::Unit::new_unchecked(v(&model.up.into_inner())))
                .friction(config.friction)
                .collision_groups(InteractionGroups::new(GROUND_GROUP, HUMANOID_GROUP, InteractionTestMode::And))
                .build();
            Some(world.colliders.insert_with_parent(col, g, &mut world.bodies))
        } else {
            None
        };
        let mut me = Self {
            world,
            mb,
            link_body,
            bodies,
            joints,
            root: body_of_link[0].expect("root body"),
            root_mode: config.root,
            root_gains: config.root_gains,
            ground,
            up: model.up.into_inner(),
            dt: 1.0 / config.rate,
            time: 0.0,
            steps: 0,
            skipped_shapes,
            scratch: Vec::new(),
        };
        if let Some(mbody) = me.world.multibody_joints.get_multibody_mut(mb) {
            mbody.set_self_contacts_enabled(config.self_collision);
        }
        me.set_state(model, start)?;
        Ok(me)
    }

    /// Puts the humanoid in `state` (pose and velocities), as at the start of a run.
    fn set_state(&mut self, model: &Model, state: &ReferenceState) -> Result<()> {
        let root_pose = state.pose.root * self.link_body[0].1.inverse();
        if let Some(rb) = self.world.bodies.get_mut(self.root) {
            rb.set_position(iso(&root_pose), true);
        }
        let root_dofs = if self.root_mode == RootMode::Fixed { 0 } else { 6 };
        let Some(mbody) = self.world.multibody_joints.get_multibody_mut(self.mb) else {
            return Err(PlaybackError::Model("lost the multibody".into()));
        };
        mbody.forward_kinematics(&self.world.bodies, true);
        let ndofs = mbody.ndofs();
        self.scratch.clear();
        self.scratch.resize(ndofs, 0.0);
        let mut vel = vec![0.0; ndofs];
        // Displacements from the zero configuration (every joint is still at zero).
        for sj in &self.joints {
            let j = &model.joints[sj.joint];
            let a = mbody.link(sj.link).map(|l| l.assembly_id()).unwrap_or(0);
            match sj.kind {
                SimJointKind::Spherical => {
                    let r = state.pose.joint_rotation(model, sj.joint).scaled_axis();
                    self.scratch[a..a + 3].copy_from_slice(r.as_slice());
                    vel[a..a + 3].copy_from_slice(&state.joint_velocity[j.dof_offset..j.dof_offset + 3]);
                }
                SimJointKind::Angle | SimJointKind::Slide => {
                    self.scratch[a] = state.pose.values[j.value_offset];
                    vel[a] = state.joint_velocity[j.dof_offset];
                }
            }
        }
        if root_dofs == 6 {
            vel[0..3].copy_from_slice(state.root_linear.as_slice());
            vel[3..6].copy_from_slice(state.root_angular.as_slice());
        }
        mbody.apply_displacements(&self.scratch);
        mbody.forward_kinematics(&self.world.bodies, true);
        mbody.update_rigid_bodies(&mut self.world.bodies, true);
        mbody.generalized_velocity_mut().copy_from_slice(&vel);
        self.time = 0.0;
        self.steps = 0;
        Ok(())
    }

    /// Physics step (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Simulated time since the start (s).
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Number of rigid bodies of the humanoid (links merged through fixed joints).
    pub fn num_bodies(&self) -> usize {
        self.bodies.len()
    }

    /// Number of generalised velocities of the multibody (6 more with a free root).
    pub fn num_dofs(&self) -> usize {
        self.world.multibody_joints.get_multibody(self.mb).map(|m| m.ndofs()).unwrap_or(0)
    }

    /// Collision shapes that could not be simulated (meshes).
    pub fn skipped_shapes(&self) -> usize {
        self.skipped_shapes
    }

    /// Advances one physics step towards `target` (the reference at the end of the step).
    ///
    /// The root follows `target` in kinematic mode; the motors aim at the target's joint values
    /// and velocities. A non-finite state is an error and the humanoid must not be stepped again.
    pub fn step(&mut self, model: &Model, target: &ReferenceState) -> Result<()> {
        self.set_motors(model, target);
        if self.root_mode == RootMode::Kinematic {
            self.set_root_motors(target);
        }
        self.world.step();
        self.time += self.dt;
        self.steps += 1;
        self.check_finite()
    }

    /// Drives the free root towards the reference root pose and velocity with the six root motors,
    /// on the true position and rotation errors (world axes, like the free joint's coordinates).
    fn set_root_motors(&mut self, target: &ReferenceState) {
        let wanted = target.pose.root * self.link_body[0].1.inverse();
        let current = ison(self.world.bodies[self.root].position());
        let g = self.root_gains;
        let Some(mbody) = self.world.multibody_joints.get_multibody_mut(self.mb) else { return };
        let Some(root) = mbody.link_mut(0) else { return };
        let coords = root.joint.coords();
        let dp = wanted.translation.vector - current.translation.vector;
        let dr = (wanted.rotation * current.rotation.inverse()).scaled_axis();
        // The root body's velocity is that of its origin: the reference root's plus ω × offset.
        let offset = wanted.translation.vector - target.pose.root.translation.vector;
        let lin = target.root_linear + target.root_angular.cross(&offset);
        let data = &mut root.joint.data;
        let axes =
            [JointAxis::LinX, JointAxis::LinY, JointAxis::LinZ, JointAxis::AngX, JointAxis::AngY, JointAxis::AngZ];
        for (k, axis) in axes.into_iter().enumerate() {
            let (error, vel) = if k < 3 { (dp[k], lin[k]) } else { (dr[k - 3], target.root_angular[k - 3]) };
            data.set_motor(axis, coords[k] + error, vel, g.stiffness, g.damping);
            data.set_motor_max_force(axis, g.max_torque);
        }
    }

    fn set_motors(&mut self, model: &Model, target: &ReferenceState) {
        let Some(mbody) = self.world.multibody_joints.get_multibody_mut(self.mb) else { return };
        for sj in &self.joints {
            let j = &model.joints[sj.joint];
            let Some(link) = mbody.link_mut(sj.link) else { continue };
            let g = sj.gains;
            let coords = link.joint.coords();
            match sj.kind {
                SimJointKind::Spherical => {
                    let current = qn(link.joint.joint_rot());
                    let wanted = target.pose.joint_rotation(model, sj.joint);
                    let error = (wanted * current.inverse()).scaled_axis();
                    for (k, axis) in [JointAxis::AngX, JointAxis::AngY, JointAxis::AngZ].into_iter().enumerate() {
                        let data = &mut link.joint.data;
                        data.set_motor(
                            axis,
                            coords[3 + k] + error[k],
                            target.joint_velocity[j.dof_offset + k],
                            g.stiffness,
                            g.damping,
                        );
                        data.set_motor_max_force(axis, g.max_torque);
                    }
                }
                SimJointKind::Angle | SimJointKind::Slide => {
                    let (axis, c) = if sj.kind == SimJointKind::Slide {
                        (JointAxis::LinX, coords[0])
                    } else {
                        (JointAxis::AngX, coords[3])
                    };
                    let mut wanted = target.pose.values[j.value_offset];
                    if let Some((lo, hi)) = sj.limits {
                        wanted = wanted.clamp(lo, hi);
                    }
                    // Continuous joints: aim along the shorter way round.
                    if matches!(j.kind, JointKind::Continuous { .. }) {
                        let d = wanted - c;
                        wanted = c + (d + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
                            - std::f64::consts::PI;
                    }
                    let data = &mut link.joint.data;
                    data.set_motor(axis, wanted, target.joint_velocity[j.dof_offset], g.stiffness, g.damping);
                    data.set_motor_max_force(axis, g.max_torque);
                }
            }
        }
    }

    fn check_finite(&self) -> Result<()> {
        let bad = |what: String| PlaybackError::Diverged { time: self.time, step: self.steps, what };
        for &h in &self.bodies {
            let rb = &self.world.bodies[h];
            let p = rb.position();
            let ok = p.translation.is_finite()
                && p.rotation.is_finite()
                && rb.linvel().is_finite()
                && rb.angvel().is_finite();
            if !ok {
                return Err(bad(format!("body {h:?} has a non-finite pose or velocity")));
            }
        }
        if let Some(mbody) = self.world.multibody_joints.get_multibody(self.mb)
            && mbody.generalized_velocity().iter().any(|x| !x.is_finite())
        {
            return Err(bad("non-finite joint velocity".into()));
        }
        if !self.world.quarantine().is_empty() {
            return Err(bad("rapier quarantined a body with a non-finite state".into()));
        }
        Ok(())
    }

    /// The simulated pose, into `out`.
    pub fn pose(&self, model: &Model, out: &mut Pose) {
        let root = ison(self.world.bodies[self.root].position()) * self.link_body[0].1;
        out.root = root;
        out.values.resize(model.num_values, 0.0);
        let Some(mbody) = self.world.multibody_joints.get_multibody(self.mb) else { return };
        for sj in &self.joints {
            let j = &model.joints[sj.joint];
            let Some(link) = mbody.link(sj.link) else { continue };
            match sj.kind {
                SimJointKind::Spherical => out.set_joint_rotation(model, sj.joint, qn(link.joint().joint_rot())),
                SimJointKind::Angle => out.values[j.value_offset] = link.joint().coords()[3],
                SimJointKind::Slide => out.values[j.value_offset] = link.joint().coords()[0],
            }
        }
    }

    /// World pose of every model link as rapier has it (bodies times the fixed offsets).
    pub fn link_poses(&self, out: &mut Vec<Isometry3<f64>>) {
        out.clear();
        out.extend(self.link_body.iter().map(|(h, off)| ison(self.world.bodies[*h].position()) * off));
    }

    /// Largest linear speed of any body (m/s) and angular speed (rad/s), relative to the root in
    /// kinematic mode.
    pub fn max_speeds(&self) -> (f64, f64) {
        self.bodies.iter().fold((0.0f64, 0.0f64), |(l, a), h| {
            let rb = &self.world.bodies[*h];
            (l.max(rb.linvel().length()), a.max(rb.angvel().length()))
        })
    }

    /// The fastest joint: its model joint index and its speed (rad/s; m/s for prismatic).
    pub fn fastest_joint(&self) -> (usize, f64) {
        let Some(mbody) = self.world.multibody_joints.get_multibody(self.mb) else { return (0, 0.0) };
        let v = mbody.generalized_velocity();
        self.joints.iter().fold((0, 0.0), |best, sj| {
            let Some(link) = mbody.link(sj.link) else { return best };
            let a = link.assembly_id();
            let n = if sj.kind == SimJointKind::Spherical { 3 } else { 1 };
            let speed = v.rows(a, n).norm();
            if speed > best.1 { (sj.joint, speed) } else { best }
        })
    }

    /// Height of the root link above the ground plane (along the model's up).
    pub fn root_height(&self) -> f64 {
        let p = ison(self.world.bodies[self.root].position()) * self.link_body[0].1;
        p.translation.vector.dot(&self.up)
    }

    /// Whether each model link's body touches the ground (links merged into one body share its
    /// flag), into `out`. Allocates nothing once `out` has grown.
    pub fn ground_contacts(&self, out: &mut Vec<bool>) {
        out.clear();
        out.resize(self.link_body.len(), false);
        let Some(g) = self.ground else { return };
        for pair in self.world.narrow_phase.contact_pairs_with(g) {
            if !pair.has_any_active_contact() {
                continue;
            }
            let other = if pair.collider1 == g { pair.collider2 } else { pair.collider1 };
            let Some(body) = self.world.colliders.get(other).and_then(|c| c.parent()) else { continue };
            for (flag, (h, _)) in out.iter_mut().zip(&self.link_body) {
                *flag |= *h == body;
            }
        }
    }
}

/// Rapier collider for a model shape, with the extra turn needed to match the model's axis.
fn collider_for(shape: &Shape) -> Option<(ColliderBuilder, Isometry3<f64>)> {
    let none = Isometry3::identity();
    Some(match *shape {
        Shape::Sphere { radius } => (ColliderBuilder::ball(radius), none),
        Shape::Box { half_extents } => (ColliderBuilder::cuboid(half_extents.x, half_extents.y, half_extents.z), none),
        Shape::Capsule { radius, length } => (ColliderBuilder::capsule_z(0.5 * length, radius), none),
        Shape::Cylinder { radius, length } => (
            // Rapier's cylinder runs along y; the URDF's along z.
            ColliderBuilder::cylinder(0.5 * length, radius),
            Isometry3::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
            ),
        ),
        Shape::Mesh { .. } => return None,
    })
}
