//! `mneme record`: converts motion data into an MCAP pose recording that Foxglove shows as a moving
//! humanoid (poses, link transforms, robot description, ground truth, optional markers).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use mneme_eval::{StreamConfig, StreamLabels, build_stream, shuffled_order};
use mneme_kinematics::{FeatureDecoder, FeatureSpec, MarkerSet, Model, Pose, RootFeatures};
use mneme_mcap::{GroundTruth, McapWriter, PoseRecording, WriterOptions, write_recording};

use crate::segment::{InputArgs, InputFormat, load};

/// Input format of `mneme record`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RecordFormat {
    /// DeepMimic clip files, played one after another with 0.4 s blends.
    Deepmimic,
    /// A feature table with full (`mneme stream --features full`) or heading-invariant features,
    /// decoded back into poses.
    Csv,
    /// The same as an NPY array (needs --rate).
    Npy,
}

/// Arguments of `mneme record`.
#[derive(Args, Debug)]
pub struct RecordArgs {
    /// Input files (several only for DeepMimic clips).
    #[arg(long, num_args = 1.., required = true)]
    pub from: Vec<PathBuf>,
    /// Input format; guessed from the extension when absent.
    #[arg(long, value_enum)]
    pub format: Option<RecordFormat>,
    /// Frame rate (Hz): the clips' resampling rate (default 60), or the table's rate.
    #[arg(long)]
    pub rate: Option<f64>,
    /// Ground truth of a CSV/NPY stream (JSON from `mneme stream`); default `<stem>.labels.json`
    /// beside the input when it exists. DeepMimic input is labelled by clip.
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Play the clip list this many times (DeepMimic).
    #[arg(long, default_value_t = 1)]
    pub passes: usize,
    /// Shuffle the order within each pass (DeepMimic; seeded).
    #[arg(long)]
    pub shuffle: bool,
    /// Seed for shuffling, time-warping and noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Random time-warp of each instance, as a fraction of its speed (DeepMimic).
    #[arg(long, default_value_t = 0.0)]
    pub warp: f64,
    /// Also write virtual markers (three or four on each link's collision shapes).
    #[arg(long)]
    pub markers: bool,
    /// Output MCAP file.
    #[arg(long)]
    pub out: PathBuf,
}

/// The pose recording of `args` for `model`.
pub(crate) fn recording_of(args: &RecordArgs, model: &Model) -> Result<PoseRecording> {
    let format = match args.format {
        Some(f) => f,
        None => match args.from[0].extension().and_then(|e| e.to_str()) {
            Some("txt") => RecordFormat::Deepmimic,
            Some("csv") => RecordFormat::Csv,
            Some("npy") => RecordFormat::Npy,
            _ => bail!("cannot tell the format of {} (use --format)", args.from[0].display()),
        },
    };
    let source = args.from.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" ");
    if format == RecordFormat::Deepmimic {
        let clips = crate::inputs::clips(model, &args.from)?;
        let rate = args.rate.unwrap_or(60.0);
        let order: Vec<usize> = if args.shuffle {
            shuffled_order(clips.len(), args.passes, args.seed)
        } else {
            (0..args.passes).flat_map(|_| 0..clips.len()).collect()
        };
        let config = StreamConfig { rate, warp: args.warp, seed: args.seed, ..StreamConfig::default() };
        let stream = build_stream(model, &clips, &order, &FeatureSpec::heading_invariant(model), &config)?;
        let truth = GroundTruth {
            names: stream.label_names.clone(),
            segments: stream.segments.iter().map(|s| (s.start, s.end, s.label)).collect(),
        };
        return Ok(PoseRecording {
            rate,
            times: stream.times,
            poses: stream.poses,
            truth: Some(truth),
            source,
            skipped: 0,
        });
    }
    if args.from.len() != 1 {
        bail!("--from takes one file for CSV/NPY input");
    }
    let input = InputArgs {
        input: args.from.clone(),
        format: Some(if format == RecordFormat::Csv { InputFormat::Csv } else { InputFormat::Npy }),
        rate: args.rate,
    };
    let table = load(&input)?;
    let dim = table.rows.first().map_or(0, |r| r.len());
    let spec = [RootFeatures::Full, RootFeatures::HeadingInvariant]
        .into_iter()
        .map(|root| FeatureSpec::new(model, root))
        .find(|s| s.dim() == dim)
        .with_context(|| {
            format!(
                "{} has {dim} channels: a pose table needs {} (full) or {} (heading-invariant) features of {}",
                args.from[0].display(),
                FeatureSpec::full(model).dim(),
                FeatureSpec::heading_invariant(model).dim(),
                model.name
            )
        })?;
    let mut decoder = FeatureDecoder::new(model, spec);
    let dt = 1.0 / table.rate;
    let mut poses = Vec::with_capacity(table.rows.len());
    let mut pose = Pose::rest(model);
    for (i, row) in table.rows.iter().enumerate() {
        decoder
            .push(model, row, if i == 0 { 0.0 } else { dt }, &mut pose)
            .with_context(|| format!("{} row {}", args.from[0].display(), i + 1))?;
        poses.push(pose.clone());
    }
    let times: Vec<f64> = (0..poses.len()).map(|i| i as f64 * dt).collect();
    let labels_path = args.labels.clone().or_else(|| {
        let p = crate::stream::default_labels_path(&args.from[0]);
        p.exists().then_some(p)
    });
    let truth = match labels_path {
        Some(p) => {
            let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
            let labels: StreamLabels =
                serde_json::from_str(&text).with_context(|| format!("parsing labels {}", p.display()))?;
            if labels.frames != poses.len() {
                bail!("{} describes {} frames, the input has {}", p.display(), labels.frames, poses.len());
            }
            Some(GroundTruth {
                names: labels.label_names,
                segments: labels.segments.iter().map(|s| (s.start, s.end, s.label)).collect(),
            })
        }
        None => None,
    };
    Ok(PoseRecording { rate: table.rate, times, poses, truth, source, skipped: 0 })
}

/// Writes `recording` to `path`.
pub(crate) fn write_file(
    path: &std::path::Path,
    model: &Model,
    recording: &PoseRecording,
    markers: bool,
) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = McapWriter::new(std::io::BufWriter::new(file), WriterOptions::default())?;
    let set = if markers { Some(MarkerSet::from_collision_geometry(model)?) } else { None };
    write_recording(&mut w, model, recording, set.as_ref())?;
    use std::io::Write;
    w.finish()?.flush().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Runs `mneme record`.
pub fn run(args: RecordArgs) -> Result<()> {
    let model = mneme_kinematics::bundled_humanoid()?;
    let recording = recording_of(&args, &model)?;
    write_file(&args.out, &model, &recording, args.markers)?;
    let size = std::fs::metadata(&args.out).map(|m| m.len()).unwrap_or(0);
    println!(
        "recorded {} poses at {} Hz ({:.1} s{}) to {} ({:.1} MB)",
        recording.poses.len(),
        recording.rate,
        recording.times.last().copied().unwrap_or(0.0) - recording.times.first().copied().unwrap_or(0.0),
        recording.truth.as_ref().map_or(String::new(), |t| format!(", {} labelled segments", t.segments.len())),
        args.out.display(),
        size as f64 / 1e6
    );
    Ok(())
}
