//! The on-line Kohlmorgen-Lemm decoder against the exhaustive off-line program, on synthetic switching
//! streams with known boundaries; bad input; scaffolding; bounded state.

use mneme_eval::{Detection, count_boundaries};
use mneme_segment::offline::{KnownModel, OfflineProblem, path_cost, solve};
use mneme_segment::{
    KlCalibration, KlConfig, KlSegmenter, KnownState, SegmentBoundary, SegmentError, SegmentState, Segmenter,
    Standardizer, WindowChangeConfig, WindowChangeDetector, segment_all,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// A mode: frequency, per-channel amplitudes, phases and offsets.
type Mode = (f64, Vec<f64>, Vec<f64>, Vec<f64>);

/// A switching stream: each mode is a set of sinusoids with its own frequency, amplitudes and phases
/// plus white noise; modes follow each other abruptly. Returns frames and the true change frames.
fn switching_stream(
    rate: f64,
    dim: usize,
    modes: usize,
    order: &[usize],
    seconds: (f64, f64),
    seed: u64,
) -> (Vec<Vec<f64>>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let params: Vec<Mode> = (0..modes)
        .map(|_| {
            // Cycles shorter than the 1-s default window: the method's stationarity assumption.
            let f = rng.random_range(1.2..3.0);
            let amp = (0..dim).map(|_| rng.random_range(0.2..1.5)).collect();
            let phase = (0..dim).map(|_| rng.random_range(0.0..std::f64::consts::TAU)).collect();
            let offset = (0..dim).map(|_| rng.random_range(-1.5..1.5)).collect();
            (f, amp, phase, offset)
        })
        .collect();
    let noise = Normal::new(0.0, 0.05).unwrap();
    let mut frames = Vec::new();
    let mut truth = Vec::new();
    for (i, &m) in order.iter().enumerate() {
        if i > 0 {
            truth.push(frames.len());
        }
        let len = (rng.random_range(seconds.0..seconds.1) * rate) as usize;
        let (f, amp, phase, offset) = &params[m];
        for k in 0..len {
            let t = k as f64 / rate;
            frames.push(
                (0..dim)
                    .map(|c| {
                        offset[c] + amp[c] * (std::f64::consts::TAU * f * t + phase[c]).sin() + noise.sample(&mut rng)
                    })
                    .collect(),
            );
        }
    }
    (frames, truth)
}

fn fixed_calibration(dim: usize, sigma: f64, switch_cost: f64) -> KlCalibration {
    KlCalibration { standardizer: Standardizer::identity(dim), sigma, switch_cost, verify_gamma: None }
}

fn problem<'a>(frames: &'a [Vec<f64>], seg: &KlSegmenter, known: &'a [KnownModel]) -> OfflineProblem<'a> {
    let cal = seg.calibration().unwrap();
    OfflineProblem {
        frames,
        geometry: seg.geometry(),
        sigma: cal.sigma,
        switch_cost: cal.switch_cost,
        known_switch_cost: cal.switch_cost * seg.config().known_switch_factor,
        known,
        retrospective: seg.config().retrospective,
    }
}

fn known_models(seg: &KlSegmenter) -> Vec<KnownModel> {
    seg.known_models().into_iter().map(|(id, points, weights)| KnownModel { id, points, weights }).collect()
}

/// One-to-one matches of `found` to `truth` within `tol` frames, by the eval crate's boundary
/// matching: (matched, true, found).
fn f1_within(truth: &[usize], found: &[usize], tol: usize) -> (usize, usize, usize) {
    let det: Vec<Detection> = found.iter().map(|&f| Detection { frame: f, decided_at: f }).collect();
    let len = truth.iter().chain(found).max().map_or(0, |m| m + 1);
    let c = count_boundaries(truth, &det, 1.0, tol as f64, len);
    (c.matched, c.truth, c.detected)
}

#[test]
fn forward_only_decoder_equals_the_exhaustive_program() {
    // Without the retrospective rule and with a history longer than the stream, the decoder is an
    // exact Viterbi: the boundaries flushed at the end are the optimal path's switches.
    for seed in 0..4 {
        let rate = 20.0;
        let (frames, _) = switching_stream(rate, 3, 3, &[0, 1, 2, 0, 1], (2.0, 3.5), seed);
        let config = KlConfig {
            rate,
            window: 0.5,
            delay: 0.1,
            history: 1000.0,
            commit: 1000.0,
            min_segment: Some(0.0),
            retrospective: false,
            ..KlConfig::default()
        };
        let mut seg = KlSegmenter::with_calibration(3, config, fixed_calibration(3, 0.6, 3.0)).unwrap();
        let online = segment_all(&mut seg, &frames).unwrap();
        let offline = solve(&problem(&frames, &seg, &[]));
        let got: Vec<(usize, SegmentState, SegmentState)> =
            online.iter().map(|b| (b.switch_frame, b.previous, b.next)).collect();
        let want: Vec<(usize, SegmentState, SegmentState)> =
            offline.switches.iter().map(|s| (s.entry, s.previous, s.next)).collect();
        assert!(!want.is_empty());
        assert_eq!(got, want, "seed {seed}");
    }
}

#[test]
fn forward_only_decoder_with_known_states_equals_the_exhaustive_program() {
    let rate = 20.0;
    let (frames, _) = switching_stream(rate, 3, 3, &[0, 1, 2, 1], (2.0, 3.0), 7);
    // Known states: clean renditions of modes 1 and 2 from another draw of the same generator.
    let (ref_frames, ref_truth) = switching_stream(rate, 3, 3, &[1, 2], (2.0, 2.5), 7);
    let known = vec![
        KnownState::new(11, ref_frames[..ref_truth[0]].to_vec()),
        KnownState::new(12, ref_frames[ref_truth[0]..].to_vec()),
    ];
    let config = KlConfig {
        rate,
        window: 0.5,
        delay: 0.1,
        history: 1000.0,
        commit: 1000.0,
        retrospective: false,
        // The exhaustive program has a fixed state set.
        seen_states: 0,
        ..KlConfig::default()
    };
    let mut seg = KlSegmenter::with_calibration(3, config, fixed_calibration(3, 0.6, 3.0)).unwrap();
    seg.set_known_states(known).unwrap();
    let online = segment_all(&mut seg, &frames).unwrap();
    let models = known_models(&seg);
    let offline = solve(&problem(&frames, &seg, &models));
    let got: Vec<_> = online.iter().map(|b| (b.switch_frame, b.previous, b.next)).collect();
    let want: Vec<_> = offline.switches.iter().map(|s| (s.entry, s.previous, s.next)).collect();
    assert!(want.iter().any(|w| matches!(w.2, SegmentState::Known(_))), "the optimum uses a known state");
    assert_eq!(got, want);
}

#[test]
fn retrospective_decoder_is_close_to_the_exhaustive_optimum() {
    // With Kohlmorgen-Lemm's rule the past optima are not revised when a state is added, so the
    // on-line path can cost more than the off-line optimum over the same (retrospective) state sets.
    // Bound: within 2% of the optimum, and every optimal switch matched within W / 2.
    for seed in 0..4 {
        let rate = 20.0;
        let (frames, _) = switching_stream(rate, 3, 3, &[0, 1, 2, 0, 2], (2.0, 3.5), 100 + seed);
        let config = KlConfig {
            rate,
            window: 0.5,
            delay: 0.1,
            history: 1000.0,
            commit: 1000.0,
            min_segment: Some(0.0),
            ..KlConfig::default()
        };
        let mut seg = KlSegmenter::with_calibration(3, config, fixed_calibration(3, 0.6, 3.0)).unwrap();
        let online = segment_all(&mut seg, &frames).unwrap();
        let p = problem(&frames, &seg, &[]);
        let optimum = solve(&p);
        let first = online.first().map_or(optimum.states[0], |b| b.previous);
        let switches: Vec<(usize, SegmentState)> = online.iter().map(|b| (b.switch_frame, b.next)).collect();
        let cost = path_cost(&p, first, &switches);
        assert!(cost >= optimum.cost - 1e-9, "seed {seed}: on-line {cost} below optimum {}", optimum.cost);
        assert!(cost <= optimum.cost * 1.02 + 1e-9, "seed {seed}: on-line {cost} vs optimum {}", optimum.cost);
        let found: Vec<usize> = online.iter().map(|b| b.switch_frame).collect();
        let want: Vec<usize> = optimum.switches.iter().map(|s| s.entry).collect();
        let near =
            |a: &[usize], b: &[usize]| a.iter().all(|x| b.iter().any(|y| x.abs_diff(*y) <= seg.geometry().window));
        assert!(near(&want, &found) && near(&found, &want), "seed {seed}: optimal {want:?}, on-line {found:?}");
    }
}

#[test]
fn on_line_commits_differ_from_the_final_path_by_at_most_a_few_revisions() {
    // With the default commit delay, boundaries are final within about a second. They are compared
    // with the boundaries the same decoder gives when nothing is committed before the end.
    let rate = 30.0;
    let order: Vec<usize> = (0..12).map(|i| (i * 7 + i / 3) % 4).collect();
    let order: Vec<usize> =
        order.iter().enumerate().filter(|(i, m)| *i == 0 || order[i - 1] != **m).map(|(_, m)| *m).collect();
    let (frames, _) = switching_stream(rate, 4, 4, &order, (2.0, 4.0), 5);
    let cal = {
        let mut probe = KlSegmenter::new(4, KlConfig::at_rate(rate)).unwrap();
        segment_all(&mut probe, &frames).unwrap();
        probe.calibration().unwrap().clone()
    };
    let mut live = KlSegmenter::with_calibration(4, KlConfig::at_rate(rate), cal.clone()).unwrap();
    let live_b = segment_all(&mut live, &frames).unwrap();
    let late_config = KlConfig { commit: 1e4, history: 1e4, ..KlConfig::at_rate(rate) };
    let mut late = KlSegmenter::with_calibration(4, late_config, cal).unwrap();
    let late_b = segment_all(&mut late, &frames).unwrap();
    let a: Vec<usize> = live_b.iter().map(|b| b.switch_frame).collect();
    let b: Vec<usize> = late_b.iter().map(|b| b.switch_frame).collect();
    let (hit, n, m) = f1_within(&b, &a, live.geometry().window / 2);
    assert!(hit + 1 >= n && m <= n + 1, "final path {b:?}, committed on-line {a:?}");
}

#[test]
fn finds_the_boundaries_of_a_synthetic_switching_stream() {
    for (seed, rate) in [(1u64, 30.0), (2, 60.0), (3, 30.0), (4, 60.0)] {
        let order = [0, 1, 2, 3, 0, 2, 1, 3, 0];
        let (frames, truth) = switching_stream(rate, 6, 4, &order, (3.0, 5.0), seed);
        let mut seg = KlSegmenter::new(6, KlConfig::at_rate(rate)).unwrap();
        let b = segment_all(&mut seg, &frames).unwrap();
        let found: Vec<usize> = b.iter().map(|x| x.frame).collect();
        // Abrupt switches come out early by up to about half a window: the embedded points that
        // straddle the change are far from both modes and start the switch (see docs/evaluation.md).
        let (hit, n, m) = f1_within(&truth, &found, (0.6 * rate) as usize);
        assert!(hit == n && m <= n + 1, "rate {rate}: truth {truth:?}, found {found:?}");
        for x in &b {
            assert!(x.decided_at >= x.switch_frame && x.switch_frame >= x.frame);
            assert!((0.0..=2.0).contains(&x.strength));
        }
    }
}

#[test]
fn recurring_modes_are_cut_like_new_ones() {
    let rate = 30.0;
    let (frames, truth) = switching_stream(rate, 4, 2, &[0, 1, 0, 1, 0], (3.0, 4.0), 9);
    let mut seg = KlSegmenter::new(4, KlConfig::at_rate(rate)).unwrap();
    let b = segment_all(&mut seg, &frames).unwrap();
    let found: Vec<usize> = b.iter().map(|x| x.frame).collect();
    // The first change is placed 0.77 s early: the switch cascades through windows straddling it.
    let (hit, n, m) = f1_within(&truth, &found, (0.8 * rate) as usize);
    assert!(hit == n && m == n, "truth {truth:?}, found {found:?}");
}

#[test]
fn scale_of_the_channels_does_not_matter() {
    let rate = 30.0;
    let (frames, _) = switching_stream(rate, 5, 3, &[0, 1, 2, 1, 0], (3.0, 4.0), 4);
    // One unit change for all channels plus offsets: the default (floored) standardisation is
    // invariant.
    let scaled: Vec<Vec<f64>> =
        frames.iter().map(|f| f.iter().enumerate().map(|(c, v)| v * 1000.0 + c as f64 * 7.0).collect()).collect();
    let run = |config: KlConfig, x: &[Vec<f64>]| -> Vec<usize> {
        let mut s = KlSegmenter::new(5, config).unwrap();
        segment_all(&mut s, x).unwrap().iter().map(|b| b.frame).collect()
    };
    assert_eq!(run(KlConfig::at_rate(rate), &frames), run(KlConfig::at_rate(rate), &scaled));
    // A different unit per channel: invariant without the floor.
    let per_channel: Vec<Vec<f64>> = frames
        .iter()
        .map(|f| f.iter().enumerate().map(|(c, v)| v * 10f64.powi(c as i32 - 2) + 7.0).collect())
        .collect();
    let no_floor = KlConfig { scaling: mneme_segment::Scaling::PerChannel { floor: 0.0 }, ..KlConfig::at_rate(rate) };
    assert_eq!(run(no_floor.clone(), &frames), run(no_floor, &per_channel));
}

#[test]
fn bad_frames_are_rejected_and_leave_the_state_unchanged() {
    let rate = 30.0;
    let (frames, _) = switching_stream(rate, 3, 3, &[0, 1, 2], (3.0, 4.0), 2);
    let mut clean = KlSegmenter::new(3, KlConfig::at_rate(rate)).unwrap();
    let want = segment_all(&mut clean, &frames).unwrap();
    let mut seg = KlSegmenter::new(3, KlConfig::at_rate(rate)).unwrap();
    let mut got: Vec<SegmentBoundary> = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        if i % 50 == 7 {
            let e = seg.push(&[f[0], f64::NAN, f[2]], &mut got).unwrap_err();
            assert!(matches!(e, SegmentError::NonFinite { frame, channel: 1, value } if frame == i && value.is_nan()));
            assert!(matches!(
                seg.push(&[1.0, 2.0], &mut got),
                Err(SegmentError::Dimension { expected: 3, got: 2, .. })
            ));
            assert!(seg.push(&[f64::INFINITY, 0.0, 0.0], &mut got).is_err());
        }
        seg.push(f, &mut got).unwrap();
    }
    seg.flush(&mut got);
    assert_eq!(got, want);
}

