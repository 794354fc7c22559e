#![allow(clippy::needless_range_loop)]
//! Property tests of the inference kernels and Baum-Welch.

use mneme_hmm::{
    Covariance, FitReport, GaussianHmm, GaussianPrior, ParamSet, Sequences, Tolerance, Topology, TrainConfig,
};
use proptest::prelude::*;

/// A random but valid model with `k` states over `d` dims, from proptest-drawn numbers.
fn model_from(k: usize, d: usize, topology: Topology, raw: &[f64]) -> GaussianHmm {
    let mut m = GaussianHmm::new(k, d, Covariance::Diagonal, topology).unwrap();
    let means: Vec<f64> = (0..k * d).map(|i| 3.0 * raw[i % raw.len()]).collect();
    let covars: Vec<f64> = (0..k * d).map(|i| 0.2 + raw[(i * 7 + 3) % raw.len()].abs()).collect();
    m.set_means(&means).unwrap();
    m.set_covars(&covars).unwrap();
    m
}

/// A diagonal model of `k` states fitted to `seqs` for exactly `iterations` iterations (seed 5).
fn fit_iterations(
    k: usize,
    topology: Topology,
    seqs: &Sequences,
    iterations: usize,
    parallel: bool,
) -> (GaussianHmm, FitReport) {
    let mut m = GaussianHmm::new(k, seqs.dim(), Covariance::Diagonal, topology).unwrap();
    let config = TrainConfig {
        max_iter: iterations,
        tolerance: Tolerance::Absolute(f64::NEG_INFINITY),
        parallel,
        seed: 5,
        ..TrainConfig::default()
    };
    let r = m.fit(seqs, &config, &GaussianPrior::default()).unwrap();
    (m, r)
}

fn no_prior() -> GaussianPrior {
    GaussianPrior {
        covars_prior: 0.0,
        covars_weight: 1.0,
        min_variance: 1e-6,
        relative_variance_floor: 0.0,
        ..GaussianPrior::default()
    }
}

fn topology(i: u8) -> Topology {
    [Topology::Ergodic, Topology::LeftToRight, Topology::LeftToRightSkip][i as usize % 3]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn posteriors_and_parameters_stay_stochastic(
        k in 1usize..6, d in 1usize..4, t in 1usize..40, topo in 0u8..3, seed in 0u64..1000,
        raw in prop::collection::vec(-1.0f64..1.0, 16),
    ) {
        let truth = model_from(k, d, topology(topo), &raw);
        let (x, _) = truth.sample(t, seed).unwrap();
        let seqs = Sequences::single(&x, d).unwrap();
        let (ll, post) = truth.score_samples(&seqs).unwrap();
        prop_assert!(ll.is_finite());
        for row in post.chunks(k) {
            prop_assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        }
        let mut m = truth.clone();
        m.fit(&seqs, &TrainConfig { max_iter: 5, ..TrainConfig::default() }, &GaussianPrior::default()).unwrap();
        prop_assert!((m.startprob().iter().sum::<f64>() - 1.0).abs() < 1e-9);
        for row in m.transmat().chunks(k) {
            prop_assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        }
        prop_assert!(m.means().iter().chain(m.covars()).all(|v| v.is_finite()));
        prop_assert!(m.covars().iter().all(|v| *v > 0.0));
    }

    #[test]
    fn baum_welch_never_decreases_the_likelihood(
        k in 2usize..5, d in 1usize..4, t in 20usize..80, topo in 0u8..3, seed in 0u64..1000,
        raw in prop::collection::vec(-1.0f64..1.0, 16),
    ) {
        let truth = model_from(k, d, topology(topo), &raw);
        let (x, _) = truth.sample(t, seed).unwrap();
        let seqs = Sequences::new(&x, d, &[t / 2, t - t / 2]).unwrap();
        let mut m = GaussianHmm::new(k, d, Covariance::Diagonal, topology(topo)).unwrap();
        let config = TrainConfig { max_iter: 15, tolerance: Tolerance::Absolute(f64::NEG_INFINITY), seed, ..TrainConfig::default() };
        let report = m.fit(&seqs, &config, &no_prior()).unwrap();
        for w in report.history.windows(2) {
            prop_assert!(w[1] >= w[0] - 1e-7 * w[0].abs().max(1.0), "log-likelihood fell from {} to {}", w[0], w[1]);
        }
    }

    #[test]
    fn viterbi_score_is_the_joint_probability_of_its_path(
        k in 1usize..6, d in 1usize..3, t in 1usize..30, topo in 0u8..3, seed in 0u64..1000,
        raw in prop::collection::vec(-1.0f64..1.0, 16),
    ) {
        let m = model_from(k, d, topology(topo), &raw);
        let (x, _) = m.sample(t, seed).unwrap();
        let seqs = Sequences::single(&x, d).unwrap();
        let (score, path) = m.decode(&seqs).unwrap();
        let joint = m.path_log_probability(&x, &path).unwrap();
        prop_assert!((score - joint).abs() < 1e-9 * score.abs().max(1.0), "{score} vs {joint}");
        // And no path scores higher than the forward total.
        prop_assert!(score <= m.score(&seqs).unwrap() + 1e-9);
    }

    #[test]
    fn forward_filter_agrees_with_batch_scoring(
        k in 1usize..6, d in 1usize..4, t in 1usize..40, topo in 0u8..3, seed in 0u64..1000,
        raw in prop::collection::vec(-1.0f64..1.0, 16),
    ) {
        let m = model_from(k, d, topology(topo), &raw);
        let (x, _) = m.sample(t, seed).unwrap();
        let mut f = m.filter().unwrap();
        for (i, row) in x.chunks(d).enumerate() {
            let running = f.push(row).unwrap();
            let prefix = m.score(&Sequences::single(&x[..(i + 1) * d], d).unwrap()).unwrap();
            prop_assert!((running - prefix).abs() < 1e-9 * prefix.abs().max(1.0));
        }
    }
}

