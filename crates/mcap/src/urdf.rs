//! A URDF of a loaded [`Model`] for viewers: lengths in the model's (scaled) units, collision shapes
//! as visuals, capsules as a cylinder and two spheres, and non-standard `spherical` joints written as
//! `floating` (the link poses come from the `/tf` channel anyway, so a viewer only needs the
//! geometry and the frame names).

use std::fmt::Write;

use mneme_kinematics::nalgebra::Isometry3;
use mneme_kinematics::{JointKind, Model, Shape};

fn origin(iso: &Isometry3<f64>) -> String {
    let t = iso.translation.vector;
    let (r, p, y) = iso.rotation.euler_angles();
    format!(r#"<origin xyz="{} {} {}" rpy="{r} {p} {y}"/>"#, t.x, t.y, t.z)
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// The URDF text of `model` as a viewer should draw it (see the module docs).
pub fn viewer_urdf(model: &Model) -> String {
    let mut s = String::new();
    let _ = writeln!(s, r#"<?xml version="1.0"?>"#);
    let _ = writeln!(s, r#"<robot name="{}">"#, escape(&model.name));
    let _ = writeln!(s, r#"  <material name="mneme_skin"><color rgba="0.85 0.62 0.45 1"/></material>"#);
    for link in &model.links {
        let _ = writeln!(s, r#"  <link name="{}">"#, escape(&link.name));
        for c in &link.collisions {
            let mut visual = |iso: &Isometry3<f64>, geometry: String| {
                let _ = writeln!(
                    s,
                    r#"    <visual>{}<geometry>{geometry}</geometry><material name="mneme_skin"/></visual>"#,
                    origin(iso)
                );
            };
            match &c.shape {
                Shape::Sphere { radius } => visual(&c.origin, format!(r#"<sphere radius="{radius}"/>"#)),
                Shape::Box { half_extents: e } => {
                    visual(&c.origin, format!(r#"<box size="{} {} {}"/>"#, 2.0 * e.x, 2.0 * e.y, 2.0 * e.z))
                }
                Shape::Cylinder { radius, length } => {
                    visual(&c.origin, format!(r#"<cylinder radius="{radius}" length="{length}"/>"#))
                }
                Shape::Capsule { radius, length } => {
                    visual(&c.origin, format!(r#"<cylinder radius="{radius}" length="{length}"/>"#));
                    for sign in [-1.0, 1.0] {
                        let cap = c.origin * Isometry3::translation(0.0, 0.0, sign * 0.5 * length);
                        visual(&cap, format!(r#"<sphere radius="{radius}"/>"#));
                    }
                }
                Shape::Mesh { .. } => {}
            }
        }
        let _ = writeln!(s, "  </link>");
    }
    for joint in &model.joints {
        let kind = match joint.kind {
            JointKind::Fixed => "fixed",
            JointKind::Revolute { .. } => "revolute",
            JointKind::Continuous { .. } => "continuous",
            JointKind::Prismatic { .. } => "prismatic",
            JointKind::Spherical | JointKind::Floating => "floating",
        };
        let _ = write!(
            s,
            r#"  <joint name="{}" type="{kind}"><parent link="{}"/><child link="{}"/>{}"#,
            escape(&joint.name),
            escape(&model.links[joint.parent_link].name),
            escape(&model.links[joint.child_link].name),
            origin(&joint.origin)
        );
        match joint.kind {
            JointKind::Revolute { axis, lower, upper } | JointKind::Prismatic { axis, lower, upper } => {
                let _ = write!(
                    s,
                    r#"<axis xyz="{} {} {}"/><limit lower="{lower}" upper="{upper}" effort="0" velocity="0"/>"#,
                    axis.x, axis.y, axis.z
                );
            }
            JointKind::Continuous { axis } => {
                let _ = write!(s, r#"<axis xyz="{} {} {}"/>"#, axis.x, axis.y, axis.z);
            }
            _ => {}
        }
        let _ = writeln!(s, "</joint>");
    }
    s.push_str("</robot>\n");
    s
}
