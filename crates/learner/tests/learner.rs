//! The pipeline on a real stream: events, epochs, exact memory round trip, resuming from memory,
//! bad frames, TOML configuration, and generation from the learned graph.

use mneme_eval::{LabeledClip, StreamConfig, build_stream, shuffled_order};
use mneme_kinematics::{Clip, FeatureSpec, bundled_humanoid};
use mneme_learner::{Learner, LearnerConfig, LearnerError, LearnerEvent, Memory, WalkMode};

fn stream() -> (Vec<Vec<f64>>, Vec<String>) {
    stream_at(30.0)
}

fn stream_at(rate: f64) -> (Vec<Vec<f64>>, Vec<String>) {
    let model = bundled_humanoid().unwrap();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/motions");
    let clips: Vec<LabeledClip> = ["walk", "punch", "jump", "kick", "cartwheel"]
        .iter()
        .map(|n| LabeledClip {
            label: n.to_string(),
            clip: Clip::load_deepmimic(&model, dir.join(format!("humanoid3d_{n}.txt"))).unwrap(),
        })
        .collect();
    let spec = FeatureSpec::heading_invariant(&model);
    let config = StreamConfig { rate, warp: 0.1, noise: 0.01, max_cycles: 2, seed: 3, ..Default::default() };
    let s = build_stream(&model, &clips, &shuffled_order(clips.len(), 3, 3), &spec, &config).unwrap();
    (s.features, s.channels)
}

fn run_epoch(learner: &mut Learner, frames: &[Vec<f64>]) -> Vec<LearnerEvent> {
    let mut events = Vec::new();
    for f in frames {
        learner.push(f, &mut events).unwrap();
    }
    learner.flush(&mut events).unwrap();
    events
}

#[test]
fn learns_primitives_and_transitions_and_resumes_exactly() {
    let (frames, channels) = stream();
    let dim = frames[0].len();
    let mut learner = Learner::new(dim, channels.clone(), LearnerConfig::at_rate(30.0)).unwrap();
    let events = run_epoch(&mut learner, &frames);
    let closed = events.iter().filter(|e| matches!(e, LearnerEvent::SegmentClosed { .. })).count();
    let created = events.iter().filter(|e| matches!(e, LearnerEvent::PrimitiveCreated { .. })).count();
    let transitions = events.iter().filter(|e| matches!(e, LearnerEvent::TransitionObserved { .. })).count();
    assert!(closed >= 10 && created >= 2 && transitions >= 3, "{closed} segments, {created} created, {transitions}");
    let memory = learner.memory().clone();
    assert!(memory.tree.primitives().len() >= 2);
    assert_eq!(memory.epochs, 1);
    let labels = memory.frame_labels(0, frames.len());
    assert_eq!(labels.len(), frames.len());
    assert!(labels.iter().filter(|&&l| l >= 0).count() * 2 > frames.len(), "most frames labelled");
    // Exact round trip.
    let json = serde_json::to_string(&memory).unwrap();
    let back: Memory = serde_json::from_str(&json).unwrap();
    assert_eq!(serde_json::to_string(&back).unwrap(), json);
    // A learner resumed from the stored memory continues exactly as the original.
    let mut resumed = Learner::from_memory(back).unwrap();
    let a = run_epoch(&mut learner, &frames);
    let b = run_epoch(&mut resumed, &frames);
    assert_eq!(a, b);
    let (ma, mb) = (serde_json::to_string(learner.memory()).unwrap(), serde_json::to_string(resumed.memory()).unwrap());
    assert!(ma == mb, "memories differ after resuming ({} vs {} bytes)", ma.len(), mb.len());
    // The graph agrees with the segment labels it was built from.
    let m = learner.memory();
    for e in m.graph.edges() {
        assert!(m.tree.is_primitive(e.from) && m.tree.is_primitive(e.to));
    }
    let start = m.graph.edges()[0].from;
    let t = m.generate(start, 4, WalkMode::MostProbable, 0.3).unwrap();
    assert!(t.len() > 30 && t.frames.iter().all(|v| v.is_finite()));
    // Continuity at the junctions: no frame-to-frame jump larger than the largest inside a piece.
    let step =
        |i: usize| (0..dim).map(|c| (t.frames[(i + 1) * dim + c] - t.frames[i * dim + c]).powi(2)).sum::<f64>().sqrt();
    let junctions: Vec<usize> = (1..t.len()).filter(|&i| t.primitive[i] != t.primitive[i - 1]).collect();
    let inside = (0..t.len() - 1).filter(|i| !junctions.contains(&(i + 1))).map(step).fold(0.0, f64::max);
    for &j in &junctions {
        assert!(step(j - 1) <= 1.5 * inside + 1e-9, "jump {} at junction {j}, largest inside {inside}", step(j - 1));
    }
}