#[test]
fn forward_equals_brute_force_enumeration() {
    let raw = [0.3, -0.7, 0.9, 0.1, -0.2, 0.5, -0.9, 0.4];
    let m = model_from(3, 2, Topology::Ergodic, &raw);
    let (x, _) = m.sample(5, 1).unwrap();
    let k = 3usize;
    let mut total = f64::NEG_INFINITY;
    for code in 0..k.pow(5) {
        let path: Vec<usize> = (0..5).map(|t| code / k.pow(t) % k).collect();
        let lp = m.path_log_probability(&x, &path).unwrap();
        let (a, b) = (total.max(lp), total.min(lp));
        total = if b == f64::NEG_INFINITY { a } else { a + (b - a).exp().ln_1p() };
    }
    let score = m.score(&Sequences::single(&x, 2).unwrap()).unwrap();
    assert!((score - total).abs() < 1e-10, "{score} vs brute force {total}");
}

#[test]
fn training_is_deterministic_and_independent_of_threads() {
    let raw = [0.3, -0.7, 0.9, 0.1, -0.2, 0.5, -0.9, 0.4, 0.8, -0.1];
    let truth = model_from(4, 3, Topology::Ergodic, &raw);
    let (x, _) = truth.sample(600, 9).unwrap();
    let seqs = Sequences::new(&x, 3, &[100; 6]).unwrap();
    let fit = |parallel| {
        let mut m = GaussianHmm::new(4, 3, Covariance::Diagonal, Topology::Ergodic).unwrap();
        let r = m
            .fit(&seqs, &TrainConfig { parallel, seed: 5, ..TrainConfig::default() }, &GaussianPrior::default())
            .unwrap();
        (m, r)
    };
    let (a, ra) = fit(true);
    let (b, rb) = fit(false);
    assert_eq!(a, b, "bitwise identical parameters");
    assert_eq!(ra, rb);
    let (c, _) = fit(true);
    assert_eq!(a, c);
}

