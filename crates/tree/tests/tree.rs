//! The clustering tree on real clips (pre-segmented exemplars) and on bad input; determinism, serde
//! round trip, memory caps and early recognition.

use mneme_eval::{StreamConfig, build_stream, cluster_scores};
use mneme_kinematics::{Clip, FeatureSpec, bundled_humanoid};
use mneme_tree::{EarlyRecognizer, PrimitiveTree, TreeConfig, TreeError, TreeEvent};

const TYPES: [&str; 4] = ["walk", "punch", "jump", "cartwheel"];

/// Exemplars of four motion types (time-warped, noisy renditions), standardised per channel with one
/// map for all, in a fixed interleaved order; returns (type, frames).
fn exemplars(per_type: usize, seed: u64) -> (Vec<(usize, Vec<f64>)>, usize) {
    let model = bundled_humanoid().unwrap();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/motions");
    let clips: Vec<mneme_eval::LabeledClip> = TYPES
        .iter()
        .map(|n| mneme_eval::LabeledClip {
            label: n.to_string(),
            clip: Clip::load_deepmimic(&model, dir.join(format!("humanoid3d_{n}.txt"))).unwrap(),
        })
        .collect();
    let spec = FeatureSpec::heading_invariant(&model);
    let dim = spec.dim();
    let mut raw = Vec::new();
    for r in 0..per_type {
        for k in 0..TYPES.len() {
            let c = StreamConfig {
                rate: 30.0,
                warp: 0.15,
                noise: 0.01,
                seed: seed * 100 + (r * 7 + k) as u64,
                ..Default::default()
            };
            raw.push((k, build_stream(&model, &clips, &[k], &spec, &c).unwrap().features));
        }
    }
    let all: Vec<&Vec<f64>> = raw.iter().flat_map(|(_, f)| f.iter()).collect();
    let n = all.len() as f64;
    let mean: Vec<f64> = (0..dim).map(|c| all.iter().map(|r| r[c]).sum::<f64>() / n).collect();
    let sd: Vec<f64> =
        (0..dim).map(|c| (all.iter().map(|r| (r[c] - mean[c]).powi(2)).sum::<f64>() / n).sqrt().max(0.05)).collect();
    let out = raw
        .into_iter()
        .map(|(k, f)| {
            (k, f.iter().flat_map(|r| (0..dim).map(|c| (r[c] - mean[c]) / sd[c]).collect::<Vec<_>>()).collect())
        })
        .collect();
    (out, dim)
}

/// Leaf purity by the eval crate's metric (exemplars outside leaves count as impure) and the
/// number of leaves.
fn leaf_purity(tree: &PrimitiveTree, ids: &[(u64, usize)]) -> (f64, usize) {
    let truth: Vec<usize> = ids.iter().map(|x| x.1).collect();
    let pred: Vec<Option<u64>> = ids.iter().map(|(e, _)| tree.node_of(*e).filter(|n| tree.is_primitive(*n))).collect();
    (cluster_scores(&truth, &pred).purity, tree.primitives().len())
}

#[test]
fn clusters_real_motion_types_into_pure_leaves() {
    let (items, dim) = exemplars(5, 1);
    let mut tree = PrimitiveTree::new(dim, TreeConfig { rate: 30.0, ..TreeConfig::default() }).unwrap();
    let mut ids = Vec::new();
    let mut created = 0;
    for (n, (k, f)) in items.iter().enumerate() {
        let ins = tree.insert(f).unwrap();
        created += ins.events.iter().filter(|e| matches!(e, TreeEvent::NodeCreated { .. })).count();
        ids.push((ins.exemplar, *k));
        if (n + 1) % 10 == 0 {
            tree.consolidate().unwrap();
        }
    }
    tree.consolidate().unwrap();
    let (purity, leaves) = leaf_purity(&tree, &ids);
    eprintln!("{leaves} leaves, {created} nodes created, purity {purity:.2}, counters {:?}", tree.counters());
    assert!(purity >= 0.8, "purity {purity}");
    assert!((3..=8).contains(&leaves), "{leaves} leaves for 4 types");
    // Every type is recognised from a fresh rendition.
    let (fresh, _) = exemplars(1, 9);
    let mut right = 0;
    for (k, f) in &fresh {
        let p = tree.recognize(f).unwrap();
        let leaf = p.primitive.expect("reaches a leaf");
        let mut counts = [0usize; 4];
        for (e, t) in &ids {
            if tree.node_of(*e) == Some(leaf) {
                counts[*t] += 1;
            }
        }
        if (0..4).max_by_key(|&t| counts[t]) == Some(*k) {
            right += 1;
        }
        assert_eq!(p.path.len(), p.distances.len());
    }
    assert!(right >= 3, "{right} of 4 fresh exemplars recognised");
}

