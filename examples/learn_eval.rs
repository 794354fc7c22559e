//! Continuous protocol (Kulić, ICRA 2008) on the fixture clips: one stream of all 15 clips (two
//! shuffled passes) presented for several epochs to the on-line learner. Per epoch: boundary F1 of
//! the closed segments, Hungarian-matched frame accuracy and NMI of the frame labels (under the
//! memory at the end of that epoch), leaves vs true types, and the total-variation distance of the
//! learned transition probabilities (primitives mapped to their majority type) to the true ones.
//!
//! Usage: learn_eval [epochs] [seed] [rate] [verify]

use std::collections::BTreeMap;

use mneme::eval::{Detection, StreamConfig, build_stream, cluster_scores, count_boundaries, shuffled_order};
use mneme::kinematics::{FeatureSpec, bundled_humanoid};
use mneme::learner::{Learner, LearnerConfig, LearnerEvent};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let epochs: usize = args.first().and_then(|s| s.parse().ok()).unwrap_or(3);
    let seed: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let rate: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(30.0);
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &mneme::FIXTURE_CLIP_NAMES).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let config = StreamConfig { rate, warp: 0.1, noise: 0.01, max_cycles: 2, seed, ..Default::default() };
    let stream = build_stream(&model, &clips, &shuffled_order(clips.len(), 2, seed), &spec, &config).unwrap();
    let n_types = stream.label_names.len();
    // True transition frequencies between types.
    let mut true_counts = vec![vec![0.0; n_types]; n_types];
    for w in stream.segments.windows(2) {
        true_counts[w[0].label][w[1].label] += 1.0;
    }
    // A fourth argument `verify` lets the segmenter verify its switches (`verify_switches`).
    let config =
        LearnerConfig { verify_switches: args.get(3).is_some_and(|a| a == "verify"), ..LearnerConfig::at_rate(rate) };
    let mut learner = Learner::new(spec.dim(), stream.channels.clone(), config).unwrap();
    let started = std::time::Instant::now();
    println!(
        "stream: {} frames at {rate} Hz ({:.0} s), {} instances of {n_types} types",
        stream.len(),
        stream.len() as f64 / rate,
        stream.segments.len()
    );
    for epoch in 0..epochs {
        let t = std::time::Instant::now();
        let mut events = Vec::new();
        let mut starts = Vec::new();
        for f in &stream.features {
            learner.push(f, &mut events).unwrap();
            for e in events.drain(..) {
                if let LearnerEvent::SegmentClosed { segment, decided_at } = e
                    && segment.start > 0
                {
                    starts.push(Detection { frame: segment.start, decided_at });
                }
            }
        }
        learner.flush(&mut events).unwrap();
        for e in events.drain(..) {
            if let LearnerEvent::SegmentClosed { segment, decided_at } = e
                && segment.start > 0
            {
                starts.push(Detection { frame: segment.start, decided_at });
            }
        }
        let secs = t.elapsed().as_secs_f64();
        let memory = learner.memory();
        let b = count_boundaries(&stream.boundaries, &starts, rate, 0.5, stream.len()).scores(0.5);
        let labels = memory.frame_labels(epoch as u32, stream.len());
        let pred: Vec<Option<u64>> = labels.iter().map(|&l| (l >= 0).then_some(l as u64)).collect();
        let s = cluster_scores(&stream.labels, &pred);
        // Majority type of each primitive over this epoch's frames.
        let mut votes: BTreeMap<u64, Vec<usize>> = BTreeMap::new();
        for (l, &t) in labels.iter().zip(&stream.labels) {
            if *l >= 0 {
                votes.entry(*l as u64).or_insert_with(|| vec![0; n_types])[t] += 1;
            }
        }
        let majority: BTreeMap<u64, usize> =
            votes.iter().map(|(&p, v)| (p, (0..n_types).max_by_key(|&t| v[t]).unwrap())).collect();
        let mut learned = vec![vec![0.0; n_types]; n_types];
        for e in memory.graph.edges() {
            if let (Some(&a), Some(&b)) = (majority.get(&e.from), majority.get(&e.to))
                && a != b
            {
                learned[a][b] += e.count as f64;
            }
        }
        let mut tv = 0.0;
        let mut rows = 0;
        for a in 0..n_types {
            let (tt, lt): (f64, f64) = (true_counts[a].iter().sum(), learned[a].iter().sum());
            if tt > 0.0 {
                rows += 1;
                tv += if lt > 0.0 {
                    0.5 * (0..n_types).map(|b| (true_counts[a][b] / tt - learned[a][b] / lt).abs()).sum::<f64>()
                } else {
                    1.0
                };
            }
        }
        println!(
            "epoch {}: boundary P {:.2} R {:.2} F1 {:.2} (±0.5 s); frames: matched accuracy {:.2}, NMI {:.2}, unlabelled {:.0} %; {} leaves for {n_types} types (depth {}); graph TV {:.2}; {:.0}x real time",
            epoch + 1,
            b.precision,
            b.recall,
            b.f1,
            s.matched_accuracy,
            s.nmi,
            100.0 * labels.iter().filter(|&&l| l < 0).count() as f64 / labels.len() as f64,
            memory.tree.primitives().len(),
            memory.tree.nodes().values().map(|n| n.depth).max().unwrap_or(0),
            tv / rows as f64,
            stream.len() as f64 / rate / secs
        );
    }
    println!("total {:.1} s", started.elapsed().as_secs_f64());
}
