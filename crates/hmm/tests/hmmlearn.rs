#![allow(clippy::needless_range_loop)]
//! Cross-check against hmmlearn 0.3.3 on real motion features (fixtures/reference/hmmlearn_fits.json,
//! produced by scripts/hmmlearn_reference.py): from the same initial parameters, per-iteration
//! log-likelihoods, final parameters, Viterbi paths and scores agree to 1e-8 relative.

use mneme_hmm::{
    CategoricalHmm, Covariance, GaussianHmm, GaussianPrior, ParamSet, Sequences, SymbolSequences, Tolerance, Topology,
    TrainConfig,
};
use serde_json::Value;

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect()
}

/// Largest elementwise relative difference (relative to the larger magnitude, with a floor of
/// 1e-12 of the array's largest entry so that exact zeros compare as zeros).
fn max_rel(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / x.abs().max(y.abs()).max(1e-12 * scale).max(f64::MIN_POSITIVE))
        .fold(0.0, f64::max)
}

fn config(iterations: usize) -> TrainConfig {
    TrainConfig {
        max_iter: iterations,
        tolerance: Tolerance::Absolute(f64::NEG_INFINITY),
        initialize: ParamSet::NONE,
        ..TrainConfig::default()
    }
}

fn cases() -> Vec<Value> {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/reference/hmmlearn_fits.json");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    doc["cases"].as_array().unwrap().clone()
}

const TOL: f64 = 1e-8;

#[test]
fn gaussian_fits_match_hmmlearn() {
    for case in cases().iter().filter(|c| c.get("means").is_some()) {
        let name = case["name"].as_str().unwrap();
        let lengths = usizes(&case["lengths"]);
        let dim = case["dim"].as_u64().unwrap() as usize;
        let data = floats(&case["data"]);
        let seqs = Sequences::new(&data, dim, &lengths).unwrap();
        let init = &case["init"];
        let start = floats(&init["startprob"]);
        let k = start.len();
        let cov = if case["covariance_type"] == "full" { Covariance::Full } else { Covariance::Diagonal };
        let topology = if start[1..].iter().all(|&p| p == 0.0) { Topology::LeftToRight } else { Topology::Ergodic };
        let mut model = GaussianHmm::new(k, dim, cov, topology).unwrap();
        model.set_startprob(&start).unwrap();
        model.set_transmat(&floats(&init["transmat"])).unwrap();
        model.set_means(&floats(&init["means"])).unwrap();
        model.set_covars(&floats(&init["covars"])).unwrap();
        let history = floats(&case["history"]);
        let report = model.fit(&seqs, &config(history.len()), &GaussianPrior::hmmlearn()).unwrap();
        let errs = [
            ("history", max_rel(&report.history, &history)),
            ("startprob", max_rel(model.startprob(), &floats(&case["startprob"]))),
            ("transmat", max_rel(model.transmat(), &floats(&case["transmat"]))),
            ("means", max_rel(model.means(), &floats(&case["means"]))),
            ("covars", max_rel(model.covars(), &floats(&case["covars"]))),
        ];
        eprintln!("{name}: {}", errs.iter().map(|(n, e)| format!("{n} {e:.1e}")).collect::<Vec<_>>().join(", "));
        for (what, e) in errs {
            assert!(e < TOL, "{name}: {what} differs from hmmlearn by {e:e} (relative)");
        }
        // Zeros of the topology stay exactly zero.
        for (a, b) in model.transmat().iter().zip(floats(&init["transmat"])) {
            if b == 0.0 {
                assert_eq!(*a, 0.0);
            }
        }
        let (logprob, path) = model.decode(&seqs).unwrap();
        assert_eq!(path, usizes(&case["viterbi_path"]), "{name}: Viterbi path");
        assert!(
            max_rel(&[logprob], &[case["viterbi_logprob"].as_f64().unwrap()]) < TOL,
            "{name}: Viterbi log-probability"
        );
        let score = model.score(&seqs).unwrap();
        assert!(max_rel(&[score], &[case["score"].as_f64().unwrap()]) < TOL, "{name}: score {score}");
        let (_, post) = model.score_samples(&seqs).unwrap();
        let head = floats(&case["posteriors_head"]);
        assert!(max_rel(&post[..head.len()], &head) < 1e-6, "{name}: posteriors");
    }
}

#[test]
fn categorical_fit_matches_hmmlearn() {
    let case = cases().into_iter().find(|c| c["name"] == "categorical").unwrap();
    let lengths = usizes(&case["lengths"]);
    let symbols: Vec<usize> = floats(&case["data"]).iter().map(|v| *v as usize).collect();
    let seqs = SymbolSequences::new(&symbols, &lengths).unwrap();
    let init = &case["init"];
    let start = floats(&init["startprob"]);
    let m = case["n_symbols"].as_u64().unwrap() as usize;
    let mut model = CategoricalHmm::new(start.len(), m, Topology::Ergodic).unwrap();
    model.set_startprob(&start).unwrap();
    model.set_transmat(&floats(&init["transmat"])).unwrap();
    model.set_emissionprob(&floats(&init["emissionprob"])).unwrap();
    let history = floats(&case["history"]);
    let report = model.fit(&seqs, &config(history.len()), 1.0).unwrap();
    let errs = [
        ("history", max_rel(&report.history, &history)),
        ("startprob", max_rel(model.startprob(), &floats(&case["startprob"]))),
        ("transmat", max_rel(model.transmat(), &floats(&case["transmat"]))),
        ("emissionprob", max_rel(model.emissionprob(), &floats(&case["emissionprob"]))),
    ];
    eprintln!("categorical: {}", errs.iter().map(|(n, e)| format!("{n} {e:.1e}")).collect::<Vec<_>>().join(", "));
    for (what, e) in errs {
        assert!(e < TOL, "categorical: {what} differs by {e:e}");
    }
    let (logprob, path) = model.decode(&seqs).unwrap();
    assert_eq!(path, usizes(&case["viterbi_path"]));
    assert!(max_rel(&[logprob], &[case["viterbi_logprob"].as_f64().unwrap()]) < TOL);
}
