//! `mneme`: the command-line tool over mneme's libraries.
//!
//! Subcommands build evaluation streams from real clips (`stream`), train and score HMMs on feature
//! files (`hmm`), segment and learn from feature streams (`segment`, `score`, `learn`), record,
//! replay and inspect MCAP files (`record`, `replay`, `inspect`), perform motion on the physics
//! humanoid (`play`), and run the main job on the
//! bundled data (`demo`). The binary owns argument parsing, logging and exit codes; all the work is
//! done by the library crates.

mod bus;
mod demo;
mod hmm;
mod inputs;
mod inspect;
mod learn;
mod play;
mod predict;
mod record;
mod replay;
mod report;
mod segment;
mod stream;

use clap::{Parser, Subcommand};

/// Learns motion primitives from a person's movement, on-line and without labels.
#[derive(Parser, Debug)]
#[command(name = "mneme", version, about, long_about = None)]
struct Cli {
    /// Log level filter (error, warn, info, debug, trace), or a tracing env-filter directive.
    #[arg(long, global = true, default_value = "warn", env = "MNEME_LOG")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Build an evaluation stream from clips, with exact ground truth, as CSV or NPY plus labels.
    Stream(stream::StreamArgs),
    /// Run the main job on the bundled data and print what it found.
    Demo(demo::DemoArgs),
    /// Train and score hidden Markov models on feature files.
    #[command(subcommand)]
    Hmm(hmm::HmmCommand),
    /// Segment a feature stream on-line (Kohlmorgen-Lemm, default parameters) and print or write the
    /// boundaries; with --labels, score them.
    Segment(segment::SegmentArgs),
    /// Score boundary detections (any method's, as JSON) against ground-truth labels.
    Score(segment::ScoreArgs),
    /// Learn motion primitives and their transitions on-line from a stream (one or more epochs).
    Learn(learn::LearnArgs),
    /// Show a memory the first fraction of a motion: rank its primitives, predict the rest (and
    /// the primitives likely to follow), and score the prediction against the rest of the file.
    Predict(predict::PredictArgs),
    /// Convert motion data (DeepMimic clips, pose feature tables) into an MCAP pose recording that
    /// Foxglove shows as a moving humanoid.
    Record(record::RecordArgs),
    /// Run the learner over an MCAP pose recording as the daemon would, and write segments, events,
    /// the humanoid with its primitives and the final memory to an MCAP file.
    Replay(replay::ReplayArgs),
    /// Show what an MCAP file holds: channels, counts, time range, damage, and a memory's tree and
    /// graph.
    Inspect(inspect::InspectArgs),
    /// Perform a recorded clip or motion generated from a memory on the physics humanoid (rapier),
    /// print the tracking error and real-time factor, and write the simulation as MCAP.
    Play(play::PlayArgs),
    /// Render a replay result as one self-contained HTML page with SVG figures.
    Report(report::ReportArgs),
    /// Stream a recording's poses into a running mnemed at the recorded rate (or as fast as it takes them).
    Publish(bus::PublishArgs),
    /// Ask a running mnemed for its status (and optionally a snapshot).
    Status(bus::StatusArgs),
    /// Print a running mnemed's learner events as they happen.
    Watch(bus::WatchArgs),
    /// Ask a running mnemed about its memory: a primitive, the tree or the graph (JSON).
    Query(bus::QueryArgs),
    /// Ask a running mnemed to generate motion from its memory and perform it on the physics humanoid.
    Generate(bus::GenerateArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let filter =
        tracing_subscriber::EnvFilter::try_new(&cli.log).unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    let result = match cli.command {
        Command::Stream(args) => stream::run(args),
        Command::Demo(args) => demo::run(args),
        Command::Hmm(cmd) => hmm::run(cmd),
        Command::Segment(args) => segment::run(args),
        Command::Score(args) => segment::run_score(args),
        Command::Learn(args) => learn::run(args),
        Command::Predict(args) => predict::run(args),
        Command::Record(args) => record::run(args),
        Command::Replay(args) => replay::run(args),
        Command::Inspect(args) => inspect::run(args),
        Command::Report(args) => report::run(args),
        Command::Play(args) => play::run(args),
        Command::Publish(args) => bus::publish(args),
        Command::Status(args) => bus::status(args),
        Command::Watch(args) => bus::watch(args),
        Command::Generate(args) => bus::generate(args),
        Command::Query(args) => bus::query(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mneme: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
