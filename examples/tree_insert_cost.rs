//! Tree insertion cost against the number of primitives (bench report): synthetic segments of
//! `n` well-separated motion types (distinct sinusoid mixtures over 36 channels, 2-s segments at
//! 30 Hz, so that the learner's tree sees what it sees at any capture rate), three exemplars each
//! to form the leaves, then the mean time of inserting one more exemplar of a known type.
//!
//! Usage: tree_insert_cost [sizes...] (default 10 30 100 300)

use mneme::tree::{PrimitiveTree, TreeConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn segment(kind: u64, variant: u64, dim: usize) -> Vec<f64> {
    let mut shape = ChaCha8Rng::seed_from_u64(kind);
    let f: f64 = shape.random_range(0.5..3.0);
    let amp: Vec<f64> = (0..dim).map(|_| shape.random_range(-2.0..2.0)).collect();
    let phase: Vec<f64> = (0..dim).map(|_| shape.random_range(0.0..6.3)).collect();
    let mut noise = ChaCha8Rng::seed_from_u64(kind * 1000 + variant);
    let len = 60;
    (0..len)
        .flat_map(|t| {
            let x = t as f64 / 30.0;
            (0..dim)
                .map(|c| {
                    amp[c] * (std::f64::consts::TAU * f * x + phase[c]).sin() + 0.05 * noise.random_range(-1.0..1.0)
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

fn main() {
    let sizes: Vec<usize> = {
        let a: Vec<usize> = std::env::args().skip(1).filter_map(|s| s.parse().ok()).collect();
        if a.is_empty() { vec![10, 30, 100, 300] } else { a }
    };
    let dim = 36;
    println!("| primitives | leaves formed | depth | build (s) | insert one exemplar (ms) |");
    println!("|---|---|---|---|---|");
    for n in sizes {
        let mut tree = PrimitiveTree::new(dim, TreeConfig { rate: 30.0, ..TreeConfig::default() }).unwrap();
        let t = std::time::Instant::now();
        for v in 0..3 {
            for k in 0..n as u64 {
                tree.insert(&segment(k, v, dim)).unwrap();
            }
        }
        let build = t.elapsed().as_secs_f64();
        let probes = 20;
        let t = std::time::Instant::now();
        for i in 0..probes {
            tree.insert(&segment((i * 7 % n) as u64, 100 + i as u64, dim)).unwrap();
        }
        let per = t.elapsed().as_secs_f64() * 1e3 / probes as f64;
        println!(
            "| {n} | {} | {} | {build:.1} | {per:.1} |",
            tree.primitives().len(),
            tree.nodes().values().map(|x| x.depth).max().unwrap_or(0)
        );
    }
}
