//! Virtual mocap markers fixed to links.
//!
//! A [`MarkerSet`] lists points in link frames. [`MarkerSet::from_collision_geometry`] places a
//! default set on the surface of each link's collision shapes, the way a mocap technician puts
//! markers on the skin: 3 on a sphere, 3 on a capsule (two ends and the middle, at different
//! sides so twist about the long axis is observable), 4 on a box (corners of its top face and one
//! below). For the bundled humanoid this gives 47 markers on 15 links.

use nalgebra::{Isometry3, Point3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{KinematicsError, Result};
use crate::features::yaw_about;
use crate::model::{Model, Shape};

/// One marker: a point fixed in a link frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Marker {
    /// Name, `<link>_<k>` for the default set.
    pub name: String,
    /// Index of the link it is attached to.
    pub link: usize,
    /// Position in the link frame (model units).
    pub offset: Point3<f64>,
}

/// The markers of a model, in a fixed order shared by marker frames and IK.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MarkerSet {
    /// Markers in order.
    pub markers: Vec<Marker>,
}

impl MarkerSet {
    /// A default set placed on the collision shapes of every link that has one.
    pub fn from_collision_geometry(model: &Model) -> Result<Self> {
        let mut markers = Vec::new();
        for (li, link) in model.links.iter().enumerate() {
            let mut k = 0;
            for c in &link.collisions {
                let local: Vec<Vector3<f64>> = match &c.shape {
                    Shape::Sphere { radius } => vec![
                        Vector3::new(*radius, 0.0, 0.0),
                        Vector3::new(0.0, 0.0, *radius),
                        Vector3::new(0.0, 0.0, -*radius),
                    ],
                    Shape::Capsule { radius, length } | Shape::Cylinder { radius, length } => {
                        let h = 0.5 * length;
                        vec![
                            Vector3::new(*radius, 0.0, h),
                            Vector3::new(0.0, *radius, 0.0),
                            Vector3::new(-*radius, 0.0, -h),
                        ]
                    }
                    Shape::Box { half_extents: e } => vec![
                        Vector3::new(e.x, e.y, e.z),
                        Vector3::new(e.x, e.y, -e.z),
                        Vector3::new(-e.x, e.y, e.z),
                        Vector3::new(-e.x, -e.y, -e.z),
                    ],
                    Shape::Mesh { .. } => Vec::new(),
                };
                for v in local {
                    markers.push(Marker {
                        name: format!("{}_{k}", link.name),
                        link: li,
                        offset: c.origin * Point3::from(v),
                    });
                    k += 1;
                }
            }
        }
        if markers.is_empty() {
            return Err(KinematicsError::BadTree("no link has collision geometry to place markers on".into()));
        }
        Ok(Self { markers })
    }

    /// Number of markers.
    pub fn len(&self) -> usize {
        self.markers.len()
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.markers.is_empty()
    }

    /// World positions of all markers for the given link poses, into `out` (no allocation).
    pub fn positions(&self, link_poses: &[Isometry3<f64>], out: &mut [Point3<f64>]) -> Result<()> {
        if out.len() != self.markers.len() {
            return Err(KinematicsError::Dimension {
                what: "marker buffer",
                expected: self.markers.len(),
                got: out.len(),
            });
        }
        for (m, o) in self.markers.iter().zip(out.iter_mut()) {
            *o = link_poses[m.link] * m.offset;
        }
        Ok(())
    }

    /// Marker positions as heading-invariant features, `x, y, z` per marker into `out` (3 values per
    /// marker, no allocation): relative to the root's horizontal position and turned by minus the
    /// root's heading (its yaw about `up`), the component along `up` kept as a height. A body that
    /// walks or turns keeps the same features; what a marker-based learner sees of a primitive.
    pub fn heading_frame_positions(
        &self,
        link_poses: &[Isometry3<f64>],
        root: &Isometry3<f64>,
        up: &Unit<Vector3<f64>>,
        out: &mut [f64],
    ) -> Result<()> {
        if out.len() != 3 * self.markers.len() {
            return Err(KinematicsError::Dimension {
                what: "marker feature buffer",
                expected: 3 * self.markers.len(),
                got: out.len(),
            });
        }
        let heading = UnitQuaternion::from_axis_angle(up, -yaw_about(&root.rotation, up));
        let origin = root.translation.vector - up.into_inner() * root.translation.vector.dot(up);
        for (m, o) in self.markers.iter().zip(out.chunks_exact_mut(3)) {
            let p = heading * ((link_poses[m.link] * m.offset).coords - origin);
            o.copy_from_slice(p.as_slice());
        }
        Ok(())
    }

    /// Channel names of [`Self::heading_frame_positions`]: `<marker>_x`, `_y`, `_z`.
    pub fn feature_names(&self) -> Vec<String> {
        self.markers.iter().flat_map(|m| ["x", "y", "z"].map(|a| format!("{}_{a}", m.name))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundled::bundled_humanoid;
    use crate::pose::Pose;
    use nalgebra::Translation3;

    #[test]
    fn heading_frame_positions_do_not_change_when_the_body_walks_or_turns() {
        let model = bundled_humanoid().unwrap();
        let set = MarkerSet::from_collision_geometry(&model).unwrap();
        let mut pose = Pose::rest(&model);
        // A tilted, raised root, so the heading is not the whole rotation.
        pose.root =
            Isometry3::from_parts(Translation3::new(0.3, 0.9, -0.2), UnitQuaternion::from_euler_angles(0.4, 0.2, -0.3));
        let features = |pose: &Pose| {
            let mut links = vec![Isometry3::identity(); model.links.len()];
            model.forward_kinematics(pose, &mut links).unwrap();
            let mut out = vec![0.0; 3 * set.len()];
            set.heading_frame_positions(&links, &pose.root, &model.up, &mut out).unwrap();
            out
        };
        let base = features(&pose);
        // The same pose moved along the floor and turned 1.2 rad about up.
        let up = model.up;
        let floor_shift = Vector3::new(1.5, -0.7, 0.9);
        let floor_shift = floor_shift - up.into_inner() * floor_shift.dot(&up);
        let planar = Isometry3::from_parts(Translation3::from(floor_shift), UnitQuaternion::from_axis_angle(&up, 1.2));
        let mut moved = pose.clone();
        moved.root = planar * pose.root;
        let after = features(&moved);
        for (a, b) in base.iter().zip(&after) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        // Heights are the markers' world heights; raising the body raises them all.
        let mut raised = pose.clone();
        raised.root =
            Isometry3::from_parts(Translation3::from(up.into_inner() * 0.25), UnitQuaternion::identity()) * pose.root;
        let lifted = features(&raised);
        let height = |v: &[f64]| Vector3::new(v[0], v[1], v[2]).dot(&up);
        for (a, b) in base.chunks(3).zip(lifted.chunks(3)) {
            assert!((height(b) - height(a) - 0.25).abs() < 1e-12);
        }
        assert_eq!(set.feature_names().len(), base.len());
        let mut short = vec![0.0; 5];
        let mut links = vec![Isometry3::identity(); model.links.len()];
        model.forward_kinematics(&pose, &mut links).unwrap();
        assert!(set.heading_frame_positions(&links, &pose.root, &model.up, &mut short).is_err());
    }
}
