//! `mneme demo`: the main job on the bundled data.
//!
//! Today it runs everything that exists: it loads the bundled humanoid and the 15 DeepMimic clips,
//! builds a shuffled evaluation stream of all of them (time-warped, repeated, noisy) and writes it
//! with its ground truth, then tracks the stream's virtual markers with the on-line IK solver and
//! reports how well the body is recovered, segments the stream on-line (with and without the clips as
//! known primitives) and scores the boundaries, trains one HMM per motion on the first pass of the
//! stream to recognise the second pass, and finally takes the product's path: the stream's poses
//! become an MCAP recording, the learner replays it for two epochs as the daemon would, and the
//! result (segments, events, the humanoid with its primitives, the memory), a memory snapshot and an
//! HTML report are written; it prints the primitives and transitions it found. Last, ten primitives
//! generated from the learned motion graph are performed by the physics humanoid and written as a
//! playback MCAP.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use mneme_eval::{StreamConfig, build_stream, shuffled_order};
use mneme_kinematics::nalgebra::{Isometry3, Point3, Vector3};
use mneme_kinematics::{FeatureSpec, IkConfig, IkSolver, JointKind, MarkerSet, Pose};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Arguments of `mneme demo`.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Directory holding `motions/humanoid3d_*.txt`.
    #[arg(long, default_value = "fixtures")]
    pub fixtures: PathBuf,
    /// Directory the outputs are written to.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Seed of the stream.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(args: DemoArgs) -> Result<()> {
    let started = Instant::now();
    let model = crate::inputs::model(None, 1.0, true)?;
    let markers = MarkerSet::from_collision_geometry(&model)?;
    let balls = model.joints.iter().filter(|j| j.kind == JointKind::Spherical).count();
    let hinges = model.joints.iter().filter(|j| matches!(j.kind, JointKind::Revolute { .. })).count();
    println!(
        "model '{}': {} links, {} joints ({balls} spherical, {hinges} revolute), {} DoF + 6 root, {:.1} kg, {} virtual markers",
        model.name,
        model.links.len(),
        model.joints.len(),
        model.num_dofs,
        model.total_mass(),
        markers.len()
    );

    let mut paths: Vec<PathBuf> = std::fs::read_dir(args.fixtures.join("motions"))
        .with_context(|| format!("listing {}", args.fixtures.join("motions").display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "txt"))
        .collect();
    paths.sort();
    let clips = crate::inputs::clips(&model, &paths)?;
    println!("\n{:<16} {:>7} {:>8} {:>9}  loop", "clip", "frames", "rate Hz", "length s");
    for c in &clips {
        println!(
            "{:<16} {:>7} {:>8.1} {:>9.2}  {:?}",
            c.label,
            c.clip.poses.len(),
            c.clip.mean_rate(),
            c.clip.duration(),
            c.clip.loop_mode
        );
    }

    let spec = FeatureSpec::heading_invariant(&model);
    let config =
        StreamConfig { rate: 60.0, blend: 0.4, min_cycles: 1, max_cycles: 3, warp: 0.2, noise: 0.005, seed: args.seed };
    let order = shuffled_order(clips.len(), 2, args.seed);
    let stream = build_stream(&model, &clips, &order, &spec, &config)?;
    let out = args.out.join("stream.csv");
    let labels = args.out.join("stream.labels.json");
    crate::stream::write_stream_files(&out, &labels, &stream, &config)?;
    println!(
        "\nstream: {} clips in random order (2 passes, speed ±20 %, 1-3 cycles of looping clips, noise σ=0.005)\n        {} frames x {} channels at 60 Hz = {:.1} s, {} true boundaries\n        written to {} and {}",
        order.len(),
        stream.len(),
        stream.channels.len(),
        stream.len() as f64 / stream.rate,
        stream.boundaries.len(),
        out.display(),
        labels.display()
    );

    // Track the stream's markers (5 mm noise) with on-line IK, as the daemon does with a mocap rig.
    let mut solver = IkSolver::new(&model, markers.clone(), IkConfig::default());
    let mut links = vec![Isometry3::identity(); model.links.len()];
    let mut clean = vec![Point3::origin(); markers.len()];
    let mut noisy = clean.clone();
    let mut solved = clean.clone();
    let mut pose = Pose::rest(&model);
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ 0x1c);
    let noise = Normal::new(0.0, 0.005)?;
    let (mut sum_rms, mut worst, mut joint_err, mut n_joint) = (0.0, 0.0f64, 0.0, 0usize);
    let ik_started = Instant::now();
    for truth in &stream.poses {
        model.forward_kinematics(truth, &mut links)?;
        markers.positions(&links, &mut clean)?;
        for (n, c) in noisy.iter_mut().zip(&clean) {
            *n = c + Vector3::from_fn(|_, _| noise.sample(&mut rng));
        }
        solver.solve(&model, &noisy, None, &mut pose)?;
        model.forward_kinematics(&pose, &mut links)?;
        markers.positions(&links, &mut solved)?;
        let rms =
            (solved.iter().zip(&clean).map(|(a, b)| (a - b).norm_squared()).sum::<f64>() / markers.len() as f64).sqrt();
        sum_rms += rms;
        worst = worst.max(rms);
        for (j, joint) in model.joints.iter().enumerate() {
            if joint.kind == JointKind::Spherical {
                joint_err += pose.joint_rotation(&model, j).angle_to(&truth.joint_rotation(&model, j));
                n_joint += 1;
            }
        }
    }
    let ik_time = ik_started.elapsed().as_secs_f64();
    println!(
        "\non-line IK over the stream's {} markers (+5 mm noise): marker RMS {:.2} mm mean, {:.2} mm worst frame; ball-joint error {:.2}° mean; {:.1} µs per frame",
        markers.len(),
        1e3 * sum_rms / stream.len() as f64,
        1e3 * worst,
        (joint_err / n_joint as f64).to_degrees(),
        1e6 * ik_time / stream.len() as f64
    );
    segment_stream(&stream, &clips)?;
    recognize_segments(&stream)?;
    learn_stream(&stream, &args.out)?;
    println!("\ndone in {:.2} s", started.elapsed().as_secs_f64());
    Ok(())
}

