//! `mneme learn`: run the on-line learner over a stream (optionally several epochs), starting from an
//! empty or a stored memory, and report the segments, frame labels, tree and graph.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use mneme_learner::{Learner, LearnerConfig, LearnerEvent, Memory};
use serde_json::json;

use crate::segment::{InputArgs, load};

/// Arguments of `mneme learn`.
#[derive(Args, Debug)]
pub struct LearnArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Learner configuration (TOML: top-level keys of LearnerConfig, `[segmenter]` and `[tree]`
    /// tables); absent keys keep their defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Present the stream this many times (Kulić's epochs), keeping the memory between them.
    #[arg(long, default_value_t = 1)]
    pub epochs: usize,
    /// Start from this stored memory (JSON written by --memory-out) instead of an empty one.
    #[arg(long)]
    pub memory_in: Option<PathBuf>,
    /// Store the final memory here (JSON; exact round trip).
    #[arg(long)]
    pub memory_out: Option<PathBuf>,
    /// Write segments, frame labels, tree, graph and timing here (JSON).
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Runs `mneme learn`.
pub fn run(args: LearnArgs) -> Result<()> {
    if args.epochs == 0 {
        bail!("--epochs must be at least 1");
    }
    let data = load(&args.input)?;
    let frames = data.rows.len();
    let dim = data.rows.first().map_or(0, |r| r.len());
    if dim == 0 {
        bail!("the input has no frames");
    }
    let mut learner = match &args.memory_in {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            let memory: Memory =
                serde_json::from_str(&text).with_context(|| format!("parsing memory {}", path.display()))?;
            if memory.dim != dim {
                bail!("{} was learned on {} channels, the input has {dim}", path.display(), memory.dim);
            }
            if (memory.config.rate - data.rate).abs() > 1e-9 * data.rate {
                bail!("{} was learned at {} Hz, the input is at {} Hz", path.display(), memory.config.rate, data.rate);
            }
            Learner::from_memory(memory)?
        }
        None => {
            let mut config = load_config(args.config.as_deref())?;
            config.rate = data.rate;
            Learner::new(dim, data.channels.clone(), config)?
        }
    };
    let progress = std::io::stderr().is_terminal();
    let started = Instant::now();
    let mut events = Vec::new();
    let mut skipped = 0usize;
    let mut created = 0usize;
    let mut epoch_secs = Vec::new();
    let first_epoch = learner.memory().epochs;
    for epoch in 0..args.epochs {
        let t = Instant::now();
        for (i, row) in data.rows.iter().enumerate() {
            if let Err(e) = learner.push(row, &mut events) {
                skipped += 1;
                tracing::warn!("epoch {epoch}, row {i} skipped: {e}");
            }
            if progress && i % 500 == 0 {
                eprint!("\repoch {}/{}: {:>5.1} %", epoch + 1, args.epochs, 100.0 * i as f64 / frames as f64);
            }
            created += events.iter().filter(|e| matches!(e, LearnerEvent::PrimitiveCreated { .. })).count();
            events.clear();
        }
        learner.flush(&mut events)?;
        events.clear();
        epoch_secs.push(t.elapsed().as_secs_f64());
    }
    if progress {
        eprint!("\r{:40}\r", "");
    }
    let total = started.elapsed().as_secs_f64();
    let stages = learner.timing();
    tracing::info!("time: {stages:?}");
    let memory = learner.into_memory();
    let last_epoch = memory.epochs - 1;
    let labels = memory.frame_labels(last_epoch, frames);
    let tree = &memory.tree;
    let primitives = tree.primitives();
    println!(
        "{frames} frames at {:.1} Hz x {} epoch(s): {} segments in the last epoch, {} primitives ({} created), tree depth {}, {} graph edges; {:.0}x real time{}",
        data.rate,
        args.epochs,
        memory.segments.iter().filter(|r| r.epoch == last_epoch).count(),
        primitives.len(),
        created,
        tree.nodes().values().map(|n| n.depth).max().unwrap_or(0),
        memory.graph.edges().len(),
        (frames * args.epochs) as f64 / data.rate / total.max(1e-9),
        if skipped > 0 { format!("; {skipped} bad rows skipped") } else { String::new() }
    );
    print_primitives(&memory, &labels, data.rate);
    if let Some(path) = &args.memory_out {
        std::fs::write(path, serde_json::to_string(&memory)?).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.json {
        let mut doc = memory_report(&memory, frames, data.rate, &labels);
        doc["epochs"] = json!(args.epochs);
        doc["first_epoch_index"] = json!(first_epoch);
        doc["skipped_rows"] = json!(skipped);
        doc["timing"] = json!({"seconds": total, "epoch_seconds": epoch_secs, "stages": stages, "real_time_factor": (frames * args.epochs) as f64 / data.rate / total.max(1e-9)});
        std::fs::write(path, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Prints each primitive with its exemplars, its share of the last epoch and its successors.
pub(crate) fn print_primitives(memory: &Memory, labels: &[i64], rate: f64) {
    let tree = &memory.tree;
    for p in tree.primitives() {
        let frames_of: usize = labels.iter().filter(|&&l| l == p as i64).count();
        let succ: Vec<String> =
            memory.graph.successors(p).iter().map(|(s, pr)| format!("{s} ({:.0} %)", 100.0 * pr)).collect();
        println!(
            "  primitive {p:>3}: {:>3} exemplars, {:>6.1} s in the last epoch; next: {}",
            tree.subtree_exemplars(p),
            frames_of as f64 / rate,
            if succ.is_empty() { "-".to_string() } else { succ.join(", ") }
        );
    }
}

/// The JSON report of a memory after an epoch of `frames` frames: the last epoch's segments and
/// frame labels, the tree nodes, the graph edges and the counters.
pub(crate) fn memory_report(memory: &Memory, frames: usize, rate: f64, labels: &[i64]) -> serde_json::Value {
    let tree = &memory.tree;
    let last_epoch = memory.epochs.saturating_sub(1);
    let segments: Vec<_> = memory
        .segments
        .iter()
        .filter(|r| r.epoch == last_epoch)
        .map(|r| json!({"start": r.start, "end": r.end, "primitive": r.primitive, "node": r.node}))
        .collect();
    let nodes = memory.tree_summary();
    let edges: Vec<_> = memory
        .graph
        .edges()
        .iter()
        .map(|e| json!({"from": e.from, "to": e.to, "count": e.count, "probability": e.probability}))
        .collect();
    json!({
        "frames": frames,
        "rate": rate,
        "segments": segments,
        "frame_labels": labels,
        "tree": {"nodes": nodes, "primitives": tree.primitives(), "counters": tree.counters()},
        "graph": {"edges": edges},
        "counters": memory.counters,
    })
}

/// The learner configuration in a TOML file (absent keys keep their defaults), or the defaults.
pub(crate) fn load_config(path: Option<&std::path::Path>) -> Result<LearnerConfig> {
    match path {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            LearnerConfig::from_toml(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
        }
        None => Ok(LearnerConfig::default()),
    }
}