#[test]
fn replacing_known_states_by_themselves_changes_nothing() {
    let rate = 30.0;
    let (frames, truth) = switching_stream(rate, 4, 3, &[0, 1, 2, 0, 1, 2], (3.0, 4.0), 12);
    let known: Vec<KnownState> =
        vec![KnownState::new(1, frames[..truth[0]].to_vec()), KnownState::new(2, frames[truth[0]..truth[1]].to_vec())];
    let mut a = KlSegmenter::new(4, KlConfig::at_rate(rate)).unwrap();
    a.set_known_states(known.clone()).unwrap();
    let want = segment_all(&mut a, &frames).unwrap();
    let mut b = KlSegmenter::new(4, KlConfig::at_rate(rate)).unwrap();
    b.set_known_states(known.clone()).unwrap();
    let mut got = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        if i == 400 || i == 517 {
            b.set_known_states(known.clone()).unwrap();
        }
        b.push(f, &mut got).unwrap();
    }
    b.flush(&mut got);
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(&want) {
        assert_eq!((g.frame, g.previous, g.next), (w.frame, w.previous, w.next));
        assert!((g.strength - w.strength).abs() < 1e-9);
    }
    assert!(want.iter().any(|x| x.next == SegmentState::Known(1)), "{want:?}");
}

