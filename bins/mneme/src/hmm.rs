//! `mneme hmm fit` and `mneme hmm score`: HMMs on feature files, for scripts and peer comparisons.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand, ValueEnum};
use mneme_hmm::{Covariance, GaussianHmm, GaussianPrior, ParamSet, Sequences, Tolerance, Topology, TrainConfig};

/// HMM subcommands.
#[derive(Subcommand, Debug)]
pub enum HmmCommand {
    /// Train a Gaussian HMM on a feature file with Baum-Welch.
    Fit(FitArgs),
    /// Score, decode and time a trained model on a feature file.
    Score(ScoreArgs),
}

/// Covariance structure.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum CovarianceArg {
    /// One variance per channel.
    Diag,
    /// Full covariance matrices.
    Full,
}

/// Transition topology.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum TopologyArg {
    /// Every transition allowed.
    Ergodic,
    /// Stay or go to the next state.
    LeftToRight,
    /// Left-to-right that may skip one state.
    LeftToRightSkip,
}

/// Input data options shared by both subcommands.
#[derive(Args, Debug)]
pub struct DataArgs {
    /// Feature file: CSV (header of channel names, optional first column `time`) or NPY (T x D).
    #[arg(long)]
    pub input: PathBuf,
    /// Sequence lengths, comma-separated (default: the whole file is one sequence).
    #[arg(long, value_delimiter = ',')]
    pub lengths: Vec<usize>,
}

/// Arguments of `mneme hmm fit`.
#[derive(Args, Debug)]
pub struct FitArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Number of hidden states (ignored with --init-from).
    #[arg(long, default_value_t = 5)]
    pub states: usize,
    /// Covariance structure (ignored with --init-from).
    #[arg(long, value_enum, default_value_t = CovarianceArg::Diag)]
    pub covariance: CovarianceArg,
    /// Topology (ignored with --init-from).
    #[arg(long, value_enum, default_value_t = TopologyArg::LeftToRight)]
    pub topology: TopologyArg,
    /// Start from this model (JSON, as written by --out); combine with --init-params "".
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// Parameters to initialise before training (hmmlearn letters s, t, m, c).
    #[arg(long, default_value = "stmc")]
    pub init_params: String,
    /// Parameters updated by training (hmmlearn letters).
    #[arg(long, default_value = "stmc")]
    pub params: String,
    /// Iteration cap.
    #[arg(long, default_value_t = 30)]
    pub iterations: usize,
    /// Stop when the log-likelihood gain is below this (relative to |log-likelihood|, or absolute
    /// with --absolute-tol); a negative value runs every iteration.
    #[arg(long, default_value_t = 1e-6, allow_negative_numbers = true)]
    pub tol: f64,
    /// Treat --tol as an absolute gain, as hmmlearn does.
    #[arg(long)]
    pub absolute_tol: bool,
    /// Use hmmlearn's M-step exactly (its priors, no extra variance floor).
    #[arg(long)]
    pub hmmlearn_priors: bool,
    /// Seed of the initialisation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Train on one thread.
    #[arg(long)]
    pub single_thread: bool,
    /// Run the fit this many times from the same start, for timing: the first fit in a process
    /// also pays for its buffers' first touch; the report gives every fit's time per iteration.
    #[arg(long, default_value_t = 1)]
    pub repeats: usize,
    /// Where to write the trained model (JSON).
    #[arg(long)]
    pub out: PathBuf,
    /// Where to write the training report (JSON: history, iterations, timing).
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Arguments of `mneme hmm score`.
#[derive(Args, Debug)]
pub struct ScoreArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// The model (JSON, as written by `mneme hmm fit --out`).
    #[arg(long)]
    pub model: PathBuf,
    /// Repeat scoring and decoding this many times for timing (the report gives the mean and the
    /// best).
    #[arg(long, default_value_t = 1)]
    pub repeats: usize,
    /// Where to write the result (JSON: log-likelihood, Viterbi path and score, timing).
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Reads a feature file into a row-major buffer and its dimension.
pub fn read_features(path: &Path) -> Result<(Vec<f64>, usize)> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let rows = match path.extension().and_then(|e| e.to_str()) {
        Some("npy") => mneme_eval::read_npy(std::io::BufReader::new(file))
            .with_context(|| format!("reading {}", path.display()))?,
        Some("csv") => {
            mneme_eval::read_csv(std::io::BufReader::new(file))
                .with_context(|| format!("reading {}", path.display()))?
                .rows
        }
        _ => bail!("--input must end in .csv or .npy: {}", path.display()),
    };
    let dim = rows.first().map_or(0, |r| r.len());
    if dim == 0 {
        bail!("{} has no frames", path.display());
    }
    Ok((rows.into_iter().flatten().collect(), dim))
}

fn lengths_or_all(lengths: &[usize], frames: usize) -> Vec<usize> {
    if lengths.is_empty() { vec![frames] } else { lengths.to_vec() }
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    std::fs::write(path, serde_json::to_string(value)?).with_context(|| format!("writing {}", path.display()))
}

pub fn run(cmd: HmmCommand) -> Result<()> {
    match cmd {
        HmmCommand::Fit(args) => fit(args),
        HmmCommand::Score(args) => score(args),
    }
}

