//! Instruction-count probe of segment scoring: 200 scores of a 100 x 43 segment against a K=10
//! left-to-right model. Wall-clock benches are noisy on shared machines; run this under
//! `valgrind --tool=callgrind` for a repeatable count (benches/README.md).
use mneme::hmm::{Covariance, GaussianHmm, GaussianPrior, Sequences, Topology, TrainConfig};
fn main() {
    let d = 43;
    let x: Vec<f64> = (0..400 * d)
        .map(|i| ((i as f64) * 0.37).sin() * (1.0 + (i % d) as f64 * 0.1) + ((i / d) as f64 * 0.01))
        .collect();
    let mut m = GaussianHmm::new(10, d, Covariance::Diagonal, Topology::LeftToRight).unwrap();
    m.fit(&Sequences::single(&x[..100 * d], d).unwrap(), &TrainConfig::default(), &GaussianPrior::default()).unwrap();
    let probe = Sequences::single(&x[300 * d..], d).unwrap();
    let mut t = 0.0;
    for _ in 0..200 {
        t += m.score(&probe).unwrap();
    }
    println!("{t}");
}