#[test]
fn known_states_added_mid_stream_are_used_and_bad_ones_rejected() {
    let rate = 30.0;
    let (frames, truth) = switching_stream(rate, 4, 3, &[0, 1, 2, 0, 1, 2], (3.0, 4.0), 13);
    let mut seg = KlSegmenter::new(4, KlConfig::at_rate(rate)).unwrap();
    let mut out = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        if i == truth[2] - 10 {
            // Too short, wrong dimension, duplicate id, bad weights: rejected, old states kept.
            assert!(seg.set_known_states(vec![KnownState::new(5, vec![vec![0.0; 4]])]).is_err());
            assert!(seg.set_known_states(vec![KnownState::new(5, vec![vec![0.0; 3]; 40])]).is_err());
            let k = KnownState::new(5, frames[..truth[0]].to_vec());
            assert!(seg.set_known_states(vec![k.clone(), k.clone()]).is_err());
            let bad = KnownState { weights: Some(vec![0.0; 4]), ..k.clone() };
            assert!(seg.set_known_states(vec![bad]).is_err());
            assert!(seg.known_states().is_empty());
            seg.set_known_states(vec![k]).unwrap();
        }
        seg.push(f, &mut out).unwrap();
    }
    seg.flush(&mut out);
    // The fourth segment (mode 0 again, after the state was added) is decoded in the known state.
    let w = seg.geometry().window;
    assert!(out.iter().any(|b| b.previous == SegmentState::Known(5) && b.frame.abs_diff(truth[3]) <= w), "{out:?}");
}

