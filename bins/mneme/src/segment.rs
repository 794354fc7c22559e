//! `mneme segment`: on-line segmentation of any feature stream with default parameters, and
//! `mneme score`: boundary scores of any detections against a labels file (the same code for every
//! method compared, including peers run outside this program).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use mneme_eval::{
    Detection, StreamConfig, StreamLabels, TOLERANCES, build_stream, count_boundaries, match_boundaries, read_csv,
    read_npy,
};
use mneme_kinematics::FeatureSpec;
use mneme_segment::{
    KlConfig, KlSegmenter, KnownState, SegmentState, Segmenter, WindowChangeConfig, WindowChangeDetector,
};
use serde_json::json;

/// Input file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum InputFormat {
    /// Header row of channel names, optional first column `time` in seconds.
    Csv,
    /// T x D float32/float64 array (needs --rate).
    Npy,
    /// One or more DeepMimic clip files, concatenated with 0.4 s blends; heading-invariant features
    /// of the bundled humanoid.
    Deepmimic,
}

/// Segmentation method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Method {
    /// Kohlmorgen-Lemm on-line stochastic segmentation.
    Kl,
    /// Windowed mean-shift baseline.
    Window,
}

/// The feature stream a command reads (shared by `mneme segment` and `mneme learn`).
#[derive(Args, Debug)]
pub struct InputArgs {
    /// Feature stream (CSV with a header of channel names and an optional first column `time` in s;
    /// NPY T x D float32/float64 with --rate), or DeepMimic clip files (several allowed with
    /// --format deepmimic).
    #[arg(long, num_args = 1.., required = true)]
    pub input: Vec<PathBuf>,
    /// Input format; guessed from the extension when absent (.csv, .npy, .txt = deepmimic).
    #[arg(long, value_enum)]
    pub format: Option<InputFormat>,
    /// Frame rate (Hz). CSV: taken from the `time` column when absent. NPY: required. DeepMimic:
    /// the rate the clips are resampled to (default 60).
    #[arg(long)]
    pub rate: Option<f64>,
}

/// Arguments of `mneme segment`.
#[derive(Args, Debug)]
pub struct SegmentArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Where to write the boundaries (JSON).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Ground-truth labels (JSON from `mneme stream`): print boundary scores.
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Segmentation method.
    #[arg(long, value_enum, default_value_t = Method::Kl)]
    pub method: Method,
    /// Segmenter parameters (TOML with any fields of `KlConfig`, e.g. `window = 1.5`); `rate`
    /// defaults to the stream's. The flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override: window length (s).
    #[arg(long)]
    pub window: Option<f64>,
    /// Override: switching cost C (otherwise calibrated).
    #[arg(long)]
    pub switch_cost: Option<f64>,
    /// Override: kernel width in standardised units (otherwise calibrated).
    #[arg(long)]
    pub sigma: Option<f64>,
    /// Scaffold the segmenter with known primitives: DeepMimic clip files, each rendered at the
    /// stream rate with the heading-invariant features of the bundled humanoid (the input must carry
    /// the same features, e.g. a stream from `mneme stream --features heading`).
    #[arg(long, num_args = 1..)]
    pub known: Vec<PathBuf>,
}

/// Arguments of `mneme score`.
#[derive(Args, Debug)]
pub struct ScoreArgs {
    /// Ground-truth labels (JSON from `mneme stream`).
    #[arg(long)]
    pub labels: PathBuf,
    /// Detections: JSON with `"boundaries": [{"frame": i, "decided_at": j?}, ...]` (as written by
    /// `mneme segment --json`; `decided_at` defaults to `frame`), and optionally `"frame_labels"`
    /// (one cluster id per row, -1 = none) to score label agreement too.
    #[arg(long)]
    pub boundaries: PathBuf,
    /// Where to write the scores (JSON): per tolerance, the scores, the counts and the matched
    /// `[true frame, detected frame]` pairs.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// A feature stream ready to segment.
pub(crate) struct Loaded {
    pub rows: Vec<Vec<f64>>,
    pub rate: f64,
    pub channels: Vec<String>,
}

fn guess_format(path: &Path) -> Result<InputFormat> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("csv") => Ok(InputFormat::Csv),
        Some("npy") => Ok(InputFormat::Npy),
        Some("txt") => Ok(InputFormat::Deepmimic),
        _ => bail!("cannot tell the format of {} (use --format)", path.display()),
    }
}

