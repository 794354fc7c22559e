//! The segmenter on a real stream (fixture clips joined by the stream builder): default parameters,
//! with and without scaffolding by the same clip types, scored with the eval crate's metrics.

use mneme::eval::{Detection, StreamConfig, build_stream, count_boundaries, shuffled_order};
use mneme::kinematics::{FeatureSpec, bundled_humanoid};
use mneme::segment::{KlConfig, KlSegmenter, KnownState, SegmentState, segment_all};

#[test]
fn segments_a_real_stream_and_scaffolding_helps() {
    let model = bundled_humanoid().unwrap();
    let names = ["walk", "punch", "jump", "kick", "cartwheel", "getup_faceup"];
    let clips = mneme::fixture_clips(&model, &names).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let config = StreamConfig { rate: 30.0, warp: 0.1, max_cycles: 2, noise: 0.01, seed: 8, ..Default::default() };
    let stream = build_stream(&model, &clips, &shuffled_order(clips.len(), 3, 8), &spec, &config).unwrap();
    let dim = spec.dim();
    let known: Vec<KnownState> = (0..clips.len())
        .map(|k| {
            let c = StreamConfig { rate: 30.0, seed: 50 + k as u64, ..Default::default() };
            KnownState::new(k as u64, build_stream(&model, &clips, &[k], &spec, &c).unwrap().features)
        })
        .collect();
    let f1 = |scaffold: bool, config: KlConfig| {
        let mut seg = KlSegmenter::new(dim, config).unwrap();
        if scaffold {
            seg.set_known_states(known.clone()).unwrap();
        }
        let b = segment_all(&mut seg, &stream.features).unwrap();
        let det: Vec<Detection> = b.iter().map(|x| Detection { frame: x.frame, decided_at: x.decided_at }).collect();
        let s = count_boundaries(&stream.boundaries, &det, 30.0, 0.5, stream.len()).scores(0.5);
        let known_segments = b.iter().filter(|x| matches!(x.next, SegmentState::Known(_))).count();
        eprintln!(
            "scaffold {scaffold}, verify_block {}: {} true, {} found, P {:.2} R {:.2} F1 {:.2}, delay {:.2} s, {known_segments} into known states",
            seg.config().verify_block,
            stream.boundaries.len(),
            b.len(),
            s.precision,
            s.recall,
            s.f1,
            s.mean_delay.unwrap_or(0.0)
        );
        (s.f1, s.precision, s.recall, known_segments)
    };
    let defaults = KlConfig::at_rate(30.0);
    let (plain, plain_precision, plain_recall, _) = f1(false, defaults.clone());
    let (_, unverified_precision, unverified_recall, _) = f1(false, KlConfig { verify_block: 0.0, ..defaults.clone() });
    let (scaffolded, _, _, used) = f1(true, defaults);
    // The verification drops switches between phases of one motion (precision 0.70 -> 0.79 here) and
    // some between short clips that its 2.5-s blocks both span (kick then punch: recall 0.82 -> 0.65).
    assert!(unverified_recall >= 0.7, "recall without scaffolding or verification {unverified_recall}");
    assert!(plain_precision > unverified_precision, "verified {plain_precision} vs {unverified_precision}");
    assert!(plain_recall >= 0.6, "recall without scaffolding {plain_recall}");
    assert!(plain >= 0.6, "F1 without scaffolding {plain}");
    assert!(scaffolded >= 0.8, "F1 with scaffolding {scaffolded}");
    assert!(scaffolded > plain, "scaffolding must help: {scaffolded} vs {plain}");
    assert!(used > stream.boundaries.len() / 2, "most segments decoded in known states");
}