#[test]
fn state_does_not_grow_with_the_stream() {
    let rate = 60.0;
    let (frames, _) = switching_stream(rate, 8, 4, &[0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3], (20.0, 30.0), 3);
    let mut seg = KlSegmenter::new(8, KlConfig::at_rate(rate)).unwrap();
    let mut out = Vec::new();
    let mut sizes = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        seg.push(f, &mut out).unwrap();
        if i == 2000 || i == frames.len() - 1 {
            sizes.push(seg.memory_bytes());
        }
    }
    assert!(frames.len() > 10_000);
    assert_eq!(sizes[0], sizes[1], "{sizes:?}");
}

#[test]
fn flush_ends_the_stream_and_keeps_the_calibration() {
    let rate = 30.0;
    let (frames, _) = switching_stream(rate, 3, 3, &[0, 1, 2, 0], (3.0, 4.0), 21);
    // Without seen states, which a second epoch keeps (see below).
    let config = KlConfig { seen_states: 0, ..KlConfig::at_rate(rate) };
    let mut seg = KlSegmenter::new(3, config.clone()).unwrap();
    let first = segment_all(&mut seg, &frames).unwrap();
    assert_eq!(seg.frames(), 0);
    let cal = seg.calibration().unwrap().clone();
    let second = segment_all(&mut seg, &frames).unwrap();
    let mut fresh = KlSegmenter::with_calibration(3, config, cal).unwrap();
    let third = segment_all(&mut fresh, &frames).unwrap();
    assert_eq!(second, third, "a second epoch is a fresh stream with the same calibration");
    assert_eq!(first.iter().map(|b| b.frame).collect::<Vec<_>>(), second.iter().map(|b| b.frame).collect::<Vec<_>>());
}

