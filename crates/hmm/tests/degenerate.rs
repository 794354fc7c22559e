#![allow(clippy::needless_range_loop)]
//! Degenerate and invalid input: typed errors, never NaN or a panic; serialisation; generation.

use mneme_hmm::{
    CategoricalHmm, Covariance, GaussianHmm, GaussianPrior, HmmError, ScoredModel, Sequences, SymbolSequences,
    Topology, TrainConfig,
};

fn finite(m: &GaussianHmm) -> bool {
    m.startprob().iter().chain(m.transmat()).chain(m.means()).chain(m.covars()).all(|v| v.is_finite())
}

fn wave(t: usize, d: usize, phase: f64) -> Vec<f64> {
    (0..t).flat_map(|i| (0..d).map(move |j| ((i as f64) * 0.1 + phase + j as f64).sin())).collect()
}

#[test]
fn constant_channels_and_constant_data() {
    for cov in [Covariance::Diagonal, Covariance::Full] {
        let mut x = wave(80, 3, 0.0);
        for row in x.chunks_mut(3) {
            row[1] = 2.5; // constant channel
        }
        let seqs = Sequences::single(&x, 3).unwrap();
        let mut m = GaussianHmm::new(4, 3, cov, Topology::LeftToRight).unwrap();
        m.fit(&seqs, &TrainConfig::default(), &GaussianPrior { covars_prior: 0.0, ..GaussianPrior::default() })
            .unwrap();
        assert!(finite(&m), "{cov:?}");
        assert!(m.score(&seqs).unwrap().is_finite());
        // Entirely constant data.
        let flat = vec![1.0; 30];
        let seqs = Sequences::single(&flat, 3).unwrap();
        let mut m = GaussianHmm::new(3, 3, cov, Topology::Ergodic).unwrap();
        m.fit(&seqs, &TrainConfig::default(), &GaussianPrior { covars_prior: 0.0, ..GaussianPrior::default() })
            .unwrap();
        assert!(finite(&m), "{cov:?} constant");
        assert!(m.score(&seqs).unwrap().is_finite());
    }
}

#[test]
fn sequences_shorter_than_the_number_of_states() {
    let x = wave(3, 2, 0.3);
    let seqs = Sequences::new(&x, 2, &[1, 2]).unwrap();
    for topo in [Topology::LeftToRight, Topology::LeftToRightSkip, Topology::Ergodic] {
        let mut m = GaussianHmm::new(8, 2, Covariance::Diagonal, topo).unwrap();
        m.fit(&seqs, &TrainConfig::default(), &GaussianPrior::default()).unwrap();
        assert!(finite(&m), "{topo:?}");
        let (_, path) = m.decode(&seqs).unwrap();
        assert_eq!(path.len(), 3);
    }
}

#[test]
fn states_that_receive_no_mass_keep_their_parameters() {
    // Two tight clusters, eight states: most states end up with no posterior mass.
    let x: Vec<f64> = (0..200).map(|i| if i < 100 { 0.0 } else { 10.0 } + 1e-3 * (i as f64).sin()).collect();
    let seqs = Sequences::single(&x, 1).unwrap();
    let mut m = GaussianHmm::new(8, 1, Covariance::Diagonal, Topology::Ergodic).unwrap();
    m.set_means(&[0.0, 10.0, 100.0, 200.0, 300.0, 400.0, 500.0, 600.0]).unwrap();
    let config = TrainConfig { initialize: mneme_hmm::ParamSet::NONE, ..TrainConfig::default() };
    m.fit(&seqs, &config, &GaussianPrior::default()).unwrap();
    assert!(finite(&m));
    assert_eq!(m.means()[7], 600.0, "a state far from all data keeps its mean");
}

