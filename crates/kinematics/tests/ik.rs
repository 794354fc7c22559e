//! On-line IK on markers computed from every real clip plus 5 mm Gaussian noise.

mod common;

use mneme_kinematics::{IkConfig, IkSolver, JointKind, MarkerSet, Pose};
use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

#[test]
fn ik_recovers_real_clips_from_noisy_markers() {
    let model = common::humanoid();
    let markers = MarkerSet::from_collision_geometry(&model).unwrap();
    assert!(markers.len() >= 2 * 15, "{} markers", markers.len());
    let noise = Normal::new(0.0, 0.005).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut links = vec![nalgebra::Isometry3::identity(); model.links.len()];
    let mut clean = vec![Point3::origin(); markers.len()];
    // Residuals are measured against the clean markers. The worst frames are those where the clip
    // hyperextends a knee past the URDF limit (up to 0.22 rad in spinkick): IK holds the limit, so
    // the shank markers cannot follow; the last column counts such frames.
    eprintln!(
        "{:<16} {:>6} {:>8} {:>8} {:>9} {:>10} {:>7}",
        "clip", "frames", "rms mm", "max mm", "ball deg", "hinge deg", "beyond"
    );
    for name in mneme_kinematics::FIXTURE_CLIP_NAMES {
        let clip = common::clip(&model, name).resample(&model, 60.0).unwrap();
        let mut solver = IkSolver::new(&model, markers.clone(), IkConfig::default());
        let mut pose = Pose::rest(&model);
        let (mut sum_rms, mut max_rms, mut ball_err, mut hinge_err, mut nb, mut nh) = (0.0, 0.0f64, 0.0, 0.0, 0, 0);
        let mut beyond_limits = 0;
        for truth in &clip.poses {
            model.forward_kinematics(truth, &mut links).unwrap();
            markers.positions(&links, &mut clean).unwrap();
            let noisy: Vec<Point3<f64>> =
                clean.iter().map(|p| p + nalgebra::Vector3::from_fn(|_, _| noise.sample(&mut rng))).collect();
            let report = solver.solve(&model, &noisy, None, &mut pose).unwrap();
            // Residual against the clean markers: how far the solved body is from the true one.
            model.forward_kinematics(&pose, &mut links).unwrap();
            let mut solved = vec![Point3::origin(); markers.len()];
            markers.positions(&links, &mut solved).unwrap();
            let rms = (solved.iter().zip(&clean).map(|(a, b)| (a - b).norm_squared()).sum::<f64>()
                / markers.len() as f64)
                .sqrt();
            assert!(report.rms.is_finite());
            let beyond = model.joints.iter().enumerate().any(|(j, jt)| {
                jt.kind.limits().is_some_and(|(lo, hi)| !(lo..=hi).contains(&truth.joint_value(&model, j)))
            });
            beyond_limits += usize::from(beyond);
            sum_rms += rms;
            max_rms = max_rms.max(rms);
            for (j, joint) in model.joints.iter().enumerate() {
                match joint.kind {
                    JointKind::Spherical => {
                        ball_err += pose.joint_rotation(&model, j).angle_to(&truth.joint_rotation(&model, j));
                        nb += 1;
                    }
                    JointKind::Revolute { .. } => {
                        hinge_err += (pose.joint_value(&model, j) - truth.joint_value(&model, j)).abs();
                        nh += 1;
                    }
                    _ => {}
                }
            }
        }
        let mean_rms = sum_rms / clip.poses.len() as f64;
        eprintln!(
            "{name:<16} {:>6} {:>8.2} {:>8.2} {:>9.2} {:>10.2} {:>7}",
            clip.poses.len(),
            mean_rms * 1e3,
            max_rms * 1e3,
            (ball_err / nb as f64).to_degrees(),
            (hinge_err / nh as f64).to_degrees(),
            beyond_limits
        );
        assert!(mean_rms < 0.01, "{name}: marker RMS {mean_rms}");
        assert!(max_rms < 0.03, "{name}: a frame diverged (marker RMS {max_rms})");
    }
}

#[test]
fn ik_rejects_bad_targets_and_keeps_the_pose() {
    let model = common::humanoid();
    let markers = MarkerSet::from_collision_geometry(&model).unwrap();
    let mut solver = IkSolver::new(&model, markers.clone(), IkConfig::default());
    let mut pose = Pose::rest(&model);
    let before = pose.clone();
    let mut targets = vec![Point3::origin(); markers.len()];
    assert!(solver.solve(&model, &targets[1..], None, &mut pose).is_err());
    targets[3].x = f64::NAN;
    assert!(solver.solve(&model, &targets, None, &mut pose).is_err());
    assert_eq!(pose, before);
    // A NaN on an occluded marker is ignored.
    let mut valid = vec![true; markers.len()];
    valid[3] = false;
    let links = model.link_poses(&before).unwrap();
    let mut clean = vec![Point3::origin(); markers.len()];
    markers.positions(&links, &mut clean).unwrap();
    clean[3].x = f64::NAN;
    let r = solver.solve(&model, &clean, Some(&valid), &mut pose).unwrap();
    assert_eq!(r.valid_markers, markers.len() - 1);
    assert!(r.rms < 1e-6, "{}", r.rms);
}