#[test]
fn bad_frames_are_rejected_and_counted() {
    let (frames, channels) = stream();
    let dim = frames[0].len();
    let mut clean = Learner::new(dim, channels.clone(), LearnerConfig::at_rate(30.0)).unwrap();
    let want = run_epoch(&mut clean, &frames[..900]);
    let mut learner = Learner::new(dim, channels, LearnerConfig::at_rate(30.0)).unwrap();
    let mut events = Vec::new();
    for (i, f) in frames[..900].iter().enumerate() {
        if i % 100 == 50 {
            let mut bad = f.clone();
            bad[2] = f64::NAN;
            assert!(matches!(learner.push(&bad, &mut events), Err(LearnerError::Frame(_))));
            assert!(learner.push(&f[1..], &mut events).is_err());
        }
        learner.push(f, &mut events).unwrap();
    }
    learner.flush(&mut events).unwrap();
    assert_eq!(events, want);
    assert_eq!(learner.memory().counters.rejected_frames, 18);
}

#[test]
fn configuration_loads_from_toml_and_is_checked() {
    let c = LearnerConfig::from_toml("consolidate_every = 5\n[segmenter]\nwindow = 0.8\n[tree]\nmin_cluster = 4\n")
        .unwrap();
    assert_eq!((c.consolidate_every, c.segmenter.window, c.tree.min_cluster), (5, 0.8, 4));
    assert_eq!(c.segmenter.history, LearnerConfig::default().segmenter.history, "absent keys keep defaults");
    let typo = LearnerConfig::from_toml("[segmenter]\nwindw = 3\n").unwrap_err();
    assert!(typo.contains("windw"), "a misspelt key is named in the error: {typo}");
    assert!(LearnerConfig::from_toml("rate = \"fast\"").is_err());
    assert!(Learner::new(4, vec![], LearnerConfig { rate: -1.0, ..Default::default() }).is_err());
}

#[test]
fn pose_pipeline_rejects_bad_poses_and_time_going_backwards() {
    use mneme_learner::PosePipeline;
    let model = bundled_humanoid().unwrap();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/motions");
    let clip = Clip::load_deepmimic(&model, dir.join("humanoid3d_walk.txt")).unwrap();
    let spec = PosePipeline::spec(&model);
    let learner = Learner::new(spec.dim(), spec.names.clone(), LearnerConfig::at_rate(30.0)).unwrap();
    let mut p = PosePipeline::new(model.clone(), learner).unwrap();
    let mut out = Vec::new();
    let mut pose = mneme_kinematics::Pose::rest(&model);
    for i in 0..40 {
        clip.sample_looped(&model, i as f64 / 30.0, &mut pose);
        p.push(i as f64 / 30.0, &pose, &mut out).unwrap();
    }
    let before = p.learner().memory().counters;
    let features = p.last_features().to_vec();
    assert!(matches!(p.push(1.0, &pose, &mut out), Err(LearnerError::Input(_))), "time going backwards");
    assert!(matches!(p.push(39.0 / 30.0, &pose, &mut out), Err(LearnerError::Input(_))), "repeated time");
    assert!(matches!(p.push(f64::NAN, &pose, &mut out), Err(LearnerError::Input(_))));
    let mut bad = pose.clone();
    bad.values[0] = f64::INFINITY;
    assert!(matches!(p.push(2.0, &bad, &mut out), Err(LearnerError::Input(_))));
    bad.values.pop();
    assert!(matches!(p.push(2.0, &bad, &mut out), Err(LearnerError::Input(_))));
    assert_eq!(p.learner().memory().counters, before, "nothing changed");
    assert_eq!(p.last_features(), &features[..]);
    clip.sample_looped(&model, 40.0 / 30.0, &mut pose);
    p.push(40.0 / 30.0, &pose, &mut out).unwrap();
    assert_eq!(p.learner().memory().counters.frames, before.frames + 1);
    // A learner of the wrong width is refused.
    let narrow = Learner::new(3, Vec::new(), LearnerConfig::at_rate(30.0)).unwrap();
    assert!(PosePipeline::new(model, narrow).is_err());
}

