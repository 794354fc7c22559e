//! `mneme play`: performs a recorded clip, or motion generated from a memory's motion graph, on the
//! rapier humanoid, and writes the simulation as MCAP beside the reference it tracked.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use mneme_kinematics::{Clip, Model, bundled_humanoid};
use mneme_learner::WalkMode;
use mneme_mcap::{McapWriter, WriterOptions, write_playback};
use mneme_playback::{PlaybackConfig, PlaybackEventKind, PlaybackResult, Reference, RootMode, play};
use serde_json::json;

/// Arguments of `mneme play`.
#[derive(Args, Debug)]
pub struct PlayArgs {
    /// A recorded motion: a DeepMimic clip (.txt) or an MCAP pose recording (.mcap).
    #[arg(long, conflicts_with_all = ["memory", "generate", "start"], required_unless_present = "memory")]
    pub clip: Option<PathBuf>,
    /// A memory (an MCAP snapshot or replay result, or a snapshot directory) to generate from.
    #[arg(long, requires = "generate")]
    pub memory: Option<PathBuf>,
    /// Number of primitives to generate along the motion graph.
    #[arg(long)]
    pub generate: Option<usize>,
    /// Primitive to start from (default: the one with the most observed transitions out).
    #[arg(long)]
    pub start: Option<u64>,
    /// Sample the walk with this seed instead of following the most probable transitions.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Cross-fade between generated primitives (s).
    #[arg(long, default_value_t = 0.3)]
    pub blend: f64,
    /// Root mode: fixed (pinned pelvis), kinematic (follows the reference) or free (on the ground).
    #[arg(long, default_value = "kinematic")]
    pub root: String,
    /// Physics rate (Hz).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Playback settings (TOML with the fields of `PlaybackConfig`: gains, joint_gains, gravity, ...).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output MCAP file: the simulated humanoid (/mneme/pose, /tf), the reference, tracking and events.
    #[arg(long)]
    pub out: PathBuf,
    /// Rate (Hz) of the frames written to the MCAP file (the simulation itself runs at --rate).
    #[arg(long, default_value_t = 60.0)]
    pub mcap_rate: f64,
    /// Also write a JSON summary here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// What is played.
struct Source {
    description: String,
    reference: Reference,
    /// Primitive of every reference frame (generated motion only).
    primitives: Option<Vec<u64>>,
    walk: Option<Vec<u64>>,
}

fn load_clip(model: &Model, path: &std::path::Path) -> Result<Source> {
    let is_mcap = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("mcap"));
    let reference = if is_mcap {
        let rec = crate::replay::load_recording(path, model)?;
        Reference::new(model, rec.times.clone(), rec.poses.clone())
    } else {
        let clip = Clip::load_deepmimic(model, path).with_context(|| format!("loading clip {}", path.display()))?;
        Reference::from_clip(model, &clip)
    }
    .with_context(|| format!("{} as a reference trajectory", path.display()))?;
    Ok(Source { description: path.display().to_string(), reference, primitives: None, walk: None })
}

fn generated(model: &Model, args: &PlayArgs, memory_path: &std::path::Path) -> Result<Source> {
    let memory = crate::replay::load_memory(memory_path)?;
    let steps = args.generate.unwrap_or(10);
    if steps == 0 {
        bail!("--generate needs at least one primitive");
    }
    let start = match args.start.or_else(|| memory.busiest_primitive()) {
        Some(s) => s,
        None => bail!("{} has no observed transitions to generate from", memory_path.display()),
    };
    let mode = args.seed.map_or(WalkMode::MostProbable, WalkMode::Sampled);
    let motion = memory
        .generate_poses(model, start, steps, mode, args.blend)
        .with_context(|| format!("generating {steps} primitives from {start}"))?;
    let reference = Reference::at_rate(model, motion.rate, motion.poses)?;
    Ok(Source {
        description: format!(
            "{} primitives generated from {} (start {start}, {})",
            motion.walk.len(),
            memory_path.display(),
            args.seed.map_or("most probable".to_string(), |s| format!("sampled, seed {s}"))
        ),
        reference,
        primitives: Some(motion.primitives),
        walk: Some(motion.walk),
    })
}