fn fit(args: FitArgs) -> Result<()> {
    let (data, dim) = read_features(&args.data.input)?;
    let lengths = lengths_or_all(&args.data.lengths, data.len() / dim);
    let seqs = Sequences::new(&data, dim, &lengths)?;
    let mut model = match &args.init_from {
        Some(p) => serde_json::from_str::<GaussianHmm>(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing model {}", p.display()))?,
        None => {
            let cov = match args.covariance {
                CovarianceArg::Diag => Covariance::Diagonal,
                CovarianceArg::Full => Covariance::Full,
            };
            let topo = match args.topology {
                TopologyArg::Ergodic => Topology::Ergodic,
                TopologyArg::LeftToRight => Topology::LeftToRight,
                TopologyArg::LeftToRightSkip => Topology::LeftToRightSkip,
            };
            GaussianHmm::new(args.states, dim, cov, topo)?
        }
    };
    let tolerance = if args.tol < 0.0 {
        Tolerance::Absolute(f64::NEG_INFINITY)
    } else if args.absolute_tol {
        Tolerance::Absolute(args.tol)
    } else {
        Tolerance::Relative(args.tol)
    };
    let config = TrainConfig {
        max_iter: args.iterations,
        tolerance,
        update: ParamSet::from_letters(&args.params)?,
        initialize: ParamSet::from_letters(&args.init_params)?,
        seed: args.seed,
        parallel: !args.single_thread,
        ..TrainConfig::default()
    };
    let prior = if args.hmmlearn_priors { GaussianPrior::hmmlearn() } else { GaussianPrior::default() };
    // Every repeat starts from the same model; training is deterministic, so all end the same.
    let start = model.clone();
    warm_thread_pool();
    let mut per_fit = Vec::with_capacity(args.repeats.max(1));
    let mut report = None;
    for _ in 0..args.repeats.max(1) {
        model = start.clone();
        let started = Instant::now();
        report = Some(model.fit(&seqs, &config, &prior)?);
        per_fit.push(started.elapsed().as_secs_f64());
    }
    let report = report.expect("at least one fit");
    let seconds = per_fit[0];
    let per_iteration: Vec<f64> = per_fit.iter().map(|s| s / report.iterations as f64).collect();
    let best = per_iteration.iter().copied().fold(f64::INFINITY, f64::min);
    std::fs::write(&args.out, serde_json::to_string(&model)?)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{model}: {} iterations ({}), final log-likelihood {:.6}, {:.3} ms per iteration",
        report.iterations,
        if report.converged { "converged" } else { "iteration cap" },
        report.history.last().copied().unwrap_or(f64::NAN),
        1e3 * seconds / report.iterations as f64
    );
    if per_fit.len() > 1 {
        println!("best of {} fits: {:.3} ms per iteration", per_fit.len(), 1e3 * best);
    }
    if let Some(path) = &args.json {
        write_json(
            path,
            &serde_json::json!({
                "frames": seqs.frames(), "dim": dim, "sequences": seqs.len(),
                "history": report.history, "iterations": report.iterations, "converged": report.converged,
                "seconds": seconds, "seconds_per_iteration": seconds / report.iterations as f64,
                "repeat_seconds_per_iteration": per_iteration, "best_seconds_per_iteration": best,
            }),
        )?;
    }
    Ok(())
}

/// Starts the thread pool before anything is timed (one empty task on each of its threads), as a
/// Python session has its BLAS threads from `import numpy` on: the timings are of the work, not of
/// spawning threads in a fresh process.
fn warm_thread_pool() {
    rayon::broadcast(|_| ());
}

fn score(args: ScoreArgs) -> Result<()> {
    let model: GaussianHmm = serde_json::from_str(
        &std::fs::read_to_string(&args.model).with_context(|| format!("reading {}", args.model.display()))?,
    )
    .with_context(|| format!("parsing model {}", args.model.display()))?;
    let (data, dim) = read_features(&args.data.input)?;
    let lengths = lengths_or_all(&args.data.lengths, data.len() / dim);
    let seqs = Sequences::new(&data, dim, &lengths)?;
    let repeats = args.repeats.max(1);
    warm_thread_pool();
    // Each call timed on its own: the mean over the repeats and the best one.
    let mut ll = 0.0;
    let mut score_times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let started = Instant::now();
        ll = model.score(&seqs)?;
        score_times.push(started.elapsed().as_secs_f64());
    }
    let mut decoded = (0.0, Vec::new());
    let mut decode_times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let started = Instant::now();
        decoded = model.decode(&seqs)?;
        decode_times.push(started.elapsed().as_secs_f64());
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let (score_s, decode_s) = (mean(&score_times), mean(&decode_times));
    println!(
        "log-likelihood {ll:.6} ({:.4} per frame), Viterbi log-probability {:.6}; score {:.3} ms, decode {:.3} ms",
        ll / seqs.frames() as f64,
        decoded.0,
        1e3 * score_s,
        1e3 * decode_s
    );
    if let Some(path) = &args.json {
        write_json(
            path,
            &serde_json::json!({
                "frames": seqs.frames(), "log_likelihood": ll, "viterbi_logprob": decoded.0, "viterbi_path": decoded.1,
                "score_seconds": score_s, "decode_seconds": decode_s,
                "score_best_seconds": best(&score_times), "decode_best_seconds": best(&decode_times),
                "score_repeat_seconds": score_times, "decode_repeat_seconds": decode_times,
            }),
        )?;
    }
    Ok(())
}