#[test]
fn short_and_degenerate_streams_do_not_fail() {
    let mut seg = KlSegmenter::new(2, KlConfig::at_rate(30.0)).unwrap();
    assert!(segment_all(&mut seg, &[]).unwrap().is_empty());
    assert!(segment_all(&mut seg, &vec![vec![1.0, 2.0]; 5]).unwrap().is_empty());
    let mut seg = KlSegmenter::new(2, KlConfig::at_rate(30.0)).unwrap();
    assert!(segment_all(&mut seg, &vec![vec![1.0, 2.0]; 2000]).unwrap().is_empty(), "constant stream");
    let cal = seg.calibration().unwrap();
    assert!(cal.sigma.is_finite() && cal.sigma > 0.0 && cal.switch_cost > 0.0);
    assert!(KlSegmenter::new(0, KlConfig::default()).is_err());
    assert!(KlSegmenter::new(2, KlConfig { rate: f64::NAN, ..KlConfig::default() }).is_err());
    assert!(KlSegmenter::new(2, KlConfig { known_switch_factor: 0.0, ..KlConfig::default() }).is_err());
    assert!(
        KlSegmenter::with_calibration(2, KlConfig::default(), fixed_calibration(3, 1.0, 1.0)).is_err(),
        "calibration of another dimension"
    );
}

#[test]
fn baseline_finds_mean_shifts() {
    let rate = 30.0;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let noise = Normal::new(0.0, 0.2).unwrap();
    let levels = [0.0, 2.0, -1.0, 1.5, 0.0];
    let mut frames = Vec::new();
    let mut truth = Vec::new();
    for (i, l) in levels.iter().enumerate() {
        if i > 0 {
            truth.push(frames.len());
        }
        for _ in 0..150 {
            frames.push(vec![l + noise.sample(&mut rng), -l + noise.sample(&mut rng)]);
        }
    }
    let config = WindowChangeConfig { rate, warmup: 5.0, threshold_scale: 4.0, ..Default::default() };
    let mut det = WindowChangeDetector::new(2, config).unwrap();
    let b = segment_all(&mut det, &frames).unwrap();
    let found: Vec<usize> = b.iter().map(|x| x.frame).collect();
    let (hit, n, m) = f1_within(&truth, &found, 3);
    assert!(hit == n && m <= n + 1, "truth {truth:?} found {found:?}");
    assert!(b.iter().all(|x| x.decided_at >= x.frame && x.strength > 1.0));
    assert!(det.push(&[f64::NAN, 0.0], &mut Vec::new()).is_err());
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]
    /// The incremental kernel sums and the forward-only decoder agree with the plain computation on
    /// arbitrary short streams, parameters and scales.
    #[test]
    fn incremental_decoder_equals_the_plain_program_on_random_streams(
        seed in 0u64..1000,
        dim in 1usize..5,
        len in 20usize..90,
        window in 2usize..7,
        delay in 1usize..4,
        embedding in 1usize..4,
        sigma in 0.2f64..3.0,
        cost in 0.05f64..4.0,
        scale in -3i32..4,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let s = 10f64.powi(scale);
        let mut level = 0.0;
        let frames: Vec<Vec<f64>> = (0..len)
            .map(|i| {
                if i % 17 == 0 { level = rng.random_range(-2.0..2.0); }
                (0..dim).map(|_| s * (level + rng.random_range(-0.5..0.5))).collect()
            })
            .collect();
        let rate = 10.0;
        let config = KlConfig {
            rate,
            embedding,
            delay: delay as f64 / rate,
            window: window as f64 / rate,
            history: 1000.0,
            commit: 1000.0,
            min_segment: Some(0.0),
            retrospective: false,
            ..KlConfig::default()
        };
        let mut seg = KlSegmenter::with_calibration(dim, config, fixed_calibration(dim, sigma * s, cost)).unwrap();
        let online = segment_all(&mut seg, &frames).unwrap();
        let offline = solve(&problem(&frames, &seg, &[]));
        let got: Vec<_> = online.iter().map(|b| (b.switch_frame, b.previous, b.next)).collect();
        let want: Vec<_> = offline.switches.iter().map(|s| (s.entry, s.previous, s.next)).collect();
        proptest::prop_assert_eq!(got, want);
    }
}

