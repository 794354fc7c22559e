//! `mneme stream`: write an evaluation stream and its ground truth.

use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use mneme_eval::{StreamConfig, StreamLabels, build_stream, shuffled_order, write_csv, write_npy};
use mneme_kinematics::{FeatureSpec, MarkerSet, Model, RootFeatures, nalgebra::Isometry3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Which root channels the features carry.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FeatureKind {
    /// Heading-invariant root (height, tilt, body-frame velocity, yaw rate) plus joints.
    Heading,
    /// World root position and rotation vector plus joints (invertible per frame).
    Full,
    /// Joints only.
    Joints,
    /// Positions of the 47 virtual markers of the default set (141 channels), relative to the root's
    /// horizontal position and heading: what a learner fed by a mocap rig's markers sees. --noise
    /// is in metres here.
    Markers,
}

/// Arguments of `mneme stream`.
#[derive(Args, Debug)]
pub struct StreamArgs {
    /// DeepMimic clip files, played in this order (or shuffled with --shuffle).
    #[arg(long, num_args = 1.., required = true)]
    pub clips: Vec<PathBuf>,
    /// Output stream: `.csv` (header of channel names, first column `time` in s) or `.npy` (T x D f8).
    #[arg(long)]
    pub out: PathBuf,
    /// Ground-truth labels file (JSON); default: next to --out as `<stem>.labels.json`.
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// URDF of the body; default: the bundled humanoid.
    #[arg(long)]
    pub urdf: Option<PathBuf>,
    /// Length scale applied to --urdf.
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Output frame rate (Hz).
    #[arg(long, default_value_t = 60.0)]
    pub rate: f64,
    /// Cross-fade between consecutive clips (s).
    #[arg(long, default_value_t = 0.4)]
    pub blend: f64,
    /// Time-warp range: each clip plays at a speed in [1 - warp, 1 + warp].
    #[arg(long, default_value_t = 0.0)]
    pub warp: f64,
    /// Cycles per looping clip: `N` or `MIN:MAX` (drawn uniformly).
    #[arg(long, default_value = "1")]
    pub cycles: String,
    /// Standard deviation of Gaussian noise added to every feature channel.
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Present the clips in a random order (a new permutation per pass, no clip twice in a row).
    #[arg(long)]
    pub shuffle: bool,
    /// How many times the clip list is presented.
    #[arg(long, default_value_t = 1)]
    pub passes: usize,
    /// Feature layout.
    #[arg(long, value_enum, default_value_t = FeatureKind::Heading)]
    pub features: FeatureKind,
}

fn parse_cycles(text: &str) -> Result<(usize, usize)> {
    let parse = |s: &str| s.trim().parse::<usize>().with_context(|| format!("--cycles: '{s}' is not a whole number"));
    match text.split_once(':') {
        Some((a, b)) => Ok((parse(a)?, parse(b)?)),
        None => {
            let n = parse(text)?;
            Ok((n, n))
        }
    }
}

/// Labels path next to `out`.
pub fn default_labels_path(out: &Path) -> PathBuf {
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "stream".into());
    out.with_file_name(format!("{stem}.labels.json"))
}

pub fn run(args: StreamArgs) -> Result<()> {
    let model = crate::inputs::model(args.urdf.as_deref(), args.scale, true)?;
    let clips = crate::inputs::clips(&model, &args.clips)?;
    let (min_cycles, max_cycles) = parse_cycles(&args.cycles)?;
    let config = StreamConfig {
        rate: args.rate,
        blend: args.blend,
        min_cycles,
        max_cycles,
        warp: args.warp,
        noise: args.noise,
        seed: args.seed,
    };
    let order: Vec<usize> = if args.shuffle {
        shuffled_order(clips.len(), args.passes, args.seed)
    } else {
        (0..args.passes).flat_map(|_| 0..clips.len()).collect()
    };
    let root = match args.features {
        FeatureKind::Heading => RootFeatures::HeadingInvariant,
        FeatureKind::Full => RootFeatures::Full,
        FeatureKind::Joints => RootFeatures::None,
        FeatureKind::Markers => RootFeatures::HeadingInvariant,
    };
    let spec = FeatureSpec::new(&model, root);
    let stream = match args.features {
        FeatureKind::Markers => {
            let mut stream =
                build_stream(&model, &clips, &order, &spec, &StreamConfig { noise: 0.0, ..config.clone() })?;
            marker_features(&model, &mut stream, config.noise, config.seed)?;
            stream
        }
        _ => build_stream(&model, &clips, &order, &spec, &config)?,
    };
    let labels_path = args.labels.clone().unwrap_or_else(|| default_labels_path(&args.out));
    write_stream_files(&args.out, &labels_path, &stream, &config)?;
    println!(
        "wrote {} frames x {} channels at {} Hz ({:.1} s, {} segments, {} boundaries) to {} and {}",
        stream.len(),
        stream.channels.len(),
        stream.rate,
        stream.len() as f64 / stream.rate,
        stream.segments.len(),
        stream.boundaries.len(),
        args.out.display(),
        labels_path.display()
    );
    Ok(())
}

/// Replaces the stream's features by the default marker set's heading-frame positions (clean poses
/// in, then Gaussian noise of `noise` metres, seeded like the stream builder's feature noise).
fn marker_features(model: &Model, stream: &mut mneme_eval::Stream, noise: f64, seed: u64) -> Result<()> {
    let set = MarkerSet::from_collision_geometry(model)?;
    let mut links = vec![Isometry3::identity(); model.links.len()];
    let normal = Normal::new(0.0, noise).context("--noise")?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(0x9e37_79b9_7f4a_7c15));
    stream.features = stream
        .poses
        .iter()
        .map(|pose| {
            model.forward_kinematics(pose, &mut links)?;
            let mut row = vec![0.0; 3 * set.len()];
            set.heading_frame_positions(&links, &pose.root, &model.up, &mut row)?;
            if noise > 0.0 {
                row.iter_mut().for_each(|v| *v += normal.sample(&mut rng));
            }
            Ok(row)
        })
        .collect::<Result<_>>()?;
    stream.channels = set.feature_names();
    Ok(())
}

/// Writes the stream (format by extension) and its labels file.
pub fn write_stream_files(
    out: &Path,
    labels_path: &Path,
    stream: &mneme_eval::Stream,
    config: &StreamConfig,
) -> Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut w = BufWriter::new(file);
    match out.extension().and_then(|e| e.to_str()) {
        Some("csv") => write_csv(&mut w, &stream.channels, &stream.times, &stream.features)?,
        Some("npy") => write_npy(&mut w, &stream.features)?,
        _ => bail!("--out must end in .csv or .npy: {}", out.display()),
    }
    use std::io::Write;
    w.flush().with_context(|| format!("writing {}", out.display()))?;
    let labels = StreamLabels::of(stream, config);
    std::fs::write(labels_path, serde_json::to_string(&labels)?)
        .with_context(|| format!("writing {}", labels_path.display()))?;
    Ok(())
}