/// The product's path on the stream: the poses become an MCAP recording (with ground truth and
/// markers), `mneme replay` learns from it for two epochs exactly as the daemon would, the memory is
/// saved to a snapshot store, and `mneme report` renders the result; what was learned is scored
/// against the ground truth epoch by epoch.
fn learn_stream(stream: &mneme_eval::Stream, out: &std::path::Path) -> Result<()> {
    use mneme_eval::{Detection, cluster_scores, count_boundaries};
    let model = mneme_kinematics::bundled_humanoid()?;
    let recording = mneme_mcap::PoseRecording {
        rate: stream.rate,
        times: stream.times.clone(),
        poses: stream.poses.clone(),
        truth: Some(mneme_mcap::GroundTruth {
            names: stream.label_names.clone(),
            segments: stream.segments.iter().map(|s| (s.start, s.end, s.label)).collect(),
        }),
        source: "mneme demo stream".into(),
        skipped: 0,
    };
    let rec_path = out.join("recording.mcap");
    crate::record::write_file(&rec_path, &model, &recording, true)?;
    println!(
        "
pose recording (poses, link transforms, robot description, markers, ground truth; opens in Foxglove): {} ({:.1} MB)",
        rec_path.display(),
        std::fs::metadata(&rec_path).map(|m| m.len()).unwrap_or(0) as f64 / 1e6
    );
    println!("
on-line learning from the recording, 2 epochs (`mneme replay`: poses -> features -> segmenter scaffolded by the tree's leaves -> tree, graph):");
    let result = out.join("result.mcap");
    crate::replay::run(crate::replay::ReplayArgs {
        recording: rec_path.clone(),
        memory: None,
        config: None,
        epochs: 2,
        out: result.clone(),
        json: Some(out.join("result.json")),
    })?;
    let memory = crate::replay::load_memory(&result)?;
    println!("  against the ground truth:");
    for epoch in 0..memory.epochs {
        let starts: Vec<Detection> = memory
            .segments
            .iter()
            .filter(|r| r.epoch == epoch && r.start > 0)
            .map(|r| Detection { frame: r.start, decided_at: r.start })
            .collect();
        let b = count_boundaries(&stream.boundaries, &starts, stream.rate, 0.5, stream.len()).scores(0.5);
        let labels = memory.frame_labels(epoch, stream.len());
        let pred: Vec<Option<u64>> = labels.iter().map(|&l| (l >= 0).then_some(l as u64)).collect();
        let s = cluster_scores(&stream.labels, &pred);
        println!(
            "    epoch {}: {} segments, boundary F1 {:.2} at ±0.5 s; frame labels (current tree): matched accuracy {:.2}, NMI {:.2}",
            epoch + 1,
            starts.len() + 1,
            b.f1,
            s.matched_accuracy,
            s.nmi
        );
    }
    let labels = memory.frame_labels(memory.epochs - 1, stream.len());
    println!("  primitives (majority motion of their frames in the last epoch) and their most likely successor:");
    let name_of = |p: u64| {
        let mut votes = vec![0usize; stream.label_names.len()];
        for (l, &t) in labels.iter().zip(&stream.labels) {
            if *l == p as i64 {
                votes[t] += 1;
            }
        }
        let best = (0..votes.len()).max_by_key(|&t| votes[t]).unwrap_or(0);
        let total: usize = votes.iter().sum();
        if total == 0 {
            "(not in the last epoch)".to_string()
        } else {
            format!("{} {:.0} %", stream.label_names[best], 100.0 * votes[best] as f64 / total as f64)
        }
    };
    for p in memory.tree.primitives() {
        let next = memory.graph.successors(p).into_iter().max_by(|a, b| a.1.total_cmp(&b.1));
        println!(
            "    {:>3}: {:<28} {:>2} exemplars{}",
            p,
            name_of(p),
            memory.tree.subtree_exemplars(p),
            next.map(|(n, pr)| format!(", then {n} ({:.0} %)", 100.0 * pr)).unwrap_or_default()
        );
    }
    let store = mneme_mcap::SnapshotStore::open(out.join("memory"), 3)?;
    let (seq, path) = store.save(&memory)?;
    println!(
        "  memory snapshot {seq} written to {} ({} exemplars, {} graph edges; `mneme inspect` shows it, `mneme replay --memory` resumes from it)",
        path.display(),
        memory.tree.exemplars().len(),
        memory.graph.edges().len()
    );
    let report = out.join("report.html");
    crate::report::run(crate::report::ReportArgs { result, out: report, channels: 4 })?;
    println!(
        "\nphysics playback (`mneme play`): ten primitives generated from the learned motion graph, performed by the rapier humanoid (root following the generated root motion):"
    );
    crate::play::run(crate::play::PlayArgs {
        clip: None,
        memory: Some(out.join("memory")),
        generate: Some(10),
        start: None,
        seed: Some(1),
        blend: 0.3,
        root: "kinematic".into(),
        rate: None,
        config: None,
        out: out.join("play.mcap"),
        mcap_rate: 60.0,
        json: Some(out.join("play.json")),
    })?;
    Ok(())
}

/// Segments the stream on-line with default parameters, without and with the 15 clips as known
/// states, and scores the boundaries against the ground truth.
fn segment_stream(stream: &mneme_eval::Stream, clips: &[mneme_eval::LabeledClip]) -> Result<()> {
    use mneme_eval::{Detection, TOLERANCES, count_boundaries};
    use mneme_segment::{KlConfig, KlSegmenter, SegmentState, segment_all};
    let dim = stream.channels.len();
    let model = mneme_kinematics::bundled_humanoid()?;
    let spec = FeatureSpec::heading_invariant(&model);
    let known = crate::segment::known_from_clips(&model, clips, &spec, stream.rate)?;
    println!(
        "
on-line segmentation (Kohlmorgen-Lemm, default parameters, calibrated on the first 10 s):"
    );
    for scaffold in [false, true] {
        let mut seg = KlSegmenter::new(dim, KlConfig::at_rate(stream.rate))?;
        if scaffold {
            seg.set_known_states(known.clone())?;
        }
        let started = Instant::now();
        let found = segment_all(&mut seg, &stream.features)?;
        let secs = started.elapsed().as_secs_f64();
        let det: Vec<Detection> =
            found.iter().map(|b| Detection { frame: b.frame, decided_at: b.decided_at }).collect();
        let f1: Vec<String> = TOLERANCES
            .iter()
            .map(|&tol| {
                let s = count_boundaries(&stream.boundaries, &det, stream.rate, tol, stream.len()).scores(tol);
                format!("F1 {:.2} at ±{tol} s", s.f1)
            })
            .collect();
        let s = count_boundaries(&stream.boundaries, &det, stream.rate, 0.5, stream.len()).scores(0.5);
        let recognised = found
            .iter()
            .filter(|b| matches!(b.next, SegmentState::Known(k) if stream.labels.get(b.frame + 10).is_some_and(|&l| stream.label_names[l] == clips[k as usize].label)))
            .count();
        println!(
            "  {:<28} {} boundaries ({} true): {}; mean delay {:.2} s; {:.0}x real time{}",
            if scaffold { "scaffolded by the 15 clips:" } else { "no known primitives:" },
            found.len(),
            stream.boundaries.len(),
            f1.join(", "),
            s.mean_delay.unwrap_or(f64::NAN),
            (stream.len() as f64 / stream.rate) / secs.max(1e-9),
            if scaffold {
                format!("; {recognised} segments entered the right known clip")
            } else {
                let seen = found.iter().filter(|b| matches!(b.next, SegmentState::Seen(_))).count();
                format!("; {seen} segments entered one seen earlier in the stream")
            }
        );
    }
    Ok(())
}

/// Trains one left-to-right HMM per motion on the first pass's ground-truth segments and recognises
/// the second pass's segments by per-frame log-likelihood (the stream presents every clip twice).
fn recognize_segments(stream: &mneme_eval::Stream) -> Result<()> {
    use mneme_hmm::{Covariance, GaussianHmm, GaussianPrior, ScoredModel, Sequences, Topology, TrainConfig};
    let started = Instant::now();
    let d = stream.channels.len();
    let rows = |seg: &mneme_eval::SegmentTruth| -> Vec<f64> { stream.features[seg.start..seg.end].concat() };
    let n_labels = stream.label_names.len();
    let (first, second) = stream.segments.split_at(n_labels);
    let mut models: Vec<Option<(GaussianHmm, Vec<f64>)>> = vec![None; n_labels];
    for seg in first {
        let x = rows(seg);
        let frames = seg.end - seg.start;
        let states = (frames / 5).clamp(5, 20);
        let mut m = GaussianHmm::new(states, d, Covariance::Diagonal, Topology::LeftToRight)?;
        m.fit(&Sequences::single(&x, d)?, &TrainConfig::default(), &GaussianPrior::default())?;
        models[seg.label] = Some((m, x));
    }
    let models: Vec<(GaussianHmm, Vec<f64>)> =
        models.into_iter().map(|m| m.expect("every label appears in the first pass")).collect();
    let train_time = started.elapsed().as_secs_f64();
    let mut correct = 0;
    let mut confusions = Vec::new();
    for seg in second {
        let x = rows(seg);
        let seqs = Sequences::single(&x, d)?;
        let mut best = (f64::NEG_INFINITY, 0);
        for (label, (m, _)) in models.iter().enumerate() {
            let ll = m.score_per_frame(&seqs)?;
            if ll > best.0 {
                best = (ll, label);
            }
        }
        if best.1 == seg.label {
            correct += 1;
        } else {
            confusions.push(format!("{} -> {}", stream.label_names[seg.label], stream.label_names[best.1]));
        }
    }
    let scored: Vec<ScoredModel> =
        models.iter().map(|(m, x)| ScoredModel::new(m, Sequences::single(x, d)?)).collect::<Result<_, _>>()?;
    let mut nearest = Vec::new();
    for (i, a) in scored.iter().enumerate() {
        let mut best = (f64::INFINITY, 0);
        for (j, b) in scored.iter().enumerate() {
            if i != j {
                let dist = a.distance(b)?;
                if dist < best.0 {
                    best = (dist, j);
                }
            }
        }
        nearest.push(format!("{} ~ {} ({:.1})", stream.label_names[i], stream.label_names[best.1], best.0));
    }
    println!(
        "\nHMMs: one left-to-right model per motion from the first pass ({} models, {:.2} s to train);\n      second-pass segments recognised by per-frame log-likelihood: {correct}/{} correct{}",
        models.len(),
        train_time,
        second.len(),
        if confusions.is_empty() { String::new() } else { format!(" (confused: {})", confusions.join(", ")) }
    );
    println!("      nearest motion by HMM distance: {}", nearest.join(", "));
    Ok(())
}
