//! The 15 DeepMimic fixture clips load, match the documented layout, and resample correctly.

mod common;

use mneme_kinematics::{Clip, DeepMimicLayout, KinematicsError, LoopMode, Pose};

#[test]
fn all_fixture_clips_load_with_documented_rates() {
    let model = common::humanoid();
    for name in mneme_kinematics::FIXTURE_CLIP_NAMES {
        let clip = common::clip(&model, name);
        let rate = clip.mean_rate();
        let expected = match name {
            "backflip" => 16.0,
            "spin" => 24.0,
            "kick" | "punch" | "run" | "walk" => 30.0,
            _ => 60.0,
        };
        assert!((rate - expected).abs() / expected < 0.05, "{name}: {rate} Hz");
        assert!(clip.duration() > 0.5, "{name}");
        for pose in &clip.poses {
            pose.validate(&model).unwrap();
            assert!((pose.root.rotation.norm() - 1.0).abs() < 1e-12);
        }
    }
    let walk = common::clip(&model, "walk");
    assert_eq!(walk.loop_mode, LoopMode::Wrap);
}

#[test]
fn frames_round_trip_through_the_layout() {
    let model = common::humanoid();
    let text = std::fs::read_to_string(common::fixtures().join("motions/humanoid3d_run.txt")).unwrap();
    let raw: serde_json::Value = serde_json::from_str(&text).unwrap();
    let first: Vec<f64> = raw["Frames"][0].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let layout = DeepMimicLayout::new(&model).unwrap();
    let mut pose = Pose::rest(&model);
    layout.frame_to_pose(&model, &first, &mut pose);
    let mut back = Vec::new();
    layout.pose_to_frame(&model, &pose, &mut back);
    // Root position and (already unit) knee angle survive exactly; quaternions up to normalisation.
    assert_eq!(&back[0..3], &first[1..4]);
    assert_eq!(back[19], first[20], "right knee");
}

#[test]
fn resampling_hits_original_frames_and_interpolates_between() {
    let model = common::humanoid();
    let clip = common::clip(&model, "kick");
    let mut pose = Pose::rest(&model);
    for (t, p) in clip.times.iter().zip(&clip.poses) {
        clip.sample(&model, *t, &mut pose);
        assert!((pose.root.translation.vector - p.root.translation.vector).norm() < 1e-12);
    }
    let r = clip.resample(&model, 120.0).unwrap();
    assert!((r.mean_rate() - 120.0).abs() < 1.0);
    assert!((r.duration() - clip.duration()).abs() < 1.0 / 120.0);
}

#[test]
fn looping_clip_continues_across_cycles() {
    let model = common::humanoid();
    let walk = common::clip(&model, "walk");
    let d = walk.duration();
    let mut a = Pose::rest(&model);
    let mut b = Pose::rest(&model);
    walk.sample_looped(&model, d - 1e-4, &mut a);
    walk.sample_looped(&model, d + 1e-4, &mut b);
    let jump = (a.root.translation.vector - b.root.translation.vector).norm();
    assert!(jump < 0.01, "root jumps {jump} m at the loop point");
    // A second cycle has moved on.
    walk.sample_looped(&model, 1.5 * d, &mut b);
    walk.sample(&model, 0.5 * d, &mut a);
    assert!((a.root.translation.vector - b.root.translation.vector).norm() > 0.5);
}

#[test]
fn malformed_clips_are_typed_errors_naming_the_frame() {
    let model = common::humanoid();
    let cases = [
        ("{}", "not DeepMimic JSON"),
        (r#"{"Loop":"wrap","Frames":[]}"#, "no frames"),
        (r#"{"Loop":"wrap","Frames":[[0.1,1,2]]}"#, "frame 0"),
        (r#"{"Loop":"spiral","Frames":[[0.1]]}"#, "spiral"),
    ];
    for (text, needle) in cases {
        let e = Clip::parse_deepmimic(&model, "bad", text).unwrap_err();
        assert!(matches!(e, KinematicsError::Clip { .. }));
        assert!(e.to_string().contains(needle), "{e}");
    }
    let text = std::fs::read_to_string(common::fixtures().join("motions/humanoid3d_walk.txt")).unwrap();
    assert!(Clip::parse_deepmimic(&model, "cut", &text[..text.len() / 2]).is_err());
}