/// A stream of slow cycles, each passing through three postures held 0.8 s (a cycle of 2.4 s:
/// longer than the window, shorter than the verification block, so each window sees one posture),
/// and two fast modes in between. Returns frames and the true changes of motion.
fn slow_cycle_stream(rate: f64, seed: u64) -> (Vec<Vec<f64>>, Vec<usize>) {
    // (cyclic?, seconds, offset of the fast mode)
    let plan = [(true, 9.6, 0.0), (false, 5.0, 3.0), (true, 7.2, 0.0), (false, 5.0, -3.0), (true, 9.6, 0.0)];
    planned_stream(rate, seed, &plan)
}

/// Slow cycles and fast modes in the order of `plan`: (cyclic?, seconds, offset of the fast mode).
fn planned_stream(rate: f64, seed: u64, plan: &[(bool, f64, f64)]) -> (Vec<Vec<f64>>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, 0.05).unwrap();
    let dim = 4;
    let postures: Vec<Vec<f64>> = (0..3).map(|_| (0..dim).map(|_| rng.random_range(-2.0..2.0)).collect()).collect();
    let mut frames = Vec::new();
    let mut truth = Vec::new();
    let tau = std::f64::consts::TAU;
    for (i, &(cyclic, seconds, offset)) in plan.iter().enumerate() {
        if i > 0 {
            truth.push(frames.len());
        }
        for k in 0..(seconds * rate) as usize {
            let t = k as f64 / rate;
            frames.push(
                (0..dim)
                    .map(|c| {
                        let v = if cyclic {
                            // Posture p held, then a smooth 0.2-s move to the next one.
                            let phase = (t / 0.8).floor() as usize;
                            let into = t - 0.8 * phase as f64;
                            let (from, to) = (&postures[phase % 3], &postures[(phase + 1) % 3]);
                            let w = ((into - 0.6) / 0.2).clamp(0.0, 1.0);
                            let w = w * w * (3.0 - 2.0 * w);
                            from[c] * (1.0 - w) + to[c] * w + 0.3 * (tau * 2.0 * t + c as f64).sin()
                        } else {
                            offset + 0.5 * (tau * 2.5 * t + c as f64).sin()
                        };
                        v + noise.sample(&mut rng)
                    })
                    .collect(),
            );
        }
    }
    (frames, truth)
}

#[test]
fn verification_drops_the_phases_of_a_slow_cycle_and_keeps_changes_of_motion() {
    let rate = 30.0;
    let (frames, truth) = slow_cycle_stream(rate, 7);
    let run = |config: KlConfig| -> Vec<SegmentBoundary> {
        let mut s = KlSegmenter::new(4, config).unwrap();
        segment_all(&mut s, &frames).unwrap()
    };
    // Without seen states, so that both decoders have the same states to choose from.
    let plain = run(KlConfig { verify_block: 0.0, seen_states: 0, ..KlConfig::at_rate(rate) });
    let verified = run(KlConfig { seen_states: 0, ..KlConfig::at_rate(rate) });
    let frames_of = |b: &[SegmentBoundary]| b.iter().map(|x| x.frame).collect::<Vec<_>>();
    let tol = rate as usize;
    let (hit_plain, n, m_plain) = f1_within(&truth, &frames_of(&plain), tol);
    let (hit, _, m) = f1_within(&truth, &frames_of(&verified), tol);
    // Window states alone cut the slow cycles apart; the verification keeps the changes of motion.
    assert!(m_plain >= n + 3 && hit_plain == n, "without verification: truth {truth:?}, found {:?}", frames_of(&plain));
    assert!(hit == n && m <= n + 1, "with verification: truth {truth:?}, found {:?}", frames_of(&verified));
    // Every kept boundary is one of the plain decoder's, reported once the block after it is complete.
    let block = (KlConfig::default().verify_block * rate) as usize;
    for b in &verified {
        assert!(plain.iter().any(|p| p.frame == b.frame && p.switch_frame == b.switch_frame), "{b:?}");
        assert!(b.decided_at + 1 >= b.frame + block || b.decided_at + 1 == frames.len(), "{b:?}");
    }
}

