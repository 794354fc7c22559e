//! Early recognition and prediction on real trajectories: the predictor's contract on a learned
//! memory, and the seed-003 protocol on a small set of fixture motions (the full comparison is
//! examples/predict_eval.rs, results in docs/evaluation.md).

use mneme::eval::{StreamConfig, build_stream, shuffled_order};
use mneme::kinematics::{FeatureSpec, bundled_humanoid};
use mneme::learner::early_eval::{EarlyMethod, LabeledTrajectory, early_protocol};
use mneme::learner::{
    DEFAULT_ANCHOR_FADE, Learner, LearnerConfig, LibraryConfig, LibraryPrior, PredictionPrior, Predictor,
};

fn trajectories(types: &[&str], reps: usize, seed: u64) -> (Vec<LabeledTrajectory>, usize) {
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, types).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let order = shuffled_order(types.len(), reps, seed);
    let t = order
        .iter()
        .enumerate()
        .map(|(i, &k)| {
            let config = StreamConfig {
                rate: 30.0,
                warp: 0.15,
                noise: 0.01,
                min_cycles: 1,
                max_cycles: 1,
                seed: seed * 100 + i as u64,
                ..Default::default()
            };
            let s = build_stream(&model, &clips, &[k], &spec, &config).unwrap();
            LabeledTrajectory { label: k, frames: s.features.into_iter().flatten().collect() }
        })
        .collect();
    (t, spec.dim())
}

#[test]
fn predictor_contract_on_a_learned_memory() {
    let model = bundled_humanoid().unwrap();
    let names = ["walk", "punch", "kick", "jump"];
    let clips = mneme::fixture_clips(&model, &names).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let config = StreamConfig { rate: 30.0, warp: 0.1, max_cycles: 2, seed: 5, ..Default::default() };
    let s = build_stream(&model, &clips, &shuffled_order(clips.len(), 4, 5), &spec, &config).unwrap();
    let dim = spec.dim();
    let mut learner = Learner::new(dim, spec.names.clone(), LearnerConfig::at_rate(30.0)).unwrap();
    let mut out = Vec::new();
    for _ in 0..2 {
        for f in &s.features {
            learner.push(f, &mut out).unwrap();
        }
        learner.flush(&mut out).unwrap();
    }
    let memory = learner.into_memory();
    let primitives = memory.tree.primitives();
    assert!(primitives.len() >= 2);
    let prefix: Vec<f64> = s.features[40..60].iter().flatten().copied().collect();
    let p = memory.predict(&prefix, None, PredictionPrior::Graph, Some(1.0)).unwrap();
    assert_eq!(p.observed_frames, 20);
    assert_eq!(p.ranking.len(), primitives.len());
    assert!((p.ranking.iter().map(|r| r.probability).sum::<f64>() - 1.0).abs() < 1e-9);
    assert!(p.ranking.windows(2).all(|w| w[0].score >= w[1].score));
    assert_eq!(p.predicted.len(), 30 * dim, "1 s at 30 Hz");
    assert!(p.predicted.iter().all(|v| v.is_finite()));
    // The continuation starts at the last observed frame.
    for c in 0..dim {
        assert!((p.predicted[c] - prefix[prefix.len() - dim + c]).abs() < 1e-9);
    }
    assert_eq!(p.confidence, p.ranking[0].probability);
    // Without a horizon: the best primitive's expected remainder.
    let rest = memory.predict(&prefix, None, PredictionPrior::Uniform, None).unwrap();
    assert!(rest.remaining.unwrap() > 0.0 && !rest.predicted.is_empty());
    // A graph prior from a previous primitive changes the scores by its log prior only.
    let prev = primitives[0];
    let g = memory.predict(&prefix, Some(prev), PredictionPrior::Graph, Some(1.0)).unwrap();
    let u = memory.predict(&prefix, Some(prev), PredictionPrior::Uniform, Some(1.0)).unwrap();
    for r in &g.ranking {
        let q = u.ranking.iter().find(|x| x.primitive == r.primitive).unwrap();
        let n = primitives.len() as f64;
        let expected =
            ((memory.graph.count(prev, r.primitive) as f64 + 1.0) / (memory.graph.out_count(prev) as f64 + n)).ln()
                + n.ln();
        assert!((r.score - q.score - expected).abs() < 1e-9);
    }
    // The anchor offset fades: against a constant shift (infinite fade) and none after the first
    // frame (fade 0), every continuation differs by the same offset, weighted exp(-t / 0.25 s).
    let anchored = |fade: f64| {
        let mut p = Predictor::new(&memory, None, PredictionPrior::Graph).unwrap().with_anchor_fade(fade).unwrap();
        for row in prefix.chunks_exact(dim) {
            p.push(row).unwrap();
        }
        p.predict(Some(1.0)).unwrap().predicted
    };
    let (constant, dropped, faded) = (anchored(f64::INFINITY), anchored(0.0), anchored(DEFAULT_ANCHOR_FADE));
    assert_eq!(faded, p.predicted, "the default fade");
    let offset: Vec<f64> = (0..dim).map(|c| constant[dim + c] - dropped[dim + c]).collect();
    assert!(offset.iter().any(|v| v.abs() > 1e-6), "the model does not pass through the last frame");
    for f in 1..30 {
        let w = (-(f as f64) / 30.0 / DEFAULT_ANCHOR_FADE).exp();
        for c in 0..dim {
            assert!((constant[f * dim + c] - dropped[f * dim + c] - offset[c]).abs() < 1e-9);
            assert!((faded[f * dim + c] - dropped[f * dim + c] - w * offset[c]).abs() < 1e-9);
        }
    }
    for c in 0..dim {
        assert!((dropped[c] - prefix[prefix.len() - dim + c]).abs() < 1e-9, "every variant starts at the last frame");
    }
    for bad in [-0.1, f64::NAN] {
        assert!(Predictor::new(&memory, None, PredictionPrior::Graph).unwrap().with_anchor_fade(bad).is_err());
    }
    // Bad frames are errors and change nothing.
    let mut predictor = Predictor::new(&memory, None, PredictionPrior::Graph).unwrap();
    predictor.push(&s.features[0]).unwrap();
    assert!(predictor.push(&vec![f64::NAN; dim]).is_err());
    assert!(predictor.push(&s.features[0][..dim - 1]).is_err());
    assert_eq!(predictor.observed_frames(), 1);
}