#[test]
fn deterministic_and_serde_round_trip_is_exact() {
    let (items, dim) = exemplars(3, 2);
    let build = || {
        let mut t = PrimitiveTree::new(dim, TreeConfig { rate: 30.0, ..TreeConfig::default() }).unwrap();
        for (_, f) in &items {
            t.insert(f).unwrap();
        }
        t.consolidate().unwrap();
        t
    };
    let a = build();
    let b = build();
    let ja = serde_json::to_string(&a).unwrap();
    assert_eq!(ja, serde_json::to_string(&b).unwrap(), "same input, same tree");
    let back: PrimitiveTree = serde_json::from_str(&ja).unwrap();
    assert_eq!(serde_json::to_string(&back).unwrap(), ja);
    // The restored tree behaves identically.
    let (probe, _) = exemplars(1, 5);
    for (_, f) in &probe {
        assert_eq!(a.recognize(f).unwrap(), back.recognize(f).unwrap());
    }
}

#[test]
fn the_rehearsal_cache_changes_no_result() {
    // One tree keeps its rehearsal cache across consolidations; the other is restored from serde
    // (which drops the cache) before each one, so every distance is computed afresh.
    let (items, dim) = exemplars(4, 3);
    let config = TreeConfig { rate: 30.0, ..TreeConfig::default() };
    let mut warm = PrimitiveTree::new(dim, config.clone()).unwrap();
    let mut cold = PrimitiveTree::new(dim, config).unwrap();
    for (n, (_, f)) in items.iter().enumerate() {
        warm.insert(f).unwrap();
        cold.insert(f).unwrap();
        if (n + 1) % 4 == 0 {
            warm.consolidate().unwrap();
            cold = serde_json::from_str(&serde_json::to_string(&cold).unwrap()).unwrap();
            cold.consolidate().unwrap();
        }
    }
    assert!(warm.counters().consolidations >= 3);
    assert_eq!(serde_json::to_string(&warm).unwrap(), serde_json::to_string(&cold).unwrap());
}

#[test]
fn two_motions_in_one_loose_leaf_divide_and_lone_groups_in_inner_nodes_form_leaves() {
    // Every exemplar of four types, in the type-interleaved order; after consolidation no leaf may
    // mix types, and no exemplar may be left in an internal node when it has two peers of its type
    // there (a tight group of the configured minimum).
    let (items, dim) = exemplars(6, 4);
    let mut tree = PrimitiveTree::new(dim, TreeConfig { rate: 30.0, ..TreeConfig::default() }).unwrap();
    let mut ids = Vec::new();
    for (n, (k, f)) in items.iter().enumerate() {
        ids.push((tree.insert(f).unwrap().exemplar, *k));
        if (n + 1) % 10 == 0 {
            tree.consolidate().unwrap();
        }
    }
    tree.consolidate().unwrap();
    for leaf in tree.primitives() {
        let types: std::collections::BTreeSet<usize> =
            ids.iter().filter(|(e, _)| tree.node_of(*e) == Some(leaf)).map(|x| x.1).collect();
        assert!(types.len() <= 1, "leaf {leaf} mixes types {types:?}");
    }
    for (id, node) in tree.nodes() {
        if tree.is_primitive(*id) {
            continue;
        }
        let mut per_type = [0usize; 4];
        for (e, t) in &ids {
            if tree.node_of(*e) == Some(*id) {
                per_type[*t] += 1;
            }
        }
        assert!(per_type.iter().all(|&c| c < 3), "internal node {id} (depth {}) holds {per_type:?}", node.depth);
    }
    let (purity, leaves) = leaf_purity(&tree, &ids);
    assert!(purity >= 0.9, "purity {purity} with {leaves} leaves");
}

