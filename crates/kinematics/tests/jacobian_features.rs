//! Jacobians against finite differences, feature maps, rotation-vector unwrapping (property tests).

mod common;

use mneme_kinematics::{
    FeatureDecoder, FeatureExtractor, FeatureSpec, JointKind, Model, Pose, unwrap_rotation_vector, yaw_about,
};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_pose(model: &Model, rng: &mut ChaCha8Rng) -> Pose {
    let mut pose = Pose::rest(model);
    let rv = |rng: &mut ChaCha8Rng| {
        Vector3::new(rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0))
    };
    pose.root = Isometry3::from_parts(Translation3::from(rv(rng) * 0.5), UnitQuaternion::from_scaled_axis(rv(rng)));
    for (i, j) in model.joints.iter().enumerate() {
        match j.kind {
            JointKind::Spherical => pose.set_joint_rotation(model, i, UnitQuaternion::from_scaled_axis(rv(rng))),
            JointKind::Revolute { lower, upper, .. } => {
                let m = 0.1 * (upper - lower);
                pose.values[j.value_offset] = rng.random_range(lower + m..upper - m);
            }
            _ => {}
        }
    }
    pose
}

#[test]
fn point_jacobian_matches_finite_differences() {
    let model = common::humanoid();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let n = model.num_velocities();
    let h = 1e-6;
    for _ in 0..20 {
        let pose = random_pose(&model, &mut rng);
        let links = model.link_poses(&pose).unwrap();
        for link in [model.link_index("right_wrist").unwrap(), model.link_index("left_ankle").unwrap(), 0] {
            let point = Point3::new(0.03, -0.05, 0.02);
            let mut jac = vec![0.0; 3 * n];
            model.point_jacobian(&links, link, &point, &mut jac).unwrap();
            for d in 0..n {
                let mut dv = vec![0.0; n];
                dv[d] = h;
                let mut plus = pose.clone();
                model.integrate(&mut plus, &dv);
                dv[d] = -h;
                let mut minus = pose.clone();
                model.integrate(&mut minus, &dv);
                let pp = model.link_poses(&plus).unwrap()[link] * point;
                let pm = model.link_poses(&minus).unwrap()[link] * point;
                let fd = (pp - pm) / (2.0 * h);
                let col = Vector3::new(jac[3 * d], jac[3 * d + 1], jac[3 * d + 2]);
                assert!((fd - col).norm() < 1e-6, "dof {d} link {link}: fd {fd:?} vs {col:?}");
            }
        }
    }
}

#[test]
fn full_features_round_trip_exactly() {
    let model = common::humanoid();
    let spec = FeatureSpec::full(&model);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut ex = FeatureExtractor::new(&model, spec.clone());
    let mut de = FeatureDecoder::new(&model, spec.clone());
    let mut f = vec![0.0; spec.dim()];
    let mut back = Pose::rest(&model);
    for _ in 0..50 {
        let pose = random_pose(&model, &mut rng);
        ex.push(&model, &pose, 1.0 / 60.0, &mut f).unwrap();
        de.push(&model, &f, 1.0 / 60.0, &mut back).unwrap();
        let a = model.link_poses(&pose).unwrap();
        let b = model.link_poses(&back).unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x.translation.vector - y.translation.vector).norm() < 1e-9);
            assert!(x.rotation.angle_to(&y.rotation) < 1e-7);
        }
    }
}

#[test]
fn default_spec_has_expected_channels() {
    let model = common::humanoid();
    let spec = FeatureSpec::heading_invariant(&model);
    assert_eq!(spec.dim(), 8 + 8 * 3 + 4);
    assert_eq!(spec.names[0], "root_height");
    assert!(spec.names.contains(&"right_knee".to_string()));
    assert!(spec.names.contains(&"chest_rz".to_string()));
}

#[test]
fn heading_invariant_features_ignore_heading_and_decode_back() {
    let model = common::humanoid();
    let clip = common::clip(&model, "walk").resample(&model, 60.0).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let feats = FeatureExtractor::extract_all(&model, &spec, &clip.times, &clip.poses).unwrap();
    // Turning and moving the whole clip changes nothing.
    let turn =
        Isometry3::from_parts(Translation3::new(3.0, 0.0, -2.0), UnitQuaternion::from_axis_angle(&model.up, 1.1));
    let moved: Vec<Pose> = clip.poses.iter().map(|p| Pose { root: turn * p.root, values: p.values.clone() }).collect();
    let feats2 = FeatureExtractor::extract_all(&model, &spec, &clip.times, &moved).unwrap();
    for (a, b) in feats.iter().zip(&feats2) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-9, "{x} vs {y}");
        }
    }
    // Decode from the true start heading and position: joints exact, root path close.
    let r0 = clip.poses[0].root;
    let mut de = FeatureDecoder::new(&model, spec.clone()).with_start_root(&r0);
    let mut pose = Pose::rest(&model);
    let mut worst = 0.0f64;
    for (i, f) in feats.iter().enumerate() {
        let dt = if i == 0 { 0.0 } else { clip.times[i] - clip.times[i - 1] };
        de.push(&model, f, dt, &mut pose).unwrap();
        for (j, joint) in model.joints.iter().enumerate() {
            if joint.kind == JointKind::Spherical {
                assert!(pose.joint_rotation(&model, j).angle_to(&clip.poses[i].joint_rotation(&model, j)) < 1e-9);
            }
        }
        worst = worst.max((pose.root.translation.vector - clip.poses[i].root.translation.vector).norm());
        assert!(pose.root.rotation.angle_to(&clip.poses[i].root.rotation) < 0.05, "frame {i}");
    }
    eprintln!("walk decoded from heading-invariant features: worst root position drift {worst:.4} m");
    assert!(worst < 0.05, "drift {worst}");
}

#[test]
fn clip_features_are_continuous() {
    let model = common::humanoid();
    let spec = FeatureSpec::heading_invariant(&model);
    for name in mneme_kinematics::FIXTURE_CLIP_NAMES {
        let clip = common::clip(&model, name).resample(&model, 60.0).unwrap();
        let feats = FeatureExtractor::extract_all(&model, &spec, &clip.times, &clip.poses).unwrap();
        for w in feats.windows(2) {
            for (c, channel) in spec.names.iter().enumerate().skip(8) {
                let jump = (w[1][c] - w[0][c]).abs();
                assert!(jump < 1.0, "{name}: channel {channel} jumps by {jump}");
            }
        }
    }
}

proptest! {
    #[test]
    fn unwrapped_rotation_vector_is_the_same_rotation(
        axis in prop::array::uniform3(-1.0f64..1.0), angle in 0.0f64..std::f64::consts::PI,
        prev in prop::array::uniform3(-7.0f64..7.0),
    ) {
        let q = UnitQuaternion::from_scaled_axis(Vector3::from(axis).normalize() * angle);
        prop_assume!(Vector3::from(axis).norm() > 1e-3);
        let prev = Vector3::from(prev);
        let r = unwrap_rotation_vector(&q, &prev);
        prop_assert!(UnitQuaternion::from_scaled_axis(r).angle_to(&q) < 1e-9);
        // Never farther from the previous vector than the principal representation.
        prop_assert!((r - prev).norm() <= (q.scaled_axis() - prev).norm() + 1e-9);
    }

    #[test]
    fn yaw_of_a_pure_yaw_is_that_yaw(yaw in -3.1f64..3.1) {
        let up = nalgebra::Unit::new_normalize(Vector3::y());
        let q = UnitQuaternion::from_axis_angle(&up, yaw);
        prop_assert!((yaw_about(&q, &up) - yaw).abs() < 1e-9);
    }
}