/// Many sequences (4 000 frames in 40, so that the E-step's products run over several blocks of
/// frames and forward-backward over sequences in parallel): every iteration's log-likelihood is
/// the score of the model the previous iterations left, i.e. each sequence counted once, and the
/// fit is bitwise the same on one thread and on the pool. Both topologies, as they take different
/// forward-backward passes (banded ones in pairs).
#[test]
fn training_on_many_sequences_counts_each_once_on_any_number_of_threads() {
    let raw = [0.3, -0.7, 0.9, 0.1, -0.2, 0.5, -0.9, 0.4, 0.8, -0.1];
    let lengths: Vec<usize> = (0..40).map(|i| 60 + (i * 37) % 81).collect();
    for topology in [Topology::Ergodic, Topology::LeftToRight] {
        let truth = model_from(4, 3, topology, &raw);
        let mut x = Vec::new();
        for (i, &len) in lengths.iter().enumerate() {
            x.extend(truth.sample(len, i as u64).unwrap().0);
        }
        let seqs = Sequences::new(&x, 3, &lengths).unwrap();
        let fit = |iterations, parallel| fit_iterations(4, topology, &seqs, iterations, parallel);
        let (a, ra) = fit(4, true);
        let (b, rb) = fit(4, false);
        assert_eq!(a, b, "{topology:?}: bitwise identical parameters");
        assert_eq!(ra, rb);
        for j in 1..4 {
            let (m, _) = fit(j, true);
            let ll = m.score(&seqs).unwrap();
            assert!(
                (ll - ra.history[j]).abs() <= 1e-9 * ll.abs(),
                "{topology:?} iteration {j}: {ll} vs {}",
                ra.history[j]
            );
        }
    }
}

#[test]
fn training_recovers_a_known_model() {
    let mut truth = GaussianHmm::new(3, 2, Covariance::Diagonal, Topology::Ergodic).unwrap();
    truth.set_means(&[-4.0, 0.0, 0.0, 4.0, 4.0, -4.0]).unwrap();
    truth.set_covars(&[0.3, 0.3, 0.5, 0.2, 0.4, 0.4]).unwrap();
    truth.set_transmat(&[0.9, 0.05, 0.05, 0.1, 0.85, 0.05, 0.05, 0.05, 0.9]).unwrap();
    let (x, states) = truth.sample(3000, 3).unwrap();
    let seqs = Sequences::single(&x, 2).unwrap();
    let mut m = GaussianHmm::new(3, 2, Covariance::Diagonal, Topology::Ergodic).unwrap();
    m.fit(
        &seqs,
        &TrainConfig { max_iter: 100, initialize: ParamSet::ALL, ..TrainConfig::default() },
        &GaussianPrior::default(),
    )
    .unwrap();
    let (_, path) = m.decode(&seqs).unwrap();
    // Map learned states to true ones by majority, then count agreement.
    let mut agree = 0;
    for s in 0..3 {
        let mut counts = [0usize; 3];
        for (p, t) in path.iter().zip(&states) {
            if *p == s {
                counts[*t] += 1;
            }
        }
        agree += counts.iter().max().unwrap();
    }
    assert!(agree as f64 / 3000.0 > 0.97, "state agreement {}", agree as f64 / 3000.0);
}

#[test]
fn long_sequences_score_and_decode_as_the_unblocked_emissions_say() {
    // 40 000 frames: scoring and decoding compute the emissions in blocks on the thread pool
    // (from 32 768 frames); the results must be those of the whole-sequence emissions.
    let mut m = GaussianHmm::new(3, 2, Covariance::Diagonal, Topology::Ergodic).unwrap();
    m.set_means(&[-4.0, 0.0, 0.0, 4.0, 4.0, -4.0]).unwrap();
    m.set_covars(&[0.3, 0.3, 0.5, 0.2, 0.4, 0.4]).unwrap();
    m.set_transmat(&[0.9, 0.05, 0.05, 0.1, 0.85, 0.05, 0.05, 0.05, 0.9]).unwrap();
    let (x, _) = m.sample(40_000, 5).unwrap();
    let seqs = Sequences::single(&x, 2).unwrap();
    let (ll, want) = (m.score(&seqs).unwrap(), reference_log_likelihood(&m, &x));
    assert!((ll - want).abs() <= 1e-9 * want.abs(), "score {ll} vs {want}");
    let (lp, path) = m.decode(&seqs).unwrap();
    let want = m.path_log_probability(&x, &path).unwrap();
    assert!((lp - want).abs() <= 1e-9 * want.abs(), "Viterbi {lp} vs the path's {want}");
}