#[test]
fn bad_segments_are_rejected_without_touching_the_tree() {
    let (items, dim) = exemplars(2, 3);
    let mut tree = PrimitiveTree::new(dim, TreeConfig { rate: 30.0, ..TreeConfig::default() }).unwrap();
    for (_, f) in &items {
        tree.insert(f).unwrap();
    }
    let before = serde_json::to_string(&tree).unwrap();
    let mut nan = items[0].1.clone();
    nan[5] = f64::NAN;
    assert!(matches!(tree.insert(&nan), Err(TreeError::Segment(_))));
    assert!(matches!(tree.insert(&items[0].1[..dim * 3]), Err(TreeError::Segment(_))), "too short");
    assert!(matches!(tree.insert(&items[0].1[..dim * 20 + 1]), Err(TreeError::Segment(_))), "ragged");
    assert!(tree.recognize(&nan).is_err());
    let after: PrimitiveTree = serde_json::from_str(&before).unwrap();
    assert_eq!(tree.counters().rejected, 3);
    assert_eq!(tree.exemplars().len(), after.exemplars().len());
    assert_eq!(serde_json::to_string(tree.nodes()).unwrap(), serde_json::to_string(after.nodes()).unwrap());
}

#[test]
fn memory_caps_hold_and_are_counted() {
    let (items, dim) = exemplars(6, 4);
    let config = TreeConfig { rate: 30.0, max_exemplars_per_node: 4, max_total_frames: 900, ..TreeConfig::default() };
    let mut tree = PrimitiveTree::new(dim, config).unwrap();
    let mut dropped = 0;
    for (_, f) in &items {
        let ins = tree.insert(f).unwrap();
        dropped += ins.events.iter().filter(|e| matches!(e, TreeEvent::ExemplarDropped { .. })).count();
        assert!(tree.stored_frames() <= 900);
        assert!(tree.nodes().values().all(|n| n.exemplars.len() <= 4));
    }
    let c = tree.counters();
    assert!(c.dropped_exemplars > 0 && c.dropped_exemplars as usize == dropped);
    assert_eq!(c.inserted as usize, items.len());
    assert_eq!(tree.exemplars().len() + dropped, items.len());
}

#[test]
fn early_recognition_sharpens_as_frames_arrive() {
    let (items, dim) = exemplars(5, 6);
    let mut tree = PrimitiveTree::new(dim, TreeConfig { rate: 30.0, ..TreeConfig::default() }).unwrap();
    for (_, f) in &items {
        tree.insert(f).unwrap();
    }
    tree.consolidate().unwrap();
    let (fresh, _) = exemplars(1, 11);
    let (_, f) = &fresh[2]; // a jump
    let full = tree.recognize(f).unwrap().primitive.unwrap();
    let mut early = EarlyRecognizer::new(&tree).unwrap();
    let mut top = Vec::new();
    for row in f.chunks_exact(dim) {
        let r = early.push(row).unwrap();
        top.push((r[0].primitive, r[0].probability));
    }
    let last = top.last().unwrap();
    assert_eq!(last.0, full, "the forward ranking ends where the descent does");
    let half = top[top.len() / 2];
    assert!(last.1 >= half.1 - 1e-9 || half.0 != full, "confidence does not drop once right: {half:?} -> {last:?}");
    assert!(early.push(&vec![0.0; dim - 1]).is_err());
}
