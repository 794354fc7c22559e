//! `mneme predict`: show a learned memory the first fraction of a motion and write what it predicts
//! (the ranking of its primitives, the continuation, the primitives likely to follow), scored
//! against the rest of the file by DTW.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use mneme_learner::{Memory, PredictionPrior, Predictor};
use serde_json::json;

use crate::segment::{InputArgs, load};

/// Prior over primitives of the ranking.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PriorArg {
    /// The motion graph given --previous (uniform without it).
    Graph,
    /// Uniform.
    Uniform,
}

/// Arguments of `mneme predict`.
#[derive(Args, Debug)]
pub struct PredictArgs {
    /// The memory: JSON from `mneme learn --memory-out`, an MCAP file holding a memory (a replay
    /// result or a snapshot), or a snapshot directory.
    #[arg(long)]
    pub memory: PathBuf,
    #[command(flatten)]
    pub input: InputArgs,
    /// Fraction of the motion shown to the memory (0 < f < 1).
    #[arg(long)]
    pub observed: f64,
    /// Predict this many seconds ahead (default: the best primitive's expected remainder).
    #[arg(long)]
    pub horizon: Option<f64>,
    /// The primitive that preceded the motion (for the graph prior).
    #[arg(long)]
    pub previous: Option<u64>,
    /// Prior of the ranking.
    #[arg(long, value_enum, default_value_t = PriorArg::Graph)]
    pub prior: PriorArg,
    /// Sakoe-Chiba band of the DTW against the truth (frames; default unrestricted).
    #[arg(long)]
    pub band: Option<usize>,
    /// Where to write the prediction (JSON).
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn read_memory(path: &std::path::Path) -> Result<Memory> {
    if path.extension().is_some_and(|e| e == "json") {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        return serde_json::from_str(&text).with_context(|| format!("parsing memory {}", path.display()));
    }
    crate::replay::load_memory(path)
}

/// Runs `mneme predict`.
pub fn run(args: PredictArgs) -> Result<()> {
    if !(args.observed > 0.0 && args.observed < 1.0) {
        bail!("--observed must be a fraction strictly between 0 and 1, got {}", args.observed);
    }
    let memory = read_memory(&args.memory)?;
    let data = load(&args.input)?;
    let n = data.rows.len();
    let dim = data.rows.first().map_or(0, |r| r.len());
    if dim != memory.dim {
        bail!("the memory was learned on {} channels, the input has {dim}", memory.dim);
    }
    if (memory.config.rate - data.rate).abs() > 1e-9 * data.rate {
        bail!("the memory was learned at {} Hz, the input is at {} Hz", memory.config.rate, data.rate);
    }
    let observed = ((args.observed * n as f64).round() as usize).clamp(1, n.saturating_sub(1).max(1));
    let prior = match args.prior {
        PriorArg::Graph => PredictionPrior::Graph,
        PriorArg::Uniform => PredictionPrior::Uniform,
    };
    let mut predictor = Predictor::new(&memory, args.previous, prior)?;
    let mut skipped = 0usize;
    for (i, row) in data.rows[..observed].iter().enumerate() {
        if let Err(e) = predictor.push(row) {
            skipped += 1;
            tracing::warn!("row {i} skipped: {e}");
        }
    }
    let started = std::time::Instant::now();
    let prediction = predictor.predict(args.horizon)?;
    let seconds = started.elapsed().as_secs_f64();
    let rest: Vec<f64> = data.rows[observed..].iter().flatten().copied().collect();
    let dtw = if rest.is_empty() {
        None
    } else {
        Some(mneme_eval::dtw(&prediction.predicted, &rest, dim, args.band)?.mean())
    };
    let best = prediction.ranking[0];
    let frames = prediction.predicted.len() / dim;
    println!(
        "{observed} of {n} frames observed ({:.0} %): primitive {} ({:.0} %), {frames} frames predicted ({:.2} s){}; next: {}{}",
        100.0 * observed as f64 / n as f64,
        best.primitive,
        100.0 * best.probability,
        frames as f64 / data.rate,
        dtw.map_or(String::new(), |d| format!(", DTW to the truth {d:.4}")),
        if prediction.next_primitives.is_empty() {
            "-".to_string()
        } else {
            prediction
                .next_primitives
                .iter()
                .map(|(p, pr)| format!("{p} ({:.0} %)", 100.0 * pr))
                .collect::<Vec<_>>()
                .join(", ")
        },
        if skipped > 0 { format!("; {skipped} bad rows skipped") } else { String::new() }
    );
    if let Some(path) = &args.json {
        let doc = json!({
            "observed_frames": observed,
            "total_frames": n,
            "rate": data.rate,
            "ranking": prediction.ranking.iter().map(|r| json!({"primitive": r.primitive, "score": r.score, "probability": r.probability})).collect::<Vec<_>>(),
            "predicted": prediction.predicted.chunks_exact(dim).collect::<Vec<_>>(),
            "next_primitives": prediction.next_primitives.iter().map(|(p, pr)| json!({"primitive": p, "probability": pr})).collect::<Vec<_>>(),
            "remaining_seconds": prediction.remaining,
            "confidence": prediction.confidence,
            "novelty": prediction.novelty,
            "dtw_to_truth": dtw,
            "predict_seconds": seconds,
        });
        std::fs::write(path, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