#[test]
fn zero_probability_observations_are_reported() {
    let mut m = CategoricalHmm::new(2, 3, Topology::Ergodic).unwrap();
    m.set_emissionprob(&[0.5, 0.5, 0.0, 0.5, 0.5, 0.0]).unwrap();
    let x = [0usize, 1, 2, 1];
    let seqs = SymbolSequences::single(&x).unwrap();
    assert_eq!(m.score(&seqs).unwrap(), f64::NEG_INFINITY);
    let config = TrainConfig { initialize: mneme_hmm::ParamSet::NONE, ..TrainConfig::default() };
    assert_eq!(m.fit(&seqs, &config, 1.0).unwrap_err(), HmmError::ZeroProbability { sequence: 0 });
    // A left-to-right model cannot go back: symbols of state 0 after state 1's are impossible.
    let mut lr = CategoricalHmm::new(2, 2, Topology::LeftToRight).unwrap();
    lr.set_transmat(&[0.5, 0.5, 0.0, 1.0]).unwrap();
    lr.set_emissionprob(&[1.0, 0.0, 0.0, 1.0]).unwrap();
    let seqs = SymbolSequences::single(&[0, 1, 0]).unwrap();
    assert_eq!(lr.score(&seqs).unwrap(), f64::NEG_INFINITY);
    let (_, post) = lr.score_samples(&SymbolSequences::single(&[0, 0, 1]).unwrap()).unwrap();
    assert!(post.iter().all(|v| v.is_finite()));
}

#[test]
fn invalid_input_gets_typed_errors() {
    let x = wave(10, 2, 0.0);
    assert!(matches!(Sequences::new(&x, 2, &[4, 4]), Err(HmmError::Dimension { .. })));
    assert!(matches!(
        Sequences::new(&x, 2, &[10, 0]),
        Err(HmmError::Dimension { .. }) | Err(HmmError::EmptySequence { .. })
    ));
    assert!(matches!(Sequences::new(&x, 2, &[5, 0, 5]), Err(HmmError::EmptySequence { index: 1 })));
    let mut bad = x.clone();
    bad[7] = f64::NAN;
    assert_eq!(Sequences::single(&bad, 2).unwrap_err(), HmmError::NonFinite { what: "observations", index: 7 });
    let m = GaussianHmm::new(3, 3, Covariance::Diagonal, Topology::Ergodic).unwrap();
    let seqs = Sequences::single(&x, 2).unwrap();
    assert!(matches!(m.score(&seqs), Err(HmmError::Dimension { .. })));
    let mut m = m;
    assert!(matches!(m.set_transmat(&[0.5; 9]), Err(HmmError::NotStochastic { .. })));
    assert!(matches!(m.set_startprob(&[0.5, 0.5, 0.5]), Err(HmmError::NotStochastic { .. })));
    assert!(matches!(
        m.set_covars(&[1.0, -1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]),
        Err(HmmError::NotPositiveDefinite { .. })
    ));
    let mut full = GaussianHmm::new(1, 2, Covariance::Full, Topology::Ergodic).unwrap();
    assert!(matches!(full.set_covars(&[1.0, 2.0, 2.0, 1.0]), Err(HmmError::NotPositiveDefinite { state: 0 })));
    let mut f = m.filter().unwrap();
    assert!(f.push(&[1.0, f64::INFINITY, 0.0]).is_err());
    assert_eq!(f.frames(), 0, "a rejected frame leaves the filter unchanged");
    let c = CategoricalHmm::new(2, 3, Topology::Ergodic).unwrap();
    assert!(matches!(
        c.score(&SymbolSequences::single(&[0, 5]).unwrap()),
        Err(HmmError::SymbolOutOfRange { symbol: 5, .. })
    ));
    assert!(GaussianHmm::new(0, 2, Covariance::Diagonal, Topology::Ergodic).is_err());
}

#[test]
fn serde_round_trip_is_exact_and_versioned() {
    let x = wave(120, 3, 0.2);
    let seqs = Sequences::single(&x, 3).unwrap();
    for cov in [Covariance::Diagonal, Covariance::Full] {
        let mut m = GaussianHmm::new(4, 3, cov, Topology::LeftToRightSkip).unwrap();
        m.fit(&seqs, &TrainConfig::default(), &GaussianPrior::default()).unwrap();
        let text = serde_json::to_string(&m).unwrap();
        assert!(text.contains("\"version\":1"));
        let back: GaussianHmm = serde_json::from_str(&text).unwrap();
        assert_eq!(back, m);
        let future = text.replace("\"version\":1", "\"version\":99");
        let err = serde_json::from_str::<GaussianHmm>(&future).unwrap_err().to_string();
        assert!(err.contains("version 99"), "{err}");
        let broken = text.replace("\"n_states\":4", "\"n_states\":5");
        assert!(serde_json::from_str::<GaussianHmm>(&broken).is_err());
    }
    let c = CategoricalHmm::new(3, 4, Topology::Ergodic).unwrap();
    let back: CategoricalHmm = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
    assert_eq!(back, c);
}

