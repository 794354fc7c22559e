//! Streams built from all 15 real clips: ground truth, continuity at junctions, determinism.

use mneme_eval::{LabeledClip, StreamConfig, build_stream, shuffled_order};
use mneme_kinematics::{Clip, FeatureSpec, LoadOptions, Model};
use std::path::PathBuf;

use mneme_kinematics::FIXTURE_CLIP_NAMES as CLIPS;

fn setup() -> (Model, Vec<LabeledClip>) {
    let fx = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures");
    let model = Model::from_urdf_file(fx.join("humanoid.urdf"), LoadOptions::deepmimic_humanoid()).unwrap();
    let clips = CLIPS
        .iter()
        .map(|n| LabeledClip {
            label: n.to_string(),
            clip: Clip::load_deepmimic(&model, fx.join(format!("motions/humanoid3d_{n}.txt"))).unwrap(),
        })
        .collect();
    (model, clips)
}

#[test]
fn ground_truth_is_exact_and_consistent() {
    let (model, clips) = setup();
    let spec = FeatureSpec::heading_invariant(&model);
    let order = shuffled_order(clips.len(), 2, 4);
    assert_eq!(order.len(), 30);
    assert!(order.windows(2).all(|w| w[0] != w[1]));
    let config = StreamConfig { warp: 0.2, min_cycles: 1, max_cycles: 3, seed: 4, ..Default::default() };
    let s = build_stream(&model, &clips, &order, &spec, &config).unwrap();
    assert_eq!(s.boundaries.len(), order.len() - 1);
    assert_eq!(s.segments.len(), order.len());
    assert_eq!(s.features.len(), s.len());
    assert!(s.features.iter().all(|r| r.len() == spec.dim() && r.iter().all(|v| v.is_finite())));
    for (k, seg) in s.segments.iter().enumerate() {
        assert_eq!(s.label_names[seg.label], CLIPS[order[k]]);
        assert!(s.labels[seg.start..seg.end].iter().all(|&l| l == seg.label));
        assert!((0.8..=1.2).contains(&seg.speed));
        if k > 0 {
            assert_eq!(seg.start, s.boundaries[k - 1]);
            assert_eq!(s.segments[k - 1].end, seg.start);
        }
        // Each instance lasts its played duration, give or take the blends.
        let clip = &clips[order[k]].clip;
        let expected = seg.cycles as f64 * clip.duration() / seg.speed * s.rate;
        let got = (seg.end - seg.start) as f64;
        assert!((got - expected).abs() <= 0.4 * s.rate + 2.0, "segment {k}: {got} frames vs {expected}");
    }
    // Labels change exactly at the boundaries.
    let changes: Vec<usize> = (1..s.len()).filter(|&i| s.labels[i] != s.labels[i - 1]).collect();
    assert_eq!(changes, s.boundaries);
}

/// Largest per-frame change of each channel inside the clips themselves, at `rate` and `speed`.
fn intrinsic_steps(model: &Model, clips: &[LabeledClip], spec: &FeatureSpec, rate: f64, speed: f64) -> Vec<f64> {
    let mut worst = vec![0.0f64; spec.dim()];
    for c in clips {
        let r = c.clip.resample(model, rate / speed).unwrap();
        let times: Vec<f64> = (0..r.poses.len()).map(|i| i as f64 / rate).collect();
        let f = mneme_kinematics::FeatureExtractor::extract_all(model, spec, &times, &r.poses).unwrap();
        for w in f.windows(2) {
            for (k, slot) in worst.iter_mut().enumerate() {
                *slot = slot.max((w[1][k] - w[0][k]).abs());
            }
        }
    }
    worst
}

#[test]
#[allow(clippy::needless_range_loop)] // channels index three parallel arrays
fn junctions_do_not_jump() {
    let (model, clips) = setup();
    let spec = FeatureSpec::heading_invariant(&model);
    let limit = intrinsic_steps(&model, &clips, &spec, 60.0, 1.2);
    for seed in [9, 10, 11] {
        let order = shuffled_order(clips.len(), 1, seed);
        let config = StreamConfig { warp: 0.2, seed, ..Default::default() };
        let s = build_stream(&model, &clips, &order, &spec, &config).unwrap();
        for i in 1..s.len() {
            // Pose channels (height, tilt, joints). Velocity channels are derivatives and are checked
            // by the next assertion instead.
            for c in (0..4).chain(8..spec.dim()) {
                let d = (s.features[i][c] - s.features[i - 1][c]).abs();
                assert!(
                    d <= limit[c] + 0.1,
                    "seed {seed} frame {i} {}: step {d} > clip maximum {}",
                    spec.names[c],
                    limit[c]
                );
            }
            for c in 4..8 {
                let d = (s.features[i][c] - s.features[i - 1][c]).abs();
                assert!(d <= 2.0 * limit[c] + 0.5, "seed {seed} frame {i} {}: step {d} vs {}", spec.names[c], limit[c]);
            }
        }
    }
    // Without a blend the same streams do jump: the check above can fail.
    let order = shuffled_order(clips.len(), 1, 9);
    let hard = build_stream(
        &model,
        &clips,
        &order,
        &spec,
        &StreamConfig { blend: 0.0, warp: 0.2, seed: 9, ..Default::default() },
    )
    .unwrap();
    assert!(hard.features.iter().flatten().all(|v| v.is_finite()));
    let jumps = (1..hard.len())
        .filter(|&i| (8..spec.dim()).any(|c| (hard.features[i][c] - hard.features[i - 1][c]).abs() > limit[c] + 0.1))
        .count();
    assert!(jumps > 0, "hard cuts should jump somewhere");
}

#[test]
fn streams_are_reproducible_from_the_seed() {
    let (model, clips) = setup();
    let spec = FeatureSpec::heading_invariant(&model);
    let order = shuffled_order(clips.len(), 1, 1);
    let config = StreamConfig { warp: 0.2, noise: 0.01, max_cycles: 2, seed: 1, ..Default::default() };
    let a = build_stream(&model, &clips, &order, &spec, &config).unwrap();
    let b = build_stream(&model, &clips, &order, &spec, &config).unwrap();
    assert_eq!(a.features, b.features);
    assert_eq!(a.boundaries, b.boundaries);
    let c = build_stream(&model, &clips, &order, &spec, &StreamConfig { seed: 2, ..config }).unwrap();
    assert_ne!(a.features, c.features);
}

#[test]
fn bad_configurations_are_errors() {
    let (model, clips) = setup();
    let spec = FeatureSpec::heading_invariant(&model);
    let bad = [
        StreamConfig { rate: 0.0, ..Default::default() },
        StreamConfig { warp: 1.5, ..Default::default() },
        StreamConfig { min_cycles: 3, max_cycles: 2, ..Default::default() },
        StreamConfig { noise: f64::NAN, ..Default::default() },
    ];
    for config in bad {
        assert!(build_stream(&model, &clips, &[0, 1], &spec, &config).is_err(), "{config:?}");
    }
    assert!(build_stream(&model, &clips, &[], &spec, &StreamConfig::default()).is_err());
    assert!(build_stream(&model, &clips, &[99], &spec, &StreamConfig::default()).is_err());
}