#[test]
fn decoding_on_the_pool_follows_the_same_path_as_on_one_thread() {
    // Sequences of 4 000, 1 100 and 900 frames: on a pool of two threads the emissions of the
    // first two are made on both while the recursion runs (from 1 024 frames), on one thread a
    // block at a time; paths and scores must be the same bit for bit, from outside the pool, from
    // one of its threads, and with no thread free to help.
    let mut m = GaussianHmm::new(4, 3, Covariance::Diagonal, Topology::Ergodic).unwrap();
    m.set_means(&[-3.0, 0.0, 1.0, 0.0, 3.0, -1.0, 3.0, 3.0, 0.0, 0.5, -2.0, 2.0]).unwrap();
    m.set_covars(&[1.0, 0.5, 0.8, 0.6, 1.2, 0.4, 0.9, 0.9, 0.7, 2.0, 1.5, 1.0]).unwrap();
    let (x, _) = m.sample(6_000, 9).unwrap();
    let seqs = Sequences::new(&x, 3, &[4_000, 1_100, 900]).unwrap();
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let (lp1, p1) = one.install(|| m.decode(&seqs)).unwrap();
    let (lp2, p2) = two.install(|| m.decode(&seqs)).unwrap();
    let (lp3, p3) = m.decode(&seqs).unwrap();
    assert_eq!((lp2.to_bits(), &p2), (lp1.to_bits(), &p1));
    assert_eq!((lp3.to_bits(), &p3), (lp1.to_bits(), &p1));
    // Both threads of the pool busy (one blocked until the decoding is done, the other decoding):
    // the helper never starts, and decoding must not wait for it.
    let (release, blocked) = std::sync::mpsc::channel::<()>();
    two.spawn(move || {
        let _ = blocked.recv();
    });
    let (lp4, p4) = two.install(|| m.decode(&seqs)).unwrap();
    release.send(()).unwrap();
    assert_eq!((lp4.to_bits(), &p4), (lp1.to_bits(), &p1));
    let mut want = 0.0;
    let mut at = 0;
    for len in [4_000, 1_100, 900] {
        want += m.path_log_probability(&x[at * 3..(at + len) * 3], &p1[at..at + len]).unwrap();
        at += len;
    }
    assert!((lp1 - want).abs() <= 1e-9 * want.abs(), "Viterbi {lp1} vs the paths' {want}");
}

#[test]
fn training_on_one_long_sequence_is_the_same_on_two_threads_as_on_one() {
    // 5 000 frames: on a pool of two threads the forward and backward recursions run one on each
    // thread and the posteriors are made on both; on one thread, or without `parallel`, the
    // recursions run one after the other or interleaved in one loop. The fits must be the same bit
    // for bit, for the fixed-width kernels (4 and 10 states) and the general one (40 states), and
    // with no thread free to help.
    let raw = [0.3, -0.7, 0.9, 0.1, -0.2, 0.5, -0.9, 0.4, 0.8, -0.1, 0.6];
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    for k in [4, 10, 40] {
        let truth = model_from(k, 3, Topology::Ergodic, &raw);
        let (x, _) = truth.sample(5_000, 4).unwrap();
        let seqs = Sequences::single(&x, 3).unwrap();
        let fit = |parallel| fit_iterations(k, Topology::Ergodic, &seqs, 3, parallel);
        let (a, ra) = one.install(|| fit(false));
        for (pool, name) in [(&two, "two threads"), (&one, "one thread")] {
            let (b, rb) = pool.install(|| fit(true));
            assert_eq!(a, b, "{k} states, {name}: bitwise identical parameters");
            assert_eq!(ra, rb, "{k} states, {name}");
        }
        let (c, rc) = fit(true);
        assert_eq!((&a, &ra), (&c, &rc), "{k} states, from outside the pool");
        let (release, blocked) = std::sync::mpsc::channel::<()>();
        two.spawn(move || {
            let _ = blocked.recv();
        });
        let (d, rd) = two.install(|| fit(true));
        release.send(()).unwrap();
        assert_eq!((&a, &ra), (&d, &rd), "{k} states, the pool's other thread busy");
    }
}

