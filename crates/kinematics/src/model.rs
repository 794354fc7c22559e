//! The kinematic tree: links, joints and their geometry, loaded from URDF.
//!
//! A [`Model`] is a tree of links connected by joints, with joints stored in topological order
//! (every joint's parent link is reached by an earlier joint or is the root link). The root link is
//! attached to the world by the pose's root transform (a floating base), so the same model serves
//! fixed-base use (root transform held constant) and free-floating humans.
//!
//! Units: every length is multiplied by the model scale at load time, so the loaded model is in the
//! caller's units (the bundled humanoid is authored in 4x metres and is loaded with scale 0.25, as
//! pybullet's `globalScaling = 0.25` does). Masses are kept; inertias are scaled by scale².

use nalgebra::{Isometry3, Matrix3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{KinematicsError, Result};

/// How a joint moves its child link relative to its parent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum JointKind {
    /// No motion; 0 values, 0 DoF.
    Fixed,
    /// Rotation about `axis` (joint frame) within `[lower, upper]` rad; 1 value, 1 DoF.
    Revolute {
        /// Unit rotation axis in the joint frame.
        axis: Unit<Vector3<f64>>,
        /// Lower limit (rad).
        lower: f64,
        /// Upper limit (rad).
        upper: f64,
    },
    /// Unlimited rotation about `axis`; 1 value, 1 DoF.
    Continuous {
        /// Unit rotation axis in the joint frame.
        axis: Unit<Vector3<f64>>,
    },
    /// Translation along `axis` within `[lower, upper]` (model units); 1 value, 1 DoF.
    Prismatic {
        /// Unit translation axis in the joint frame.
        axis: Unit<Vector3<f64>>,
        /// Lower limit (model units).
        lower: f64,
        /// Upper limit (model units).
        upper: f64,
    },
    /// Ball joint (pybullet's non-standard `spherical`): a unit quaternion (w, x, y, z), 3 DoF.
    Spherical,
    /// Free 6-DoF joint: translation (x, y, z) then quaternion (w, x, y, z); 7 values, 6 DoF.
    Floating,
}

impl JointKind {
    /// Number of stored values in a pose (quaternions take 4).
    pub fn num_values(&self) -> usize {
        match self {
            JointKind::Fixed => 0,
            JointKind::Revolute { .. } | JointKind::Continuous { .. } | JointKind::Prismatic { .. } => 1,
            JointKind::Spherical => 4,
            JointKind::Floating => 7,
        }
    }

    /// Number of degrees of freedom (velocity / feature dimension before any spec).
    pub fn num_dofs(&self) -> usize {
        match self {
            JointKind::Fixed => 0,
            JointKind::Revolute { .. } | JointKind::Continuous { .. } | JointKind::Prismatic { .. } => 1,
            JointKind::Spherical => 3,
            JointKind::Floating => 6,
        }
    }

    /// Position limits of a one-value joint, `None` for unlimited or multi-DoF joints.
    pub fn limits(&self) -> Option<(f64, f64)> {
        match *self {
            JointKind::Revolute { lower, upper, .. } | JointKind::Prismatic { lower, upper, .. } => {
                Some((lower, upper))
            }
            _ => None,
        }
    }
}

/// A joint of the tree.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Joint {
    /// Name from the URDF.
    pub name: String,
    /// Motion type and its parameters.
    pub kind: JointKind,
    /// Index of the parent link in [`Model::links`].
    pub parent_link: usize,
    /// Index of the child link in [`Model::links`].
    pub child_link: usize,
    /// Transform from the parent link frame to the joint frame at zero motion (scaled).
    pub origin: Isometry3<f64>,
    /// First index of this joint's values in [`crate::Pose::values`].
    pub value_offset: usize,
    /// First index of this joint's DoFs among the joint DoFs (root DoFs excluded).
    pub dof_offset: usize,
}

/// Collision or visual geometry of a link, in the link frame (scaled).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// Sphere of the given radius centred on the shape origin.
    Sphere {
        /// Radius.
        radius: f64,
    },
    /// Box with the given half extents along the shape axes.
    Box {
        /// Half extents (x, y, z).
        half_extents: Vector3<f64>,
    },
    /// Capsule along the shape's z axis: cylinder of `length` capped by hemispheres.
    Capsule {
        /// Radius.
        radius: f64,
        /// Length of the cylindrical part.
        length: f64,
    },
    /// Cylinder along the shape's z axis.
    Cylinder {
        /// Radius.
        radius: f64,
        /// Length.
        length: f64,
    },
    /// External mesh file (not loaded here), with its scale already multiplied by the model scale.
    Mesh {
        /// File name as written in the URDF.
        filename: String,
        /// Per-axis scale.
        scale: Vector3<f64>,
    },
}

