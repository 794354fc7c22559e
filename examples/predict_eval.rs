//! Early recognition and prediction protocol of seed 003 (Luo and Berenson) on the fixture clips:
//! motion types with repetitions (each a single cycle, time-warped and with feature noise) presented
//! on-line one by one in shuffled order; every method sees 20-60 % of each trajectory, names a class
//! and predicts the rest, then learns from the whole trajectory. Prints a markdown table of
//! precision / recall of early recognition and mean DTW of the prediction, per method and fraction.
//!
//! Usage: predict_eval [repetitions] [seed] [gmm_threshold]

use mneme::eval::{StreamConfig, build_stream};
use mneme::kinematics::{FeatureSpec, bundled_humanoid};
use mneme::learner::early_eval::{EarlyMethod, LabeledTrajectory, early_protocol};
use mneme::learner::{LearnerConfig, LibraryConfig, LibraryPrior};
use rand::SeedableRng;
use rand::seq::SliceRandom;

const TYPES: [&str; 8] = ["walk", "run", "jump", "punch", "kick", "spinkick", "backflip", "cartwheel"];

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let reps: usize = args.first().and_then(|s| s.parse().ok()).unwrap_or(6);
    let seed: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let threshold: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(-60.0);
    let rate = 30.0;
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &TYPES).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let dim = spec.dim();
    let mut order: Vec<(usize, usize)> = (0..TYPES.len()).flat_map(|k| (0..reps).map(move |r| (k, r))).collect();
    order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    let trajectories: Vec<LabeledTrajectory> = order
        .iter()
        .enumerate()
        .map(|(i, &(k, _))| {
            let config = StreamConfig {
                rate,
                warp: 0.15,
                noise: 0.01,
                min_cycles: 1,
                max_cycles: 1,
                seed: seed * 1000 + i as u64,
                ..Default::default()
            };
            let s = build_stream(&model, &clips, &[k], &spec, &config).unwrap();
            LabeledTrajectory { label: k, frames: s.features.into_iter().flatten().collect() }
        })
        .collect();
    let lengths: Vec<usize> = trajectories.iter().map(|t| t.frames.len() / dim).collect();
    eprintln!(
        "{} trajectories of {} types, {}-{} frames at {rate} Hz, {dim} channels",
        trajectories.len(),
        TYPES.len(),
        lengths.iter().min().unwrap(),
        lengths.iter().max().unwrap()
    );
    // Coarse channels of the two-layer library: the root (height, up, velocity, yaw rate) and the
    // rotation vectors of the limb roots (shoulders, hips): the body-level motion.
    let coarse: Vec<usize> = spec
        .names
        .iter()
        .enumerate()
        .filter(|(_, n)| n.starts_with("root") || n.contains("shoulder") || n.contains("hip"))
        .map(|(i, _)| i)
        .collect();
    let gmm = |prior| LibraryConfig { prior, threshold, rate, seed, ..LibraryConfig::default() };
    let two = |prior| EarlyMethod::TwoLayerGmm {
        coarse: coarse.clone(),
        coarse_config: gmm(prior),
        full_config: LibraryConfig { threshold: threshold * 2.0, ..gmm(prior) },
    };
    let methods = vec![
        EarlyMethod::Tree { config: Box::new(LearnerConfig::at_rate(rate)), novelty: f64::INFINITY },
        EarlyMethod::Tree { config: Box::new(LearnerConfig::at_rate(rate)), novelty: 25.0 },
        EarlyMethod::Gmm(gmm(LibraryPrior::Ratio)),
        two(LibraryPrior::Ratio),
        two(LibraryPrior::Uniform),
        two(LibraryPrior::None),
        EarlyMethod::ConstantVelocity,
    ];
    let fractions = [0.2, 0.3, 0.4, 0.5, 0.6];
    let started = std::time::Instant::now();
    let scores = early_protocol(&trajectories, dim, rate, 10.0, &fractions, &methods).unwrap();
    eprintln!("protocol: {:.1} s", started.elapsed().as_secs_f64());
    println!("| method | classes | {} |", fractions.map(|f| format!("{:.0} % P / R / DTW", 100.0 * f)).join(" | "));
    println!("|---|---|{}", "---|".repeat(fractions.len()));
    for m in &scores {
        let cells: Vec<String> = m
            .fractions
            .iter()
            .map(|f| {
                if m.method == "constant velocity" {
                    format!("- / - / {:.3}", f.dtw)
                } else {
                    format!("{:.2} / {:.2} / {:.3} ({})", f.precision, f.recall, f.dtw, f.predicted)
                }
            })
            .collect();
        println!("| {} | {} | {} |", m.method, m.classes, cells.join(" | "));
    }
}