#[test]
fn deterministic_generation_follows_the_states() {
    let mut m = GaussianHmm::new(3, 1, Covariance::Diagonal, Topology::LeftToRight).unwrap();
    m.set_means(&[0.0, 1.0, 3.0]).unwrap();
    m.set_transmat(&[0.9, 0.1, 0.0, 0.0, 0.8, 0.2, 0.0, 0.0, 1.0]).unwrap();
    let natural = m.generate(None).unwrap();
    // Durations 10 + 5 + (absorbing: average 7.5) = 22.5 frames.
    assert_eq!(natural.len(), 23);
    assert_eq!(natural[0], 0.0);
    assert_eq!(*natural.last().unwrap(), 3.0);
    assert!(natural.windows(2).all(|w| w[1] >= w[0] - 1e-12), "monotone between increasing means");
    let long = m.generate(Some(100)).unwrap();
    assert_eq!(long.len(), 100);
    let (x, states) = m.sample(50, 4).unwrap();
    assert_eq!((x.len(), states.len()), (50, 50));
    assert!(states.windows(2).all(|w| w[1] >= w[0]), "left-to-right samples never go back");
}

#[test]
fn hmm_distance_separates_different_motions() {
    let a = wave(150, 2, 0.0);
    let b: Vec<f64> = (0..150).flat_map(|i| [((i as f64) * 0.3).cos() * 2.0, (i as f64 * 0.02)]).collect();
    let train = |x: &[f64]| {
        let mut m = GaussianHmm::new(5, 2, Covariance::Diagonal, Topology::LeftToRight).unwrap();
        m.fit(&Sequences::single(x, 2).unwrap(), &TrainConfig::default(), &GaussianPrior::default()).unwrap();
        m
    };
    let (ma, mb) = (train(&a), train(&b));
    let sa = ScoredModel::new(&ma, Sequences::single(&a, 2).unwrap()).unwrap();
    let sb = ScoredModel::new(&mb, Sequences::single(&b, 2).unwrap()).unwrap();
    assert_eq!(sa.distance(&sa).unwrap(), 0.0);
    let dab = sa.distance(&sb).unwrap();
    assert!((dab - sb.distance(&sa).unwrap()).abs() < 1e-12, "symmetric");
    assert!(dab > 1.0, "different motions are far apart: {dab}");
    // A second exemplar of the same motion (shifted phase) is much closer.
    let a2 = wave(140, 2, 0.05);
    let ma2 = train(&a2);
    let sa2 = ScoredModel::new(&ma2, Sequences::single(&a2, 2).unwrap()).unwrap();
    assert!(sa.distance(&sa2).unwrap() < 0.2 * dab);
}
#[test]
fn continuation_and_expected_remaining_follow_the_chain() {
    let mut m = GaussianHmm::new(2, 1, Covariance::Diagonal, Topology::LeftToRight).unwrap();
    m.set_startprob(&[1.0, 0.0]).unwrap();
    m.set_transmat(&[0.5, 0.5, 0.0, 1.0]).unwrap();
    m.set_means(&[0.0, 10.0]).unwrap();
    m.set_covars(&[1.0, 1.0]).unwrap();
    // From state 0: p = (.5, .5), (.25, .75), (.125, .875).
    let c = m.continuation(&[1.0, 0.0], 3).unwrap();
    assert_eq!(c, vec![5.0, 7.5, 8.75]);
    // State 0 lasts 2 frames; the absorbing state lasts the average transient duration (2).
    assert_eq!(m.expected_remaining(&[1.0, 0.0]).unwrap(), Some(4.0));
    assert_eq!(m.expected_remaining(&[0.5, 0.5]).unwrap(), Some(3.0));
    assert!(m.continuation(&[1.0], 3).is_err());
    assert!(m.continuation(&[0.7, 0.7], 3).is_err());
    let mut e = GaussianHmm::new(2, 1, Covariance::Diagonal, Topology::Ergodic).unwrap();
    e.set_transmat(&[0.5, 0.5, 0.5, 0.5]).unwrap();
    assert_eq!(e.expected_remaining(&[1.0, 0.0]).unwrap(), None);
}
