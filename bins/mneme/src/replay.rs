//! `mneme replay`: runs the learner over a pose recording exactly as the daemon does (poses ->
//! heading-invariant features -> learner), starting from a stored memory or empty, and writes the
//! result as MCAP: segments, events, the humanoid with its current primitive, and the final memory.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use mneme_learner::{Learner, LearnerEvent, Memory, PosePipeline};
use mneme_mcap::messages::{EventMessage, GroundTruthSegment, SegmentMessage, Stamp};
use mneme_mcap::{McapWriter, PoseRecording, WriterOptions, decode_snapshot, nanos, read_mcap, read_recording};
use serde_json::json;

/// Arguments of `mneme replay`.
#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// Pose recording (from `mneme record` or the daemon).
    pub recording: PathBuf,
    /// Start from the memory in this MCAP file (a snapshot or a replay result), or the newest valid
    /// snapshot in this snapshot directory, instead of empty.
    #[arg(long)]
    pub memory: Option<PathBuf>,
    /// Learner configuration (TOML) for an empty memory.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Present the recording this many times.
    #[arg(long, default_value_t = 1)]
    pub epochs: usize,
    /// Output MCAP file.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write a JSON report (segments, frame labels, tree, graph, timing).
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Loads the memory stored in an MCAP file, or the newest valid snapshot of a snapshot directory
/// (warning about every newer one it had to pass over).
pub(crate) fn load_memory(path: &Path) -> Result<Memory> {
    if path.is_dir() {
        let store = mneme_mcap::SnapshotStore::open(path, 2)?;
        let loaded = store
            .load_latest()
            .with_context(|| format!("loading a snapshot from {}", path.display()))?
            .with_context(|| format!("{} holds no snapshot", path.display()))?;
        for r in &loaded.rejected {
            tracing::warn!("skipped snapshot {}: {}", r.path.display(), r.reason);
            eprintln!("mneme: warning: skipped snapshot {}: {}", r.path.display(), r.reason);
        }
        tracing::info!("memory from {}", loaded.path.display());
        return Ok(loaded.memory);
    }
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    decode_snapshot(&bytes).with_context(|| format!("loading the memory in {}", path.display()))
}

/// Reads a pose recording, warning about any damage.
pub(crate) fn load_recording(path: &Path, model: &mneme_kinematics::Model) -> Result<PoseRecording> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let contents = read_mcap(&bytes).with_context(|| format!("reading {}", path.display()))?;
    for d in &contents.damage {
        tracing::warn!("{}: at byte {}: {}", path.display(), d.offset, d.what);
    }
    let recording = read_recording(&contents, model).with_context(|| format!("reading {}", path.display()))?;
    if recording.skipped > 0 {
        tracing::warn!("{}: {} pose messages skipped", path.display(), recording.skipped);
    }
    if recording.poses.len() < 2 {
        bail!("{} holds fewer than two usable poses", path.display());
    }
    Ok(recording)
}

struct Progress {
    on: bool,
    total: usize,
    started: Instant,
}

impl Progress {
    fn show(&self, done: usize) {
        if !self.on || !done.is_multiple_of(256) {
            return;
        }
        let f = done as f64 / self.total.max(1) as f64;
        let filled = (f * 30.0) as usize;
        let rate = done as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
        eprint!("\r[{}{}] {:>5.1} % {:>8.0} frames/s", "#".repeat(filled), "-".repeat(30 - filled), 100.0 * f, rate);
        let _ = std::io::stderr().flush();
    }
    fn clear(&self) {
        if self.on {
            eprint!("\r{:60}\r", "");
        }
    }
}