#[test]
fn early_protocol_on_fixture_motions() {
    let (trajectories, dim) = trajectories(&["walk", "punch", "kick", "jump"], 4, 2);
    let gmm = LibraryConfig { prior: LibraryPrior::Ratio, rate: 30.0, seed: 2, ..LibraryConfig::default() };
    let methods = vec![
        EarlyMethod::Tree { config: Box::new(LearnerConfig::at_rate(30.0)), novelty: 25.0 },
        EarlyMethod::Gmm(gmm),
        EarlyMethod::ConstantVelocity,
    ];
    let scores = early_protocol(&trajectories, dim, 30.0, 10.0, &[0.3, 0.6], &methods).unwrap();
    let (tree, library, cv) = (&scores[0], &scores[1], &scores[2]);
    eprintln!("{scores:#?}");
    // The first trajectory of each type cannot be recognised: recall is at most 12/16.
    for f in &tree.fractions {
        assert!(f.recall <= 0.75 + 1e-9 && f.recall >= 0.5, "{f:?}");
        assert!(f.precision >= 0.85, "{f:?}");
    }
    assert!(library.classes >= 4, "the GMM library founds a class per motion type");
    for ((t, c), g) in tree.fractions.iter().zip(&cv.fractions).zip(&library.fractions) {
        assert!(t.dtw < c.dtw, "tree {t:?} vs constant velocity {c:?}");
        // The aligned continuation (measured 2.14 / 1.71 against the library's 2.89 / 2.64).
        assert!(t.dtw < g.dtw, "tree {t:?} vs GMM library {g:?}");
    }
}

#[test]
fn the_learner_reports_predictions_while_a_segment_is_open() {
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &["walk", "punch", "kick", "jump"]).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let config = StreamConfig { rate: 30.0, warp: 0.1, max_cycles: 2, seed: 5, ..Default::default() };
    let s = build_stream(&model, &clips, &shuffled_order(clips.len(), 4, 5), &spec, &config).unwrap();
    let mut learner =
        Learner::new(spec.dim(), spec.names.clone(), LearnerConfig { early_every: 6, ..LearnerConfig::at_rate(30.0) })
            .unwrap();
    let mut events = Vec::new();
    for _ in 0..2 {
        for f in &s.features {
            learner.push(f, &mut events).unwrap();
        }
        learner.flush(&mut events).unwrap();
    }
    let early: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            mneme::learner::LearnerEvent::EarlyRecognition { frames, ranking, remaining, next, predicted, novelty } => {
                // The continuation starts where the motion is and covers the expected remainder.
                assert!(!predicted.is_empty() && predicted.iter().all(|f| f.len() == spec.dim()));
                assert!(predicted.iter().flatten().all(|v| v.is_finite()) && novelty.is_finite());
                if let Some(r) = remaining {
                    assert!((predicted.len() as f64 - r * 30.0).abs() <= 1.0, "{} frames, {r} s", predicted.len());
                }
                Some((*frames, ranking.clone(), *remaining, *next))
            }
            _ => None,
        })
        .collect();
    assert!(early.len() > 20, "{} early reports", early.len());
    let primitives = learner.memory().tree.primitives();
    for (frames, ranking, remaining, _) in &early {
        assert!(frames % 6 == 0 && *frames > 0);
        assert!(!ranking.is_empty() && ranking.len() <= 3);
        assert!(ranking.windows(2).all(|w| w[0].1 >= w[1].1));
        assert!(remaining.is_none_or(|r| r >= 0.0));
    }
    assert!(early.iter().any(|e| e.3.is_some()), "some reports name a next primitive");
    assert!(early.iter().any(|e| primitives.contains(&e.1[0].0)));
}
