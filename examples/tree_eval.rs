//! Pre-segmented protocol (Kulić and Nakamura, EpiRob 2008) on the fixture clips: exemplars of all 15
//! motion types (time-warped, noisy instances from the stream builder) presented in random order to
//! the incremental tree, with and without consolidation; leaf purity, NMI, ARI, per-type false
//! negatives, depth, and recognition of held-out exemplars.
//!
//! Usage: tree_eval [per_type] [seed] [key=value tree overrides...]; with `DUMP=1` in the environment
//! it also prints every node with the motion types of the exemplars it holds.

use mneme::eval::{StreamConfig, build_stream, cluster_scores};
use mneme::kinematics::{FeatureSpec, bundled_humanoid};
use mneme::segment::{Scaling, Standardizer};
use mneme::tree::{PrimitiveTree, TreeConfig};
use rand::SeedableRng;
use rand::seq::SliceRandom;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let per_type: usize = args.first().and_then(|s| s.parse().ok()).unwrap_or(6);
    let seed: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let rate = 30.0;
    let mut config = TreeConfig { rate, ..TreeConfig::default() };
    let mut every = 10usize;
    for a in args.iter().skip(2) {
        let (k, v) = a.split_once('=').unwrap();
        let x: f64 = v.parse().unwrap();
        match k {
            "k" => config.cutoff_k = x,
            "tf" => config.threshold_factor = x,
            "mf" => config.merge_factor = x,
            "every" => every = x as usize,
            "minvar" => config.min_variance = x,
            "sd" => config.state_duration = x,
            _ => panic!("unknown {k}"),
        }
    }
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &mneme::FIXTURE_CLIP_NAMES).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let make = |k: usize, s: u64| {
        let c = StreamConfig { rate, warp: 0.15, noise: 0.01, seed: s, ..Default::default() };
        build_stream(&model, &clips, &[k], &spec, &c).unwrap().features
    };
    let mut items: Vec<(usize, Vec<Vec<f64>>)> = Vec::new();
    for k in 0..clips.len() {
        for r in 0..per_type {
            items.push((k, make(k, seed * 1000 + (k * 50 + r) as u64)));
        }
    }
    let held_out: Vec<(usize, Vec<Vec<f64>>)> = (0..clips.len())
        .flat_map(|k| (0..2).map(move |r| (k, r)))
        .map(|(k, r)| (k, make(k, 777_000 + (k * 10 + r) as u64)))
        .collect();
    let dim = spec.dim();
    let st = Standardizer::fit(items.iter().flat_map(|(_, f)| f.iter().map(|r| r.as_slice())), dim, Scaling::default());
    let flat = |f: &Vec<Vec<f64>>| {
        let mut out = vec![0.0; f.len() * dim];
        for (row, o) in f.iter().zip(out.chunks_exact_mut(dim)) {
            st.apply(row, o);
        }
        out
    };
    let mut order: Vec<usize> = (0..items.len()).collect();
    order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    for consolidate in [false, true] {
        let started = std::time::Instant::now();
        let mut tree = PrimitiveTree::new(dim, config.clone()).unwrap();
        let mut ids = Vec::new();
        for (n, &i) in order.iter().enumerate() {
            let ins = tree.insert(&flat(&items[i].1)).unwrap();
            ids.push((ins.exemplar, items[i].0));
            if consolidate && (n + 1) % every == 0 {
                tree.consolidate().unwrap();
            }
        }
        if consolidate {
            tree.consolidate().unwrap();
        }
        let truth: Vec<usize> = ids.iter().map(|x| x.1).collect();
        let pred: Vec<Option<u64>> =
            ids.iter().map(|(e, _)| tree.node_of(*e).filter(|n| tree.is_primitive(*n))).collect();
        let s = cluster_scores(&truth, &pred);
        // Per-type false negatives: exemplars not in a leaf whose majority type is theirs.
        let mut majority = std::collections::BTreeMap::new();
        for leaf in tree.primitives() {
            let mut counts = vec![0usize; clips.len()];
            for (e, t) in &ids {
                if tree.node_of(*e) == Some(leaf) {
                    counts[*t] += 1;
                }
            }
            let best = (0..clips.len()).max_by_key(|&t| counts[t]).unwrap();
            majority.insert(leaf, best);
        }
        let mut fn_rate = Vec::new();
        for k in 0..clips.len() {
            let mine: Vec<_> = ids.iter().filter(|x| x.1 == k).collect();
            let wrong =
                mine.iter().filter(|(e, _)| tree.node_of(*e).and_then(|n| majority.get(&n)) != Some(&k)).count();
            fn_rate.push(wrong as f64 / mine.len() as f64);
        }
        if std::env::var("DUMP").is_ok() {
            for (id, node) in tree.nodes() {
                let mut counts = std::collections::BTreeMap::new();
                for (e, t) in &ids {
                    if tree.node_of(*e) == Some(*id) {
                        *counts.entry(mneme::FIXTURE_CLIP_NAMES[*t]).or_insert(0) += 1;
                    }
                }
                eprintln!(
                    "node {id} parent {:?} depth {} leaf {} children {:?} thr {:.2}: {:?}",
                    node.parent,
                    node.depth,
                    tree.is_primitive(*id),
                    node.children,
                    node.threshold,
                    counts
                );
            }
        }
        let depth = tree.nodes().values().map(|n| n.depth).max().unwrap();
        let mut correct = 0;
        for (k, f) in &held_out {
            if let Ok(p) = tree.recognize(&flat(f))
                && p.primitive.and_then(|n| majority.get(&n)) == Some(k)
            {
                correct += 1;
            }
        }
        println!(
            "consolidation {consolidate}: {} exemplars, {} leaves, depth {depth}: purity {:.3} NMI {:.3} ARI {:.3} matched {:.3}; mean FN {:.3}; held-out recognised {}/{}; {:.1} s",
            ids.len(),
            tree.primitives().len(),
            s.purity,
            s.nmi,
            s.ari,
            s.matched_accuracy,
            fn_rate.iter().sum::<f64>() / fn_rate.len() as f64,
            correct,
            held_out.len(),
            started.elapsed().as_secs_f64()
        );
        println!(
            "   FN per type: {}",
            mneme::FIXTURE_CLIP_NAMES
                .iter()
                .zip(&fn_rate)
                .map(|(n, r)| format!("{n} {r:.2}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
}