/// Runs `mneme play`.
pub fn run(args: PlayArgs) -> Result<()> {
    let model = bundled_humanoid()?;
    let mut config: PlaybackConfig = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            PlaybackConfig::from_toml(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => PlaybackConfig::default(),
    };
    config.root = args.root.parse::<RootMode>()?;
    if let Some(rate) = args.rate {
        config.rate = rate;
    }
    config.validate()?;
    if !(args.mcap_rate.is_finite() && args.mcap_rate > 0.0) {
        bail!("--mcap-rate must be positive");
    }
    let source = match (&args.clip, &args.memory) {
        (Some(clip), _) => load_clip(&model, clip)?,
        (None, Some(memory)) => generated(&model, &args, memory)?,
        (None, None) => bail!("give --clip FILE or --memory MEM --generate N"),
    };
    let started = std::time::Instant::now();
    let result = play(&model, &source.reference, &config)?;
    let wall = started.elapsed().as_secs_f64();
    let duration = source.reference.duration();
    write_mcap(&model, &args, &source, &result)?;
    print_summary(&source, &result, wall, duration);
    println!("wrote {}", args.out.display());
    if let Some(path) = &args.json {
        let doc = json!({
            "source": source.description,
            "root": config.root,
            "rate": config.rate,
            "steps": result.frames.len(),
            "duration": duration,
            "wall_seconds": wall,
            "realtime_factor": duration / wall.max(1e-9),
            "mean_rms": result.mean_rms,
            "root_rms": result.root_rms,
            "joints": result.tracking,
            "events": result.events,
            "fell_at": result.fell_at,
            "max_linear_speed": result.max_linear_speed,
            "max_angular_speed": result.max_angular_speed,
            "bodies": result.bodies,
            "dofs": result.dofs,
            "walk": source.walk,
            "config": config,
        });
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn print_summary(source: &Source, r: &PlaybackResult, wall: f64, duration: f64) {
    println!("played {} ({:.2} s) with a {:?} root at {} Hz", source.description, duration, r.root, r.rate);
    if let Some(walk) = &source.walk {
        let ids: Vec<String> = walk.iter().map(|p| p.to_string()).collect();
        println!("walk: {}", ids.join(" -> "));
    }
    println!("{:<16} {:>9} {:>9}", "joint", "rms rad", "max rad");
    for t in &r.tracking {
        println!("{:<16} {:>9.4} {:>9.4}", t.joint, t.rms, t.max);
    }
    println!(
        "tracking: mean joint rms {:.4} rad, root position rms {:.4} m; max body speed {:.1} m/s, {:.1} rad/s",
        r.mean_rms, r.root_rms, r.max_linear_speed, r.max_angular_speed
    );
    let contacts = r.events.iter().filter(|e| matches!(e.kind, PlaybackEventKind::ContactBegin { .. })).count();
    match r.fell_at {
        Some(t) => println!("fell at {t:.3} s; {contacts} ground contacts began"),
        None => println!("no fall; {contacts} ground contacts began"),
    }
    println!(
        "{} steps on {} bodies ({} dofs) in {:.3} s: {:.1}x real time ({:.1} us/step)",
        r.frames.len(),
        r.bodies,
        r.dofs,
        wall,
        duration / wall.max(1e-9),
        wall * 1e6 / r.frames.len().max(1) as f64
    );
}

fn write_mcap(model: &Model, args: &PlayArgs, source: &Source, r: &PlaybackResult) -> Result<()> {
    let file = std::fs::File::create(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let mut w = McapWriter::new(std::io::BufWriter::new(file), WriterOptions::default())?;
    write_playback(&mut w, model, &source.reference, r, source.primitives.as_deref(), args.mcap_rate)?;
    w.finish()?.into_inner().map_err(|e| anyhow::anyhow!("flushing {}: {}", args.out.display(), e.error()))?;
    Ok(())
}
