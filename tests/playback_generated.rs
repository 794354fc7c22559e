//! End to end: learn primitives from a stream of real clips, generate a sequence of at least ten
//! primitives from the motion graph, decode it to poses and play it on the rapier humanoid.

use mneme::eval::{StreamConfig, build_stream, shuffled_order};
use mneme::kinematics::bundled_humanoid;
use mneme::learner::{Learner, LearnerConfig, PosePipeline, WalkMode};
use mneme::playback::{PlaybackConfig, Reference, RootMode, play};

#[test]
fn a_generated_sequence_of_ten_primitives_plays_on_the_humanoid() {
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &["walk", "punch", "jump", "kick", "run"]).unwrap();
    let spec = PosePipeline::spec(&model);
    let config = StreamConfig { rate: 30.0, seed: 8, ..Default::default() };
    let stream = build_stream(&model, &clips, &shuffled_order(clips.len(), 10, 8), &spec, &config).unwrap();
    let learner = Learner::new(spec.dim(), spec.names.clone(), LearnerConfig::at_rate(30.0)).unwrap();
    let mut pipeline = PosePipeline::new(model.clone(), learner).unwrap();
    let mut events = Vec::new();
    for _ in 0..2 {
        for (t, pose) in stream.times.iter().zip(&stream.poses) {
            pipeline.push(*t, pose, &mut events).unwrap();
        }
        pipeline.flush(&mut events).unwrap();
    }
    let memory = pipeline.into_learner().into_memory();
    eprintln!(
        "{} frames, {} primitives, {} edges",
        stream.poses.len(),
        memory.tree.primitives().len(),
        memory.graph.edges().len()
    );
    // A start whose sampled walk reaches ten primitives (walks stop at a primitive never left).
    let motion = memory
        .graph
        .primitives()
        .flat_map(|start| (0..5).map(move |seed| (start, seed)))
        .find_map(|(start, seed)| {
            let m = memory.generate_poses(&model, start, 10, WalkMode::Sampled(seed), 0.3).ok()?;
            (m.walk.len() == 10).then_some(m)
        })
        .expect("some walk of ten primitives");
    let distinct: std::collections::BTreeSet<u64> = motion.walk.iter().copied().collect();
    eprintln!(
        "walk {:?} ({} distinct), {} frames at {} Hz",
        motion.walk,
        distinct.len(),
        motion.poses.len(),
        motion.rate
    );
    assert!(distinct.len() >= 2, "a walk through more than one primitive");
    let reference = Reference::at_rate(&model, motion.rate, motion.poses.clone()).unwrap();
    for root in [RootMode::Kinematic, RootMode::Fixed] {
        let result = play(&model, &reference, &PlaybackConfig { root, ..Default::default() }).unwrap();
        eprintln!(
            "{root:?}: mean joint RMS {:.4} rad, root RMS {:.4} m, max speeds {:.1} m/s {:.1} rad/s",
            result.mean_rms, result.root_rms, result.max_linear_speed, result.max_angular_speed
        );
        assert!(result.mean_rms < 0.1, "{root:?}: mean joint RMS {}", result.mean_rms);
        assert!(result.max_linear_speed < 60.0 && result.max_angular_speed < 200.0, "no explosion");
        assert!(result.frames.iter().all(|f| f.pose.values.iter().all(|v| v.is_finite())));
    }
}
