//! End to end across crates: real clips -> stream -> CSV on disk -> read back -> decode to poses ->
//! markers -> on-line IK, checking what survives each step.

use mneme::eval::{StreamConfig, build_stream, read_csv, shuffled_order, write_csv};
use mneme::kinematics::nalgebra::{Isometry3, Point3};
use mneme::kinematics::{
    FeatureDecoder, FeatureSpec, IkConfig, IkSolver, JointKind, MarkerSet, Pose, bundled_humanoid,
};

#[test]
fn stream_survives_disk_decoding_and_ik() {
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &["walk", "punch", "jump", "kick"]).unwrap();
    let spec = FeatureSpec::full(&model);
    let config = StreamConfig { warp: 0.15, max_cycles: 2, seed: 21, ..Default::default() };
    let stream = build_stream(&model, &clips, &shuffled_order(clips.len(), 2, 21), &spec, &config).unwrap();

    let dir = std::env::temp_dir().join(format!("mneme-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("s.csv");
    write_csv(std::fs::File::create(&path).unwrap(), &stream.channels, &stream.times, &stream.features).unwrap();
    let table = read_csv(std::io::BufReader::new(std::fs::File::open(&path).unwrap())).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(table.channels, stream.channels);
    assert_eq!(table.rows, stream.features, "CSV round trip is exact");

    // Full features decode back to the stream's poses; IK on their markers recovers them.
    let mut decoder = FeatureDecoder::new(&model, spec.clone());
    let markers = MarkerSet::from_collision_geometry(&model).unwrap();
    let mut solver = IkSolver::new(&model, markers.clone(), IkConfig::default());
    let mut decoded = Pose::rest(&model);
    let mut solved = Pose::rest(&model);
    let mut links = vec![Isometry3::identity(); model.links.len()];
    let mut targets = vec![Point3::origin(); markers.len()];
    let mut worst_ball = 0.0f64;
    for (i, row) in table.rows.iter().enumerate() {
        decoder.push(&model, row, 1.0 / stream.rate, &mut decoded).unwrap();
        let truth = &stream.poses[i];
        assert!(decoded.root.translation.vector.metric_distance(&truth.root.translation.vector) < 1e-9);
        model.forward_kinematics(&decoded, &mut links).unwrap();
        markers.positions(&links, &mut targets).unwrap();
        let report = solver.solve(&model, &targets, None, &mut solved).unwrap();
        assert!(report.rms < 0.02, "frame {i}: rms {}", report.rms);
        for (j, joint) in model.joints.iter().enumerate() {
            if joint.kind == JointKind::Spherical {
                worst_ball =
                    worst_ball.max(solved.joint_rotation(&model, j).angle_to(&truth.joint_rotation(&model, j)));
            }
        }
    }
    eprintln!("worst ball-joint error after disk + decode + IK: {:.2} deg", worst_ball.to_degrees());
    assert!(worst_ball < 0.35, "worst ball-joint error {worst_ball} rad");
}