#[test]
fn a_calibration_without_the_verification_kernel_leaves_switches_unverified() {
    let rate = 30.0;
    let (frames, _) = slow_cycle_stream(rate, 8);
    let mut probe = KlSegmenter::new(4, KlConfig::at_rate(rate)).unwrap();
    segment_all(&mut probe, &frames).unwrap();
    let cal = probe.calibration().unwrap().clone();
    let gamma = cal.verify_gamma.expect("calibrated from data");
    assert!(gamma.is_finite() && gamma > 0.0);
    // A calibration stored before the verification existed has no kernel width.
    let mut json = serde_json::to_value(&cal).unwrap();
    json.as_object_mut().unwrap().remove("verify_gamma");
    let old: KlCalibration = serde_json::from_value(json).unwrap();
    assert_eq!(old.verify_gamma, None);
    let run = |config: KlConfig, cal: KlCalibration| {
        let mut s = KlSegmenter::with_calibration(4, config, cal).unwrap();
        segment_all(&mut s, &frames).unwrap()
    };
    let off = KlConfig { verify_block: 0.0, ..KlConfig::at_rate(rate) };
    assert_eq!(run(KlConfig::at_rate(rate), old), run(off.clone(), cal.clone()));
    assert!(run(KlConfig::at_rate(rate), cal.clone()).len() < run(off, cal.clone()).len());
    // A bad kernel width or block is refused.
    let bad = KlCalibration { verify_gamma: Some(f64::NAN), ..cal };
    assert!(KlSegmenter::with_calibration(4, KlConfig::at_rate(rate), bad).is_err());
    assert!(KlSegmenter::new(4, KlConfig { verify_block: 20.0, ..KlConfig::at_rate(rate) }).is_err());
    assert!(KlSegmenter::new(4, KlConfig { verify_threshold: -1.0, ..KlConfig::at_rate(rate) }).is_err());
}

#[test]
fn a_motion_seen_before_is_entered_whole() {
    // A slow cycle (three postures, 2.4 s) comes back between two fast modes. Once a segment of each
    // has closed, its recurrences are decoded in the state made from it.
    let rate = 30.0;
    let (a, b, c): ((bool, f64, f64), _, _) = ((true, 4.8, 0.0), (false, 3.0, 3.0), (false, 3.0, -3.0));
    let plan = [a, b, a, c, a, b, a, c, a];
    let motion_at = |truth: &[usize], frame: usize| {
        let (cyclic, _, offset) = plan[truth.iter().filter(|&&t| t <= frame).count()];
        (cyclic, offset.to_bits())
    };
    for seed in 0..4 {
        let (frames, truth) = planned_stream(rate, seed, &plan);
        let config = KlConfig::at_rate(rate);
        let mut seg = KlSegmenter::new(4, config.clone()).unwrap();
        let found = segment_all(&mut seg, &frames).unwrap();
        let (hit, n, m) = f1_within(&truth, &found.iter().map(|x| x.frame).collect::<Vec<_>>(), rate as usize);
        assert!(hit == n && m <= n + 1, "seed {seed}: truth {truth:?}, found {found:?}");
        // The segments kept, in order: closed out of a window state, 1.5-8 s long.
        let mut kept = Vec::new();
        let mut start = 0;
        for x in &found {
            let len = (x.frame - start) as f64 / rate;
            if matches!(x.previous, SegmentState::Window(_))
                && (config.seen_min_length..=config.seen_max_length).contains(&len)
            {
                kept.push((start, x.frame));
            }
            start = x.frame;
        }
        let mut entered = 0;
        for x in &found {
            if let SegmentState::Seen(id) = x.next {
                let (s, e) = kept[id as usize];
                assert!(s < x.frame, "seed {seed}: a state seen before it closed");
                let after = (x.frame + rate as usize).min(frames.len() - 1);
                assert_eq!(
                    motion_at(&truth, after),
                    motion_at(&truth, (s + e) / 2),
                    "seed {seed}: {x:?} from {s}..{e}"
                );
                entered += 1;
            }
        }
        assert!(entered >= 5, "seed {seed}: {entered} recurrences decoded in seen states: {found:?}");
        assert_eq!(seg.seen_count(), kept.len().min(config.seen_states));
        // Without seen states, nothing is decoded in one.
        let mut plain = KlSegmenter::new(4, KlConfig { seen_states: 0, ..config }).unwrap();
        let found = segment_all(&mut plain, &frames).unwrap();
        assert!(found.iter().all(|x| matches!(x.next, SegmentState::Window(_))));
        assert_eq!(plain.seen_count(), 0);
    }
}