/// Plain log-space forward (the textbook recursion), as an independent reference.
fn reference_log_likelihood(m: &GaussianHmm, x: &[f64]) -> f64 {
    let logb = m.log_emissions(x).unwrap();
    let k = m.n_states();
    let lse = |v: &[f64]| {
        let mx = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        if mx == f64::NEG_INFINITY { mx } else { mx + v.iter().map(|x| (x - mx).exp()).sum::<f64>().ln() }
    };
    let mut la: Vec<f64> = (0..k).map(|j| m.startprob()[j].ln() + logb[j]).collect();
    for t in 1..logb.len() / k {
        la = (0..k)
            .map(|j| {
                let terms: Vec<f64> = (0..k).map(|i| la[i] + m.transmat()[i * k + j].ln()).collect();
                lse(&terms) + logb[t * k + j]
            })
            .collect();
    }
    lse(&la)
}

#[test]
fn states_far_below_the_best_are_not_lost() {
    // Narrow emissions: at the jump from 0 to 50 state 1 is e^-125000 below state 0, and the frames
    // at 100 can only be reached through it (left-to-right). A scaled recursion that flushes tiny
    // states would lose the only valid path.
    let mut m = GaussianHmm::new(3, 1, Covariance::Diagonal, Topology::LeftToRight).unwrap();
    m.set_means(&[0.0, 50.0, 100.0]).unwrap();
    m.set_covars(&[0.01, 0.01, 0.01]).unwrap();
    m.set_transmat(&[0.99, 0.01, 0.0, 0.0, 0.99, 0.01, 0.0, 0.0, 1.0]).unwrap();
    let mut x = vec![0.0; 20];
    x.extend([100.0; 10]);
    let seqs = Sequences::single(&x, 1).unwrap();
    let ours = m.score(&seqs).unwrap();
    let reference = reference_log_likelihood(&m, &x);
    assert!(reference.is_finite());
    assert!((ours - reference).abs() < 1e-9 * reference.abs(), "{ours} vs {reference}");
    let (ll, post) = m.score_samples(&seqs).unwrap();
    assert!((ll - reference).abs() < 1e-9 * reference.abs());
    assert!(post.iter().all(|v| v.is_finite()));
    // The path must spend one frame in state 1 at the jump; the frames after it are state 2.
    assert!(post[21 * 3 + 2] > 0.999, "the frames at 100 belong to state 2");
    let mut f = m.filter().unwrap();
    for v in &x {
        f.push(&[*v]).unwrap();
    }
    assert!((f.log_likelihood() - reference).abs() < 1e-9 * reference.abs());
    // Training on such data stays finite.
    let mut t = m.clone();
    t.fit(&seqs, &TrainConfig { initialize: ParamSet::NONE, ..TrainConfig::default() }, &GaussianPrior::default())
        .unwrap();
    assert!(t.means().iter().chain(t.covars()).all(|v| v.is_finite()));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    #[test]
    fn score_matches_textbook_log_forward(
        k in 1usize..6, d in 1usize..5, t in 1usize..60, topo in 0u8..3, seed in 0u64..1000,
        raw in prop::collection::vec(-1.0f64..1.0, 16), narrow in 0.001f64..1.0,
    ) {
        let mut m = model_from(k, d, topology(topo), &raw);
        let covars: Vec<f64> = m.covars().iter().map(|v| v * narrow).collect();
        m.set_covars(&covars).unwrap();
        // Observations from a wider model than the scoring one, so states are often far apart.
        let (x, _) = model_from(k, d, Topology::Ergodic, &raw).sample(t, seed).unwrap();
        let ours = m.score(&Sequences::single(&x, d).unwrap()).unwrap();
        let reference = reference_log_likelihood(&m, &x);
        prop_assert!((ours - reference).abs() <= 1e-9 * reference.abs().max(1.0), "{} vs {}", ours, reference);
    }
}
