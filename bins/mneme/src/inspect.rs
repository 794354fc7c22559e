//! `mneme inspect`: what an MCAP file holds (channels, counts, time range, attachments, metadata,
//! damage) and, when it carries a memory, a readable summary of the tree and the graph.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use mneme_learner::Memory;
use mneme_mcap::{decode_snapshot, read_mcap, topics};

/// Arguments of `mneme inspect`.
#[derive(Args, Debug)]
pub struct InspectArgs {
    /// The MCAP file.
    pub file: PathBuf,
    /// Show at most this many graph transitions.
    #[arg(long, default_value_t = 10)]
    pub top: usize,
}

fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// Prints the tree indented, one node per line, and the most frequent transitions.
pub(crate) fn print_memory(memory: &Memory, top: usize) {
    let tree = &memory.tree;
    println!(
        "memory: version {}, {} channels at {} Hz, {} epochs, {} frames learned, {} segments ({} inserted)",
        memory.version,
        memory.dim,
        memory.config.rate,
        memory.epochs,
        memory.counters.frames,
        memory.counters.segments,
        memory.counters.inserted
    );
    println!(
        "tree: {} nodes, {} primitives, {} exemplars ({} frames stored)",
        tree.nodes().len(),
        tree.primitives().len(),
        tree.exemplars().len(),
        tree.stored_frames()
    );
    fn walk(memory: &Memory, id: u64, depth: usize) {
        let tree = &memory.tree;
        let Some(node) = tree.nodes().get(&id) else { return };
        let kind = if id == mneme_tree::ROOT {
            "root".to_string()
        } else if tree.is_primitive(id) {
            "primitive".to_string()
        } else {
            "group".to_string()
        };
        let states = node.model.as_ref().map_or(String::new(), |m| format!(", {}-state model", m.n_states()));
        println!(
            "  {:indent$}{kind} {id}: {} exemplars here, {} below{states}",
            "",
            node.exemplars.len(),
            tree.subtree_exemplars(id),
            indent = 2 * depth
        );
        for &c in &node.children {
            walk(memory, c, depth + 1);
        }
    }
    walk(memory, mneme_tree::ROOT, 0);
    let mut edges = memory.graph.edges();
    edges.sort_by(|a, b| b.count.cmp(&a.count).then(a.from.cmp(&b.from)).then(a.to.cmp(&b.to)));
    println!(
        "graph: {} transitions{}",
        edges.len(),
        if edges.len() > top { format!(", top {top}") } else { String::new() }
    );
    for e in edges.iter().take(top) {
        println!("  {:>4} -> {:<4} {:>5} times  p = {:.2}", e.from, e.to, e.count, e.probability);
    }
}

/// Runs `mneme inspect`.
pub fn run(args: InspectArgs) -> Result<()> {
    let bytes = std::fs::read(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    let contents = read_mcap(&bytes).with_context(|| format!("reading {}", args.file.display()))?;
    println!(
        "{}: {:.2} MB, profile {:?}, library {:?}",
        args.file.display(),
        bytes.len() as f64 / 1e6,
        contents.profile,
        contents.library
    );
    println!(
        "{} chunks, {}, {}",
        contents.chunks,
        if contents.indexed { "indexed" } else { "not indexed" },
        if contents.complete { "complete" } else { "INCOMPLETE" }
    );
    match contents.time_range() {
        Some((a, b)) => println!("time: {:.3} s to {:.3} s ({:.3} s)", seconds(a), seconds(b), seconds(b - a)),
        None => println!("time: no messages"),
    }
    let counts = contents.counts();
    println!("channels:");
    for c in contents.channels.values() {
        let n = counts.get(&c.id).copied().unwrap_or(0);
        let claimed = contents.summary_counts.as_ref().and_then(|s| s.get(&c.id).copied());
        let note = match claimed {
            Some(k) if k != n => format!(" (summary says {k})"),
            _ => String::new(),
        };
        println!(
            "  {:>3} {:<22} {:<28} {:<5} {:>8} messages{note}",
            c.id, c.topic, c.schema_name, c.message_encoding, n
        );
    }
    for a in &contents.attachments {
        println!("attachment: {} ({}, {} bytes)", a.name, a.media_type, a.data.len());
    }
    for (name, m) in &contents.metadata {
        let fields: Vec<String> = m.iter().map(|(k, v)| format!("{k}={v}")).collect();
        println!("metadata {name}: {}", fields.join(", "));
    }
    for d in &contents.damage {
        println!("damage at byte {}: {}", d.offset, d.what);
    }
    if contents.channel(topics::MEMORY).is_some() {
        match decode_snapshot(&bytes) {
            Ok(memory) => print_memory(&memory, args.top),
            Err(e) => println!("memory: not loadable: {e}"),
        }
    }
    Ok(())
}