#[test]
fn seen_states_are_capped_and_kept_across_streams_and_known_state_changes() {
    let rate = 30.0;
    // Six modes in turn: with room for three seen states, every segment is new when it closes.
    let order: Vec<usize> = (0..40).map(|i| i % 6).collect();
    let (frames, _) = switching_stream(rate, 3, 6, &order, (2.0, 3.0), 5);
    let config = KlConfig { seen_states: 3, ..KlConfig::at_rate(rate) };
    let mut seg = KlSegmenter::new(3, config).unwrap();
    let mut out = Vec::new();
    let mut sizes = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        seg.push(f, &mut out).unwrap();
        if i == frames.len() / 2 || i == frames.len() - 1 {
            sizes.push(seg.memory_bytes());
        }
    }
    assert_eq!(seg.seen_count(), 3);
    assert_eq!(sizes[0], sizes[1], "{sizes:?}");
    // A new stream and new known states leave the seen states in place.
    seg.flush(&mut out);
    seg.set_known_states(vec![KnownState::new(7, frames[..90].to_vec())]).unwrap();
    assert_eq!(seg.seen_count(), 3);
    assert!(
        KlSegmenter::new(3, KlConfig { seen_min_length: 3.0, seen_max_length: 2.0, ..KlConfig::at_rate(rate) })
            .is_err()
    );
}

#[test]
fn runs_of_segments_closed_in_window_states_are_kept_as_seen_states_too() {
    let rate = 30.0;
    // Six modes in turn, each new when it first closes; room for every state made.
    let order: Vec<usize> = (0..30).map(|i| i % 6).collect();
    let (frames, _) = switching_stream(rate, 3, 6, &order, (2.0, 3.0), 11);
    let mut counts = Vec::new();
    for runs in 0..3 {
        let config = KlConfig { seen_states: 1000, seen_runs: runs, ..KlConfig::at_rate(rate) };
        let mut seg = KlSegmenter::new(3, config.clone()).unwrap();
        let found = segment_all(&mut seg, &frames).unwrap();
        // The states the boundaries imply: each segment closed out of a window state that lasts
        // 1.5-8 s, and each run of up to `runs` such segments before it joined to it.
        let fits =
            |s: usize, e: usize| (config.seen_min_length..=config.seen_max_length).contains(&((e - s) as f64 / rate));
        let mut expected = 0;
        let mut window_starts: Vec<usize> = Vec::new();
        let mut start = 0;
        for b in &found {
            if matches!(b.previous, SegmentState::Window(_)) {
                expected += usize::from(fits(start, b.frame));
                expected += window_starts.iter().rev().take(runs).filter(|&&s| fits(s, b.frame)).count();
                window_starts.push(start);
            } else {
                window_starts.clear();
            }
            start = b.frame;
        }
        assert_eq!(seg.seen_count(), expected, "runs {runs}: {found:?}");
        counts.push(expected);
    }
    assert!(counts[0] < counts[1] && counts[1] < counts[2], "{counts:?}");
}

#[test]
fn a_segment_too_short_to_keep_goes_into_the_seen_state_after_it() {
    let rate = 30.0;
    // Eight modes for 1-3 s each: some segments are shorter than a seen segment may be.
    let order: Vec<usize> = (0..40).map(|i| (i * 5) % 8).collect();
    let mut joined = 0;
    for seed in 0..3 {
        let (frames, _) = switching_stream(rate, 3, 8, &order, (1.0, 3.0), seed);
        for heads in [false, true] {
            let config = KlConfig { seen_states: 1000, seen_short_heads: heads, ..KlConfig::at_rate(rate) };
            let mut seg = KlSegmenter::new(3, config.clone()).unwrap();
            let found = segment_all(&mut seg, &frames).unwrap();
            // The spans the boundaries imply: each segment closed out of a window state that lasts
            // 1.5-8 s, with the segment before it if that one was shorter (and closed out of a
            // window state too) and the two last at most 8 s.
            let (min, max) = ((config.seen_min_length * rate) as usize, (config.seen_max_length * rate) as usize);
            let mut expected = Vec::new();
            let (mut start, mut short) = (0, None::<(usize, usize)>);
            for b in &found {
                if matches!(b.previous, SegmentState::Window(_)) {
                    let len = b.frame - start;
                    let head = short.take().filter(|&(_, end)| end == start).map(|(s, _)| s);
                    match head {
                        Some(s) if heads && len >= min && b.frame - s <= max => {
                            expected.push((s, b.frame));
                            joined += 1;
                        }
                        _ if (min..=max).contains(&len) => expected.push((start, b.frame)),
                        _ => {}
                    }
                    if len < min {
                        short = Some((start, b.frame));
                    }
                } else {
                    short = None;
                }
                start = b.frame;
            }
            let spans: Vec<(usize, usize)> = seg.seen_spans().iter().map(|&(_, s, e)| (s, e)).collect();
            assert_eq!(spans, expected, "seed {seed}, short heads {heads}: {found:?}");
        }
    }
    assert!(joined >= 3, "only {joined} short segments joined to the next");
}