/// Segment starts (s) of the first epoch of `frames` at `rate`, and the primitives learned.
fn cuts(frames: &[Vec<f64>], channels: &[String], rate: f64) -> (Vec<f64>, usize, LearnerConfig) {
    let mut learner = Learner::new(frames[0].len(), channels.to_vec(), LearnerConfig::at_rate(rate)).unwrap();
    let events = run_epoch(&mut learner, frames);
    let starts = events
        .iter()
        .filter_map(|e| match e {
            LearnerEvent::SegmentClosed { segment, decided_at } => {
                assert!(*decided_at < frames.len() && segment.end <= frames.len());
                Some(segment.start as f64 / rate)
            }
            _ => None,
        })
        .collect();
    let m = learner.memory();
    (starts, m.tree.primitives().len(), m.config.clone())
}

#[test]
fn a_faster_capture_rate_is_segmented_at_the_segment_rate_with_the_same_cuts() {
    // The same clips and order sampled at 60 and 960 Hz: the segmenter sees 60 and 120 Hz (block
    // means of 8 frames at 960 Hz), its boundaries map back to input frames, and the cuts agree.
    let (slow, channels) = stream_at(60.0);
    let (fast, _) = stream_at(960.0);
    assert!(fast.len() > 15 * slow.len());
    let (a, pa, ca) = cuts(&slow, &channels, 60.0);
    let (b, pb, cb) = cuts(&fast, &channels, 960.0);
    assert_eq!((ca.segment_decimation(), cb.segment_decimation()), (1, 8));
    assert_eq!((ca.segmenter.rate, cb.segmenter.rate), (60.0, 120.0));
    assert!(a.len() >= 10, "{a:?}");
    let near = |x: f64, ys: &[f64]| ys.iter().any(|y| (x - y).abs() <= 0.25);
    let matched = b.iter().filter(|&&x| near(x, &a)).count();
    assert!(matched * 10 >= b.len() * 9 && b.len() * 10 <= a.len() * 11, "60 Hz {a:?}\n960 Hz {b:?}");
    assert!(pa >= 2 && pb >= 2 && pa.abs_diff(pb) <= 1, "{pa} vs {pb} primitives");
}

#[test]
fn older_memory_versions_load_and_unknown_ones_fail() {
    let (frames, channels) = stream();
    let mut learner = Learner::new(frames[0].len(), channels, LearnerConfig::at_rate(30.0)).unwrap();
    run_epoch(&mut learner, &frames[..frames.len() / 2]);
    let mut json: serde_json::Value = serde_json::to_value(learner.memory()).unwrap();
    // Version 1 had no segment_rate and segmented at the input rate.
    json["version"] = 1.into();
    json["config"].as_object_mut().unwrap().remove("segment_rate");
    json["config"]["rate"] = 120.0.into();
    let old: Memory = serde_json::from_value(json.clone()).unwrap();
    let up = old.upgraded().unwrap();
    assert_eq!((up.version, up.config.segment_rate, up.config.segment_decimation()), (2, 120.0, 1));
    assert_eq!(up.config.segmenter.rate, 120.0);
    json["version"] = 9.into();
    let future: Memory = serde_json::from_value(json).unwrap();
    let e = Learner::from_memory(future).err().unwrap();
    assert_eq!(e.to_string(), "memory: unsupported version 9 (this build reads 1 to 2)");
}