/// Loads `--input` as one feature stream.
pub(crate) fn load(args: &InputArgs) -> Result<Loaded> {
    let (inputs, format, rate) = (&args.input[..], args.format, args.rate);
    let format = match format {
        Some(f) => f,
        None => guess_format(&inputs[0])?,
    };
    if format != InputFormat::Deepmimic && inputs.len() != 1 {
        bail!("--input takes one file for {format:?}; several only for deepmimic clips");
    }
    if let Some(r) = rate
        && !(r.is_finite() && r > 0.0)
    {
        bail!("--rate must be positive, got {r}");
    }
    let open = |p: &Path| std::fs::File::open(p).with_context(|| format!("opening {}", p.display()));
    match format {
        InputFormat::Csv => {
            let table = read_csv(std::io::BufReader::new(open(&inputs[0])?))
                .with_context(|| format!("reading {}", inputs[0].display()))?;
            let rate = match (rate, &table.times) {
                (Some(r), _) => r,
                (None, Some(times)) if times.len() > 1 => {
                    let mut dt: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
                    if dt.iter().any(|d| !(d.is_finite() && *d > 0.0)) {
                        bail!("{}: the time column must increase strictly", inputs[0].display());
                    }
                    dt.sort_by(f64::total_cmp);
                    let r = 1.0 / dt[dt.len() / 2];
                    // Times printed with finite decimals: snap to a whole rate within 1e-6.
                    if (r - r.round()).abs() < 1e-6 * r { r.round() } else { r }
                }
                _ => bail!("{} has no time column: give --rate", inputs[0].display()),
            };
            Ok(Loaded { rows: table.rows, rate, channels: table.channels })
        }
        InputFormat::Npy => {
            let Some(rate) = rate else { bail!("NPY input needs --rate") };
            let rows = read_npy(std::io::BufReader::new(open(&inputs[0])?))
                .with_context(|| format!("reading {}", inputs[0].display()))?;
            Ok(Loaded { rows, rate, channels: Vec::new() })
        }
        InputFormat::Deepmimic => {
            let model = mneme_kinematics::bundled_humanoid()?;
            let clips = crate::inputs::clips(&model, inputs)?;
            let rate = rate.unwrap_or(60.0);
            let order: Vec<usize> = (0..clips.len()).collect();
            let config = StreamConfig { rate, ..StreamConfig::default() };
            let stream = build_stream(&model, &clips, &order, &FeatureSpec::heading_invariant(&model), &config)?;
            Ok(Loaded { rows: stream.features, rate, channels: stream.channels })
        }
    }
}

/// Known states from clip files: each clip played once at `rate`.
fn known_states(paths: &[PathBuf], rate: f64, dim: usize) -> Result<Vec<KnownState>> {
    let model = mneme_kinematics::bundled_humanoid()?;
    let clips = crate::inputs::clips(&model, paths)?;
    let spec = FeatureSpec::heading_invariant(&model);
    if spec.dim() != dim {
        bail!("--known clips give {} heading-invariant features, the input has {dim} channels", spec.dim());
    }
    known_from_clips(&model, &clips, &spec, rate)
}

/// One known state per clip (id = its index), each clip played once at `rate` with `spec`'s features.
pub(crate) fn known_from_clips(
    model: &mneme_kinematics::Model,
    clips: &[mneme_eval::LabeledClip],
    spec: &FeatureSpec,
    rate: f64,
) -> Result<Vec<KnownState>> {
    let config = StreamConfig { rate, ..StreamConfig::default() };
    (0..clips.len())
        .map(|k| Ok(KnownState::new(k as u64, build_stream(model, clips, &[k], spec, &config)?.features)))
        .collect()
}