/// A placed shape.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Collision {
    /// Shape frame relative to the link frame.
    pub origin: Isometry3<f64>,
    /// The shape.
    pub shape: Shape,
}

/// Mass properties of a link.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Inertial {
    /// Mass (kg).
    pub mass: f64,
    /// Centre-of-mass frame relative to the link frame.
    pub origin: Isometry3<f64>,
    /// Inertia tensor about the centre of mass, in the inertial frame.
    pub inertia: Matrix3<f64>,
}

/// A rigid link of the tree.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Link {
    /// Name from the URDF.
    pub name: String,
    /// Joint whose child this link is (`None` for the root link).
    pub parent_joint: Option<usize>,
    /// Mass properties, if the URDF gives them.
    pub inertial: Option<Inertial>,
    /// Collision shapes.
    pub collisions: Vec<Collision>,
}

/// A kinematic tree loaded from URDF.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Model {
    /// Robot name from the URDF.
    pub name: String,
    /// Links; index 0 is the root link.
    pub links: Vec<Link>,
    /// Joints in topological order.
    pub joints: Vec<Joint>,
    /// Scale that was applied to every length at load time.
    pub scale: f64,
    /// World "up" direction the model is authored for (Y for the bundled humanoid).
    pub up: Unit<Vector3<f64>>,
    /// Number of pose values over all joints.
    pub num_values: usize,
    /// Number of joint DoFs (root excluded).
    pub num_dofs: usize,
}

/// Options for loading a URDF.
#[derive(Debug, Clone, Copy)]
pub struct LoadOptions {
    /// Factor applied to every length (0.25 turns the bundled humanoid into metres).
    pub scale: f64,
    /// World up direction of the model's conventions.
    pub up: Vector3<f64>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { scale: 1.0, up: Vector3::z() }
    }
}

impl LoadOptions {
    /// The conventions of the bundled DeepMimic humanoid: scale 0.25 (4x metres to metres), Y up.
    pub fn deepmimic_humanoid() -> Self {
        Self { scale: 0.25, up: Vector3::y() }
    }
}

fn pose_to_isometry(pose: &urdf_rs::Pose, scale: f64) -> Isometry3<f64> {
    let [x, y, z] = pose.xyz.0;
    let [r, p, yaw] = pose.rpy.0;
    Isometry3::from_parts(
        Translation3::new(x * scale, y * scale, z * scale),
        UnitQuaternion::from_euler_angles(r, p, yaw),
    )
}

