//! Virtual mocap markers fixed to links.
//!
//! A [`MarkerSet`] lists points in link frames. [`MarkerSet::from_collision_geometry`] places a
//! default set on the surface of each link's collision shapes, the way a mocap technician puts
//! markers on the skin: 3 on a sphere, 3 on a capsule (two ends and the middle, at different
//! sides so twist about the long axis is observable), 4 on a box (corners of its top face and one
//! below). For the bundled humanoid this gives 47 markers on 15 links.

use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{KinematicsError, Result};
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
}