fn state_json(s: SegmentState) -> serde_json::Value {
    match s {
        SegmentState::Window(f) => json!({"window": f}),
        SegmentState::Known(id) => json!({"known": id}),
        SegmentState::Seen(id) => json!({"seen": id}),
        SegmentState::Unassigned => serde_json::Value::Null,
    }
}

/// Scores at the three tolerances, as JSON and as printable lines.
fn scores(
    labels: &StreamLabels,
    detections: &[Detection],
    rate: f64,
    frames: usize,
) -> (serde_json::Value, Vec<String>) {
    let mut out = Vec::new();
    let mut lines = Vec::new();
    for tol in TOLERANCES {
        let s = count_boundaries(&labels.boundaries, detections, rate, tol, frames).scores(tol);
        let matches: Vec<[usize; 2]> = match_boundaries(&labels.boundaries, detections, rate, tol)
            .into_iter()
            .map(|(i, j)| [labels.boundaries[i], detections[j].frame])
            .collect();
        lines.push(format!(
            "±{tol:.1} s: precision {:.3}  recall {:.3}  F1 {:.3}  ({} of {} true, {} detected; over {} under {}){}",
            s.precision,
            s.recall,
            s.f1,
            s.counts.matched,
            s.counts.truth,
            s.counts.detected,
            s.counts.over_segmented,
            s.counts.under_segmented,
            s.mean_delay.map(|d| format!("; mean delay {d:.2} s")).unwrap_or_default()
        ));
        out.push(json!({
            "tolerance": s.tolerance,
            "precision": s.precision,
            "recall": s.recall,
            "f1": s.f1,
            "mean_delay": s.mean_delay,
            "mean_offset": s.mean_offset,
            "counts": {
                "truth": s.counts.truth,
                "detected": s.counts.detected,
                "matched": s.counts.matched,
                "over_segmented": s.counts.over_segmented,
                "under_segmented": s.counts.under_segmented,
            },
            "matches": matches,
        }));
    }
    (json!(out), lines)
}

