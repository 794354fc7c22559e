//! Forward kinematics checked against pybullet on 300 random poses of the bundled humanoid.
//!
//! The reference (fixtures/reference/pybullet_fk.json) is produced by
//! scripts/pybullet_fk_reference.py; pybullet reports single-precision frames.

mod common;

use mneme_kinematics::{JointKind, Pose};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde_json::Value;

fn quat(v: &Value) -> UnitQuaternion<f64> {
    let a: Vec<f64> = v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    UnitQuaternion::new_normalize(Quaternion::new(a[0], a[1], a[2], a[3]))
}

fn vec3(v: &Value) -> Vector3<f64> {
    let a: Vec<f64> = v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    Vector3::new(a[0], a[1], a[2])
}

#[test]
fn fk_matches_pybullet() {
    let model = common::humanoid();
    let text = std::fs::read_to_string(common::fixtures().join("reference/pybullet_fk.json")).unwrap();
    let doc: Value = serde_json::from_str(&text).unwrap();
    let poses = doc["poses"].as_array().unwrap();
    assert!(poses.len() >= 200);
    let mut out = vec![Isometry3::identity(); model.links.len()];
    let (mut max_pos, mut max_rot) = (0.0f64, 0.0f64);
    for entry in poses {
        let mut pose = Pose::rest(&model);
        pose.root = Isometry3::from_parts(
            Translation3::from(vec3(&entry["root_position"])),
            quat(&entry["root_quaternion_wxyz"]),
        );
        for (name, values) in entry["joints"].as_object().unwrap() {
            let j = model.joint_index(name).unwrap();
            match model.joints[j].kind {
                JointKind::Spherical => pose.set_joint_rotation(&model, j, quat(values)),
                _ => pose.values[model.joints[j].value_offset] = values[0].as_f64().unwrap(),
            }
        }
        model.forward_kinematics(&pose, &mut out).unwrap();
        let links = entry["links"].as_object().unwrap();
        assert_eq!(links.len(), model.links.len());
        for (name, frame) in links {
            let l = model.link_index(name).unwrap();
            let dp = (out[l].translation.vector - vec3(&frame["position"])).norm();
            let dr = out[l].rotation.angle_to(&quat(&frame["quaternion_wxyz"]));
            max_pos = max_pos.max(dp);
            max_rot = max_rot.max(dr);
        }
    }
    eprintln!(
        "FK vs pybullet over {} poses: max position error {max_pos:.2e} m, max rotation error {max_rot:.2e} rad",
        poses.len()
    );
    assert!(max_pos < 1e-5, "position error {max_pos}");
    assert!(max_rot < 1e-5, "rotation error {max_rot}");
}
