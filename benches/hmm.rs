//! Criterion benches of the HMM paths that run per segment or per frame: scoring one 100-frame,
//! 43-dimensional segment against one model (target < 20 µs), one incremental filter step, and a
//! Viterbi pass over the same segment; and decoding a long sequence with an ergodic model (issue
//! 3's Viterbi case, T = 12000, K = 10). Data: real features of the bundled clips (36 channels plus
//! 7 velocity channels).

use criterion::{Criterion, criterion_group, criterion_main};
use mneme::eval::{StreamConfig, build_stream, shuffled_order};
use mneme::hmm::{Covariance, GaussianHmm, GaussianPrior, Sequences, Topology, TrainConfig};
use mneme::kinematics::{FeatureSpec, bundled_humanoid};
use std::hint::black_box;

fn real_frames() -> (Vec<f64>, usize) {
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &["walk", "punch", "kick", "jump"]).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let s =
        build_stream(&model, &clips, &shuffled_order(4, 2, 1), &spec, &StreamConfig { seed: 1, ..Default::default() })
            .unwrap();
    let mut out = Vec::new();
    for (t, row) in s.features.iter().enumerate() {
        out.extend_from_slice(row);
        let prev = &s.features[t.saturating_sub(1)];
        out.extend((8..15).map(|c| (row[c] - prev[c]) * 60.0));
    }
    (out, spec.dim() + 7)
}

fn segment_paths(c: &mut Criterion) {
    let (x, d) = real_frames();
    let seg = &x[..100 * d];
    let other = &x[300 * d..400 * d];
    for k in [10usize, 20] {
        let mut m = GaussianHmm::new(k, d, Covariance::Diagonal, Topology::LeftToRight).unwrap();
        m.fit(&Sequences::single(seg, d).unwrap(), &TrainConfig::default(), &GaussianPrior::default()).unwrap();
        let probe = Sequences::single(other, d).unwrap();
        c.bench_function(&format!("hmm/score_segment_100x{d}_k{k}"), |b| {
            b.iter(|| black_box(m.score(black_box(&probe)).unwrap()))
        });
        c.bench_function(&format!("hmm/viterbi_segment_100x{d}_k{k}"), |b| {
            b.iter(|| black_box(m.decode(black_box(&probe)).unwrap()))
        });
        let mut f = m.filter().unwrap();
        let mut i = 0;
        c.bench_function(&format!("hmm/filter_push_{d}_k{k}"), |b| {
            b.iter(|| {
                if i == 100 {
                    f.reset();
                    i = 0;
                }
                black_box(f.push(black_box(&other[i * d..(i + 1) * d])).unwrap());
                i += 1;
            })
        });
    }
}

/// Issue 3's Viterbi case: T = 12000 frames of real features (the stream repeated), K = 10
/// ergodic states trained on them for five iterations; what `benches/hmm_peer.py` compares with
/// hmmlearn's `decode`.
fn long_decode(c: &mut Criterion) {
    let (x, d) = real_frames();
    let x: Vec<f64> = x.iter().copied().cycle().take(12000 * d).collect();
    let seqs = Sequences::single(&x, d).unwrap();
    let mut m = GaussianHmm::new(10, d, Covariance::Diagonal, Topology::Ergodic).unwrap();
    let config = TrainConfig { max_iter: 5, ..TrainConfig::default() };
    m.fit(&seqs, &config, &GaussianPrior::default()).unwrap();
    let mut g = c.benchmark_group("hmm");
    g.sample_size(30);
    g.bench_function(format!("decode_ergodic_12000x{d}_k10"), |b| {
        b.iter(|| black_box(m.decode(black_box(&seqs)).unwrap()))
    });
    g.finish();
}

criterion_group!(benches, segment_paths, long_decode);
criterion_main!(benches);