fn read_labels(path: &Path) -> Result<StreamLabels> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    StreamLabels::from_json(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Runs `mneme segment`.
pub fn run(args: SegmentArgs) -> Result<()> {
    let data = load(&args.input)?;
    let frames = data.rows.len();
    let dim = data.rows.first().map_or(0, |r| r.len());
    if dim == 0 {
        bail!("the input has no frames");
    }
    let mut kl_seg: Option<KlSegmenter> = None;
    let mut window_seg: Option<WindowChangeDetector> = None;
    let seg: &mut dyn Segmenter = match args.method {
        Method::Kl => {
            let mut config = match &args.config {
                Some(path) => {
                    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                    let table: toml::Table = text.parse().with_context(|| format!("parsing {}", path.display()))?;
                    let has_rate = table.contains_key("rate");
                    let mut config: KlConfig = table
                        .try_into()
                        .with_context(|| format!("{}: not a segmenter configuration", path.display()))?;
                    if !has_rate {
                        config.rate = data.rate;
                    }
                    config
                }
                None => KlConfig::at_rate(data.rate),
            };
            if let Some(w) = args.window {
                config.window = w;
            }
            if args.switch_cost.is_some() {
                config.switch_cost = args.switch_cost;
            }
            if args.sigma.is_some() {
                config.sigma = args.sigma;
            }
            let mut kl = KlSegmenter::new(dim, config)?;
            if !args.known.is_empty() {
                kl.set_known_states(known_states(&args.known, data.rate, dim)?)?;
            }
            kl_seg.insert(kl)
        }
        Method::Window => {
            let mut config = WindowChangeConfig { rate: data.rate, ..Default::default() };
            if let Some(w) = args.window {
                config.window = w;
            }
            window_seg.insert(WindowChangeDetector::new(dim, config)?)
        }
    };
    let started = std::time::Instant::now();
    let mut boundaries = Vec::new();
    let mut skipped = 0usize;
    for (i, row) in data.rows.iter().enumerate() {
        if let Err(e) = seg.push(row, &mut boundaries) {
            skipped += 1;
            tracing::warn!("row {i} skipped: {e}");
        }
    }
    seg.flush(&mut boundaries);
    let elapsed = started.elapsed().as_secs_f64();
    let rejected = kl_seg.as_ref().map(KlSegmenter::rejected_switches);
    println!(
        "{frames} frames at {:.1} Hz ({:.1} s), {dim} channels: {} boundaries{} ({:.0}x real time{})",
        data.rate,
        frames as f64 / data.rate,
        boundaries.len(),
        rejected.map(|r| format!(", {r} switches dropped by the verification")).unwrap_or_default(),
        (frames as f64 / data.rate) / elapsed.max(1e-9),
        if skipped > 0 { format!(", {skipped} bad rows skipped") } else { String::new() }
    );
    for b in &boundaries {
        tracing::info!(
            "boundary at frame {} ({:.2} s), decided at {}",
            b.frame,
            b.frame as f64 / data.rate,
            b.decided_at
        );
    }
    let detections: Vec<Detection> =
        boundaries.iter().map(|b| Detection { frame: b.frame, decided_at: b.decided_at }).collect();
    let mut doc = json!({
        "frames": frames,
        "rate": data.rate,
        "method": format!("{:?}", args.method).to_lowercase(),
        "skipped_rows": skipped,
        "rejected_switches": rejected,
        "seconds": elapsed,
        "boundaries": boundaries.iter().map(|b| json!({
            "frame": b.frame,
            "time": b.frame as f64 / data.rate,
            "decided_at": b.decided_at,
            "switch_frame": b.switch_frame,
            "strength": b.strength,
            "previous": state_json(b.previous),
            "next": state_json(b.next),
        })).collect::<Vec<_>>(),
    });
    if let Some(path) = &args.labels {
        let labels = read_labels(path)?;
        if labels.frames != frames {
            bail!("{} describes {} frames, the input has {frames}", path.display(), labels.frames);
        }
        let (s, lines) = scores(&labels, &detections, labels.rate, frames);
        for l in lines {
            println!("{l}");
        }
        doc["scores"] = s;
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Runs `mneme score`.
pub fn run_score(args: ScoreArgs) -> Result<()> {
    let labels = read_labels(&args.labels)?;
    let text =
        std::fs::read_to_string(&args.boundaries).with_context(|| format!("reading {}", args.boundaries.display()))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", args.boundaries.display()))?;
    let Some(list) = doc.get("boundaries").and_then(|b| b.as_array()) else {
        bail!("{}: no \"boundaries\" array", args.boundaries.display());
    };
    let mut detections = Vec::with_capacity(list.len());
    for (i, b) in list.iter().enumerate() {
        let Some(frame) = b.get("frame").and_then(|f| f.as_u64()) else {
            bail!("{}: boundary {i} has no integer \"frame\"", args.boundaries.display());
        };
        let decided_at = b.get("decided_at").and_then(|f| f.as_u64()).unwrap_or(frame);
        detections.push(Detection { frame: frame as usize, decided_at: decided_at as usize });
    }
    let (s, lines) = scores(&labels, &detections, labels.rate, labels.frames);
    for l in lines {
        println!("{l}");
    }
    let mut out = json!({"scores": s});
    // Frame labels (one per row, -1 = none), as written by `mneme learn --json`: label agreement.
    if let Some(fl) = doc.get("frame_labels").and_then(|f| f.as_array()) {
        if fl.len() != labels.frames {
            bail!("{}: {} frame labels for {} frames", args.boundaries.display(), fl.len(), labels.frames);
        }
        let pred: Vec<Option<u64>> = fl.iter().map(|v| v.as_i64().filter(|&x| x >= 0).map(|x| x as u64)).collect();
        let c = mneme_eval::cluster_scores(&labels.labels, &pred);
        println!(
            "frame labels: matched accuracy {:.3}  NMI {:.3}  ARI {:.3}  purity {:.3}  ({} clusters for {} labels)",
            c.matched_accuracy, c.nmi, c.ari, c.purity, c.clusters, c.labels
        );
        out["frame_labels"] = serde_json::to_value(c)?;
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
