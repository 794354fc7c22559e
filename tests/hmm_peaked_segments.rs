//! Transition counts on real, peaked segments: every 90-frame window of the 15 fixture clips'
//! features (60 Hz, D = 36), encoded as the tree does (K = 8, left-to-right, time-partition means,
//! tight variances), trains the same transition matrix on a sparse chain (the zeros kept exactly)
//! as on the same chain made dense with 1e-300 in place of the zeros (another code path).
//!
//! Regression: the sparse log-space fallback dropped ξ terms whose forward factor alone was below
//! e^-700, although with densities the backward factor (log b > 0 per frame) makes up for it. The
//! Python peer comparison found it on one such segment (history 5e-3 off hmmlearn's).

use mneme::hmm::{Covariance, GaussianHmm, GaussianPrior, ParamSet, Sequences, Tolerance, Topology, TrainConfig};
use mneme::kinematics::{FeatureExtractor, FeatureSpec, bundled_humanoid};

#[test]
fn sparse_and_dense_chains_count_the_same_transitions_on_real_segments() {
    let model = bundled_humanoid().unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let names: Vec<&str> = mneme::kinematics::FIXTURE_CLIP_NAMES.to_vec();
    let mut rows: Vec<Vec<f64>> = Vec::new();
    for c in mneme::fixture_clips(&model, &names).unwrap() {
        let clip = c.clip.resample(&model, 60.0).unwrap();
        rows.extend(FeatureExtractor::extract_all(&model, &spec, &clip.times, &clip.poses).unwrap());
    }
    let (k, d, t) = (8usize, spec.dim(), 90usize);
    let mut trans = vec![0.0; k * k];
    for i in 0..k {
        trans[i * k + i] = if i + 1 < k { 0.8 } else { 1.0 };
        if i + 1 < k {
            trans[i * k + i + 1] = 0.2;
        }
    }
    let mut start = vec![0.0; k];
    start[0] = 1.0;
    let dense = |v: &[f64]| v.iter().map(|&a| if a == 0.0 { 1e-300 } else { a }).collect::<Vec<f64>>();
    let config = TrainConfig {
        max_iter: 1,
        tolerance: Tolerance::Absolute(f64::NEG_INFINITY),
        initialize: ParamSet::NONE,
        parallel: false,
        ..TrainConfig::default()
    };
    let (mut windows, mut worst) = (0, 0.0f64);
    for at in (0..rows.len() - t).step_by(15) {
        let x: Vec<f64> = rows[at..at + t].iter().flatten().copied().collect();
        let seqs = Sequences::single(&x, d).unwrap();
        let mut means = vec![0.0; k * d];
        let mut var = vec![0.0; d];
        for (i, row) in x.chunks_exact(d).enumerate() {
            let s = i * k / t;
            for j in 0..d {
                means[s * d + j] += row[j] / (t / k) as f64;
            }
        }
        let mean: Vec<f64> = (0..d).map(|j| x.chunks_exact(d).map(|r| r[j]).sum::<f64>() / t as f64).collect();
        for row in x.chunks_exact(d) {
            for j in 0..d {
                var[j] += (row[j] - mean[j]).powi(2) / t as f64;
            }
        }
        let covars: Vec<f64> = (0..k).flat_map(|_| var.iter().map(|v| v + 1e-3)).collect();
        let fit = |trans: &[f64], start: &[f64]| {
            let mut m = GaussianHmm::new(k, d, Covariance::Diagonal, Topology::Ergodic).unwrap();
            m.set_startprob(start).unwrap();
            m.set_transmat(trans).unwrap();
            m.set_means(&means).unwrap();
            m.set_covars(&covars).unwrap();
            m.fit(&seqs, &config, &GaussianPrior::hmmlearn()).unwrap();
            m
        };
        let a = fit(&trans, &start);
        let b = fit(&dense(&trans), &dense(&start));
        for (p, q) in a.transmat().iter().zip(b.transmat()) {
            worst = worst.max((p - q).abs());
        }
        windows += 1;
    }
    eprintln!("{windows} windows: largest transition difference sparse vs dense {worst:.1e}");
    assert!(windows > 100);
    assert!(worst < 1e-8, "sparse and dense chains disagree by {worst}");
}