/// Runs `mneme replay`.
pub fn run(args: ReplayArgs) -> Result<()> {
    if args.epochs == 0 {
        bail!("--epochs must be at least 1");
    }
    let model = mneme_kinematics::bundled_humanoid()?;
    let rec = load_recording(&args.recording, &model)?;
    let dim = PosePipeline::spec(&model).dim();
    let learner = match &args.memory {
        Some(path) => {
            let memory = load_memory(path)?;
            if memory.dim != dim {
                bail!("{} was learned on {} channels, poses give {dim}", path.display(), memory.dim);
            }
            if (memory.config.rate - rec.rate).abs() > 1e-6 * rec.rate {
                bail!(
                    "{} was learned at {} Hz, the recording is at {} Hz",
                    path.display(),
                    memory.config.rate,
                    rec.rate
                );
            }
            Learner::from_memory(memory)?
        }
        None => {
            let mut config = crate::learn::load_config(args.config.as_deref())?;
            config.rate = rec.rate;
            let channels = PosePipeline::spec(&model).names;
            Learner::new(dim, channels, config)?
        }
    };
    let mut pipeline = PosePipeline::new(model.clone(), learner)?;
    let frames = rec.poses.len();
    let t0 = rec.times[0];
    let period = rec.times[frames - 1] - t0 + 1.0 / rec.rate;
    let progress =
        Progress { on: std::io::stderr().is_terminal(), total: frames * args.epochs, started: Instant::now() };
    // (epoch, frame, event)
    let mut events: Vec<(u32, usize, LearnerEvent)> = Vec::new();
    let mut last_features: Vec<Vec<f64>> = Vec::with_capacity(frames);
    let mut skipped = 0usize;
    let mut buf = Vec::new();
    let first_epoch = pipeline.learner().memory().epochs;
    let started = Instant::now();
    for e in 0..args.epochs {
        let epoch = first_epoch + e as u32;
        let last = e + 1 == args.epochs;
        for (i, (t, pose)) in rec.times.iter().zip(&rec.poses).enumerate() {
            match pipeline.push(*t, pose, &mut buf) {
                Ok(()) => {}
                Err(err) => {
                    skipped += 1;
                    tracing::warn!("epoch {e}, frame {i} skipped: {err}");
                }
            }
            if last {
                last_features.push(pipeline.last_features().to_vec());
            }
            events.extend(buf.drain(..).map(|ev| (epoch, i, ev)));
            progress.show(e * frames + i);
        }
        pipeline.flush(&mut buf)?;
        events.extend(buf.drain(..).map(|ev| (epoch, frames - 1, ev)));
    }
    let learn_secs = started.elapsed().as_secs_f64();
    progress.clear();
    let stages = pipeline.learner().timing();
    let memory = pipeline.into_learner().into_memory();
    let last_epoch = memory.epochs - 1;
    let labels = memory.frame_labels(last_epoch, frames);

    // The output file.
    let t_write = Instant::now();
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = std::fs::File::create(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let mut w = McapWriter::new(std::io::BufWriter::new(file), WriterOptions::default())?;
    w.add_robot(&model, 0)?;
    w.write_metadata(
        "mneme.replay",
        BTreeMap::from([
            ("recording".to_string(), args.recording.display().to_string()),
            ("memory".to_string(), args.memory.as_ref().map_or(String::new(), |p| p.display().to_string())),
            ("epochs".to_string(), args.epochs.to_string()),
            ("first_epoch".to_string(), first_epoch.to_string()),
            ("frames".to_string(), frames.to_string()),
            ("rate".to_string(), rec.rate.to_string()),
            ("period".to_string(), period.to_string()),
        ]),
    )?;
    let time_of = |epoch: u32, frame: usize| nanos((epoch - first_epoch) as f64 * period + rec.times[frame] - t0);
    let channels = &memory.channels;
    let last_offset = (last_epoch - first_epoch) as f64 * period;
    if let Some(truth) = &rec.truth {
        for &(s, e, label) in &truth.segments {
            let msg = GroundTruthSegment {
                timestamp: Stamp::from_nanos(time_of(last_epoch, s.min(frames - 1))?),
                start: s as u64,
                end: e as u64,
                label: label as u64,
                name: truth.names.get(label).cloned().unwrap_or_default(),
            };
            w.write_ground_truth(&msg, &truth.names)?;
        }
    }
    let mut next_event = 0;
    let write_event = |w: &mut McapWriter<_>, epoch: u32, frame: usize, ev: &LearnerEvent| -> Result<()> {
        let ts = time_of(epoch, frame)?;
        if let LearnerEvent::SegmentClosed { segment, decided_at } = ev {
            let end = segment.end.min(frames);
            w.write_segment(&SegmentMessage {
                timestamp: Stamp::from_nanos(time_of(epoch, end.saturating_sub(1))?),
                epoch,
                start: segment.start as u64,
                end: segment.end as u64,
                start_time: rec.times[segment.start.min(frames - 1)] - t0,
                end_time: rec.times[end.saturating_sub(1)] - t0 + 1.0 / rec.rate,
                decided_at: *decided_at as u64,
                primitive: segment.primitive,
                node: segment.node,
                exemplar: segment.exemplar,
            })?;
        }
        w.write_event(&EventMessage {
            timestamp: Stamp::from_nanos(ts),
            epoch,
            frame: frame as u64,
            event: ev.clone(),
        })?;
        Ok(())
    };
    while next_event < events.len() && events[next_event].0 < last_epoch {
        let (epoch, frame, ev) = &events[next_event];
        write_event(&mut w, *epoch, *frame, ev)?;
        next_event += 1;
    }
    let mut shown: Option<i64> = None;
    for i in 0..frames {
        let ns = time_of(last_epoch, i)?;
        if shown != Some(labels[i]) {
            let text = if labels[i] >= 0 { format!("primitive {}", labels[i]) } else { "(no primitive)".to_string() };
            w.write_label(ns, &text, (labels[i] >= 0).then_some(labels[i] as u64))?;
            shown = Some(labels[i]);
        }
        w.write_pose(&model, ns, i as u64, &rec.poses[i])?;
        w.write_features(ns, i as u64, &last_features[i], channels)?;
        while next_event < events.len() && events[next_event].1 == i {
            let (epoch, frame, ev) = &events[next_event];
            write_event(&mut w, *epoch, *frame, ev)?;
            next_event += 1;
        }
    }
    let end_ns = nanos(last_offset + period)?;
    let snapshot = w.write_memory(end_ns, &memory)?;
    w.finish()?.flush().with_context(|| format!("writing {}", args.out.display()))?;
    let write_secs = t_write.elapsed().as_secs_f64();
    let total = started.elapsed().as_secs_f64();
    let rtf = (frames * args.epochs) as f64 / rec.rate / total.max(1e-9);
    println!(
        "replayed {frames} poses at {} Hz x {} epoch(s): {} segments in the last epoch, {} primitives, {} graph edges; {:.0} frames/s, {rtf:.0}x real time (learning {learn_secs:.2} s, writing {write_secs:.2} s){}",
        rec.rate,
        args.epochs,
        memory.segments.iter().filter(|r| r.epoch == last_epoch).count(),
        memory.tree.primitives().len(),
        memory.graph.edges().len(),
        (frames * args.epochs) as f64 / total.max(1e-9),
        if skipped > 0 { format!("; {skipped} frames skipped") } else { String::new() }
    );
    crate::learn::print_primitives(&memory, &labels, rec.rate);
    println!("wrote {} (memory snapshot {:.1} MB)", args.out.display(), snapshot.bytes as f64 / 1e6);
    if let Some(path) = &args.json {
        let mut doc = crate::learn::memory_report(&memory, frames, rec.rate, &labels);
        doc["epochs"] = json!(args.epochs);
        doc["first_epoch_index"] = json!(first_epoch);
        doc["skipped_frames"] = json!(skipped);
        doc["timing"] = json!({"seconds": total, "learn_seconds": learn_secs, "write_seconds": write_secs,
                                "stages": stages, "real_time_factor": rtf});
        std::fs::write(path, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