fn finite3(v: [f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl Model {
    /// Loads a URDF file (see [`Model::from_urdf_str`]).
    pub fn from_urdf_file(path: impl AsRef<std::path::Path>, options: LoadOptions) -> Result<Self> {
        let path = path.as_ref();
        let bytes =
            std::fs::read(path).map_err(|source| KinematicsError::Io { path: path.display().to_string(), source })?;
        let text = String::from_utf8_lossy(&bytes);
        Self::from_urdf_str(&text, options)
    }

    /// Parses URDF text into a model.
    ///
    /// Trailing NUL bytes and whitespace (the bundled pybullet file ends in a NUL) are tolerated;
    /// joints of type `planar`, joints with zero or non-finite axes, cycles, several roots and
    /// unknown link names are typed errors naming the joint or link.
    pub fn from_urdf_str(text: &str, options: LoadOptions) -> Result<Self> {
        if !(options.scale.is_finite() && options.scale > 0.0) {
            return Err(KinematicsError::BadValue {
                element: "model",
                name: "scale".into(),
                reason: format!("scale must be positive and finite, got {}", options.scale),
            });
        }
        let up = Unit::try_new(options.up, 1e-9).ok_or_else(|| KinematicsError::BadValue {
            element: "model",
            name: "up".into(),
            reason: "up direction must be non-zero".into(),
        })?;
        let trimmed = text.trim_end_matches(|c: char| c == '\0' || c.is_whitespace());
        let robot = urdf_rs::read_from_string(trimmed).map_err(|e| KinematicsError::UrdfParse(e.to_string()))?;
        Self::from_urdf_robot(&robot, options.scale, up)
    }

    fn from_urdf_robot(robot: &urdf_rs::Robot, scale: f64, up: Unit<Vector3<f64>>) -> Result<Self> {
        use std::collections::HashMap;
        if robot.links.is_empty() {
            return Err(KinematicsError::BadTree("the URDF has no links".into()));
        }
        let mut link_index: HashMap<&str, usize> = HashMap::new();
        for (i, link) in robot.links.iter().enumerate() {
            if link_index.insert(link.name.as_str(), i).is_some() {
                return Err(KinematicsError::BadTree(format!("link '{}' is defined twice", link.name)));
            }
        }
        // child link -> joint; parent link -> joints
        let mut parent_of: Vec<Option<usize>> = vec![None; robot.links.len()];
        let mut children: Vec<Vec<usize>> = vec![Vec::new(); robot.links.len()];
        for (j, joint) in robot.joints.iter().enumerate() {
            let lookup = |name: &str| {
                link_index.get(name).copied().ok_or_else(|| KinematicsError::UnsupportedJoint {
                    joint: joint.name.clone(),
                    reason: format!("refers to unknown link '{name}'"),
                })
            };
            let p = lookup(&joint.parent.link)?;
            let c = lookup(&joint.child.link)?;
            if let Some(other) = parent_of[c] {
                return Err(KinematicsError::BadTree(format!(
                    "link '{}' is the child of two joints ('{}' and '{}')",
                    joint.child.link, robot.joints[other].name, joint.name
                )));
            }
            parent_of[c] = Some(j);
            children[p].push(j);
        }
        let roots: Vec<usize> = (0..robot.links.len()).filter(|&l| parent_of[l].is_none()).collect();
        if roots.len() != 1 {
            let names: Vec<&str> = roots.iter().map(|&l| robot.links[l].name.as_str()).collect();
            return Err(KinematicsError::BadTree(format!(
                "expected exactly one root link, found {}: {:?}",
                roots.len(),
                names
            )));
        }
        // Breadth-first order from the root: links and joints in topological order.
        let mut link_order = vec![roots[0]];
        let mut joint_order = Vec::new();
        let mut head = 0;
        while head < link_order.len() {
            let l = link_order[head];
            head += 1;
            for &j in &children[l] {
                joint_order.push(j);
                link_order.push(link_index[robot.joints[j].child.link.as_str()]);
            }
        }
        if link_order.len() != robot.links.len() {
            return Err(KinematicsError::BadTree(
                "some links are not reachable from the root (a cycle in the joints)".into(),
            ));
        }
        let mut new_index = vec![0usize; robot.links.len()];
        for (new, &old) in link_order.iter().enumerate() {
            new_index[old] = new;
        }

        let mut links: Vec<Link> = Vec::with_capacity(link_order.len());
        for &old in &link_order {
            links.push(convert_link(&robot.links[old], scale)?);
        }
        let mut joints = Vec::with_capacity(joint_order.len());
        let (mut value_offset, mut dof_offset) = (0, 0);
        for (new_j, &old_j) in joint_order.iter().enumerate() {
            let uj = &robot.joints[old_j];
            let kind = convert_joint_kind(uj, scale)?;
            if !finite3(uj.origin.xyz.0) || !finite3(uj.origin.rpy.0) {
                return Err(KinematicsError::BadValue {
                    element: "joint",
                    name: uj.name.clone(),
                    reason: "origin has a non-finite value".into(),
                });
            }
            let parent_link = new_index[link_index[uj.parent.link.as_str()]];
            let child_link = new_index[link_index[uj.child.link.as_str()]];
            links[child_link].parent_joint = Some(new_j);
            let (nv, nd) = (kind.num_values(), kind.num_dofs());
            joints.push(Joint {
                name: uj.name.clone(),
                kind,
                parent_link,
                child_link,
                origin: pose_to_isometry(&uj.origin, scale),
                value_offset,
                dof_offset,
            });
            value_offset += nv;
            dof_offset += nd;
        }
        Ok(Model { name: robot.name.clone(), links, joints, scale, up, num_values: value_offset, num_dofs: dof_offset })
    }

    /// Index of the link with this name.
    pub fn link_index(&self, name: &str) -> Result<usize> {
        self.links
            .iter()
            .position(|l| l.name == name)
            .ok_or_else(|| KinematicsError::UnknownName { kind: "link", name: name.into() })
    }

    /// Index of the joint with this name.
    pub fn joint_index(&self, name: &str) -> Result<usize> {
        self.joints
            .iter()
            .position(|j| j.name == name)
            .ok_or_else(|| KinematicsError::UnknownName { kind: "joint", name: name.into() })
    }

    /// Joints that move (at least one DoF), in topological order.
    pub fn moving_joints(&self) -> impl Iterator<Item = (usize, &Joint)> {
        self.joints.iter().enumerate().filter(|(_, j)| j.kind.num_dofs() > 0)
    }

    /// Chain of joint indices from the root down to `link` (root-most first).
    pub fn chain_to(&self, link: usize) -> Vec<usize> {
        let mut chain = Vec::new();
        let mut l = link;
        while let Some(j) = self.links[l].parent_joint {
            chain.push(j);
            l = self.joints[j].parent_link;
        }
        chain.reverse();
        chain
    }

    /// Total mass of all links (kg).
    pub fn total_mass(&self) -> f64 {
        self.links.iter().filter_map(|l| l.inertial.as_ref()).map(|i| i.mass).sum()
    }
}

fn convert_joint_kind(uj: &urdf_rs::Joint, scale: f64) -> Result<JointKind> {
    let axis = || {
        let a = Vector3::from(uj.axis.xyz.0);
        if !finite3(uj.axis.xyz.0) {
            return Err(KinematicsError::UnsupportedJoint {
                joint: uj.name.clone(),
                reason: "axis has a non-finite component".into(),
            });
        }
        Unit::try_new(a, 1e-12)
            .ok_or_else(|| KinematicsError::UnsupportedJoint { joint: uj.name.clone(), reason: "axis is zero".into() })
    };
    let limits = |s: f64| {
        let (lo, hi) = (uj.limit.lower * s, uj.limit.upper * s);
        if lo.is_nan() || hi.is_nan() || lo > hi {
            return Err(KinematicsError::UnsupportedJoint {
                joint: uj.name.clone(),
                reason: format!("invalid limits [{}, {}]", uj.limit.lower, uj.limit.upper),
            });
        }
        Ok((lo, hi))
    };
    Ok(match uj.joint_type {
        urdf_rs::JointType::Fixed => JointKind::Fixed,
        urdf_rs::JointType::Revolute => {
            let (lower, upper) = limits(1.0)?;
            JointKind::Revolute { axis: axis()?, lower, upper }
        }
        urdf_rs::JointType::Continuous => JointKind::Continuous { axis: axis()? },
        urdf_rs::JointType::Prismatic => {
            let (lower, upper) = limits(scale)?;
            JointKind::Prismatic { axis: axis()?, lower, upper }
        }
        // urdf-rs fills a default axis and zero limits for spherical joints: they mean nothing here.
        urdf_rs::JointType::Spherical => JointKind::Spherical,
        urdf_rs::JointType::Floating => JointKind::Floating,
        urdf_rs::JointType::Planar => {
            return Err(KinematicsError::UnsupportedJoint {
                joint: uj.name.clone(),
                reason: "planar joints are not supported".into(),
            });
        }
    })
}

fn convert_link(ul: &urdf_rs::Link, scale: f64) -> Result<Link> {
    let bad = |reason: String| KinematicsError::BadValue { element: "link", name: ul.name.clone(), reason };
    let i = &ul.inertial;
    let inertial = if i.mass.value > 0.0 || i.inertia.ixx != 0.0 {
        if !i.mass.value.is_finite() || i.mass.value < 0.0 {
            return Err(bad(format!("mass {} is not a finite non-negative number", i.mass.value)));
        }
        let t = &i.inertia;
        let s2 = scale * scale;
        let inertia = Matrix3::new(t.ixx, t.ixy, t.ixz, t.ixy, t.iyy, t.iyz, t.ixz, t.iyz, t.izz) * s2;
        if inertia.iter().any(|v| !v.is_finite()) {
            return Err(bad("inertia has a non-finite entry".into()));
        }
        Some(Inertial { mass: i.mass.value, origin: pose_to_isometry(&i.origin, scale), inertia })
    } else {
        None
    };
    let mut collisions = Vec::with_capacity(ul.collision.len());
    for c in &ul.collision {
        let shape = match &c.geometry {
            urdf_rs::Geometry::Sphere { radius } => Shape::Sphere { radius: radius * scale },
            urdf_rs::Geometry::Box { size } => Shape::Box { half_extents: Vector3::from(size.0) * (0.5 * scale) },
            urdf_rs::Geometry::Capsule { radius, length } => {
                Shape::Capsule { radius: radius * scale, length: length * scale }
            }
            urdf_rs::Geometry::Cylinder { radius, length } => {
                Shape::Cylinder { radius: radius * scale, length: length * scale }
            }
            urdf_rs::Geometry::Mesh { filename, scale: s } => Shape::Mesh {
                filename: filename.clone(),
                scale: Vector3::from(s.as_ref().map(|v| v.0).unwrap_or([1.0; 3])) * scale,
            },
        };
        collisions.push(Collision { origin: pose_to_isometry(&c.origin, scale), shape });
    }
    Ok(Link { name: ul.name.clone(), parent_joint: None, inertial, collisions })
}
