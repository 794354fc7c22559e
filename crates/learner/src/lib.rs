//! The on-line learning pipeline: frames in, events out.
//!
//! Feature frames are pushed one at a time; the Kohlmorgen-Lemm segmenter sees them averaged down
//! to about `segment_rate` (its cost per second of stream grows with the square of its rate, so a
//! 1 kHz rig costs what a 120 Hz one does). Each final boundary closes a segment, which is
//! standardised with the segmenter's calibration and inserted into the clustering tree; the
//! primitive it lands in extends the motion graph. The segmenter is scaffolded with the tree's
//! current leaves (one known state per primitive, rebuilt whenever the leaves change), memory is
//! consolidated by rehearsal every `consolidate_every` segments, and while a segment is open a
//! [`Predictor`] ranks the primitives it may be and predicts how it continues (`early_every`).
//! [`GmmLibrary`] is seed 003's GMM library, the second model family and the baseline of the
//! predictor ([`early_eval`] compares them).
//!
//! The whole learned state is a [`Memory`] (tree, graph, segment history, calibration, parameters,
//! counters) that serialises with serde and round-trips exactly, so a learner can stop and resume
//! ([`Learner::from_memory`]). Nothing here does I/O.

use mneme_graph::MotionGraph;
use mneme_segment::{KlCalibration, KlConfig, KlSegmenter, KnownState, SegmentBoundary, Segmenter, check_frame};
use mneme_tree::{EarlyRecognizer, ExemplarId, NodeId, PrimitiveTree, TreeConfig, TreeEvent};
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use library::{
    GmmLibrary, LibraryAssignment, LibraryClass, LibraryConfig, LibraryPrediction, LibraryPrior, TwoLayerLibrary,
    random_trajectories,
};
pub use mneme_graph::{Trajectory, WalkMode, generate};
pub use poses::{GeneratedMotion, PosePipeline};
pub use predict::{Continuation, DEFAULT_ANCHOR_FADE, PredictedPrimitive, Prediction, PredictionPrior, Predictor};
pub use summary::{GraphSummary, NodeSummary, PrimitiveSummary};

pub mod early_eval;
mod library;
mod poses;
mod predict;
mod summary;

/// Version of the [`Memory`] format.
pub const MEMORY_VERSION: u32 = 2;

/// Oldest [`Memory`] version this build reads ([`Memory::upgraded`]): version 1 had no
/// `segment_rate` and segmented at the input rate, which it keeps.
pub const OLDEST_MEMORY_VERSION: u32 = 1;

/// Errors of the pipeline.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum LearnerError {
    /// A configuration value is out of range.
    #[error("invalid learner configuration: {0}")]
    Config(String),
    /// A frame was rejected (wrong dimension, non-finite); the learner is unchanged.
    #[error(transparent)]
    Frame(#[from] mneme_segment::SegmentError),
    /// The tree failed.
    #[error(transparent)]
    Tree(#[from] mneme_tree::TreeError),
    /// Generation failed.
    #[error(transparent)]
    Graph(#[from] mneme_graph::GraphError),
    /// A primitive's model failed (prediction).
    #[error(transparent)]
    Model(#[from] mneme_hmm::HmmError),
    /// A stored memory does not fit (version, dimension).
    #[error("memory: {0}")]
    Memory(String),
    /// A pose or its time was rejected; the pipeline is unchanged.
    #[error("bad input: {0}")]
    Input(String),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, LearnerError>;

/// Every parameter of the pipeline, with defaults that calibrate themselves on the stream. Loadable
/// from TOML (`[segmenter]`, `[tree]` tables and the top-level keys below).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// Frame rate (Hz); copied into the segmenter and tree settings.
    pub rate: f64,
    /// Segmenter parameters (`rate` is overwritten).
    pub segmenter: KlConfig,
    /// Tree parameters (`rate` is overwritten).
    pub tree: TreeConfig,
    /// Consolidate the tree after this many inserted segments (0 = never during the stream).
    pub consolidate_every: usize,
    /// Scaffold the segmenter with the tree's leaves.
    pub scaffold: bool,
    /// Let the segmenter verify its switches (`segmenter.verify_block`) before a segment is cut.
    /// Off by default: it cuts far fewer false segments inside long motions (boundary F1 0.61-0.71
    /// → 0.77-0.81 by the third epoch of the continuous protocol) but also about half as many
    /// segments in a first epoch, so that on a short session primitives form later or not at all
    /// (docs/evaluation.md). When off, `segmenter.verify_block` is ignored.
    pub verify_switches: bool,
    /// Segments shorter than this (s) are not inserted (they still close a segment).
    pub min_segment: f64,
    /// Longest segment kept (s): a longer one is closed at this length.
    pub max_segment: f64,
    /// Report early recognition and prediction every this many frames of an open segment (0 =
    /// never); the daemon publishes each report on its events service.
    pub early_every: usize,
    /// Most known states given to the segmenter (the primitives with the most exemplars): each costs
    /// about as much per frame as the rest of the segmenter.
    pub max_known_states: usize,
    /// Segments are averaged down to about this rate (Hz) before they become HMMs, so that model
    /// cost does not grow with the capture rate (block means of `round(rate / tree_rate)` frames).
    pub tree_rate: f64,
    /// The segmenter sees the stream averaged down to about this rate (Hz; block means of
    /// `round(rate / segment_rate)` frames, boundaries mapped back to input frames): its window
    /// and history are in seconds, so its cost per second grows with the square of its rate.
    pub segment_rate: f64,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            rate: 60.0,
            segmenter: KlConfig::default(),
            tree: TreeConfig::default(),
            consolidate_every: 10,
            scaffold: true,
            verify_switches: false,
            min_segment: 0.4,
            max_segment: 20.0,
            early_every: 0,
            max_known_states: 16,
            tree_rate: 30.0,
            segment_rate: 120.0,
        }
    }
}

impl LearnerConfig {
    /// Defaults at `rate` Hz.
    pub fn at_rate(rate: f64) -> Self {
        Self { rate, ..Self::default() }
    }

    /// Parses a TOML configuration; absent keys keep their defaults, unknown (misspelt) ones are
    /// errors.
    pub fn from_toml(text: &str) -> std::result::Result<Self, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    fn normalised(mut self) -> Result<Self> {
        if !(self.rate.is_finite() && self.rate > 0.0) {
            return Err(LearnerError::Config(format!("rate must be positive, got {}", self.rate)));
        }
        if !(self.min_segment >= 0.0 && self.max_segment > self.min_segment) {
            return Err(LearnerError::Config("need 0 <= min_segment < max_segment".into()));
        }
        if !(self.tree_rate.is_finite() && self.tree_rate > 0.0) {
            return Err(LearnerError::Config("tree_rate must be positive".into()));
        }
        if !(self.segment_rate.is_finite() && self.segment_rate > 0.0) {
            return Err(LearnerError::Config("segment_rate must be positive".into()));
        }
        self.segmenter.rate = self.rate / self.segment_decimation() as f64;
        self.tree.rate = self.rate / self.decimation() as f64;
        Ok(self)
    }

    /// The segmenter's parameters as the learner runs them: the verification off unless
    /// `verify_switches`, and no seen states. The learner's own leaves are its seen segments: they
    /// scaffold the segmenter, and unlike the segmenter's seen states they are in the memory, so a
    /// learner resumed from a snapshot continues exactly as the one that wrote it.
    pub fn segmenter_config(&self) -> KlConfig {
        let mut c = self.segmenter.clone();
        if !self.verify_switches {
            c.verify_block = 0.0;
        }
        c.seen_states = 0;
        c
    }

    /// Frames averaged into one tree frame.
    pub fn decimation(&self) -> usize {
        ((self.rate / self.tree_rate).round() as usize).max(1)
    }

    /// Frames averaged into one segmenter frame.
    pub fn segment_decimation(&self) -> usize {
        ((self.rate / self.segment_rate).round() as usize).max(1)
    }
}

/// One closed segment of the stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SegmentRecord {
    /// Epoch (stream presentation) it belongs to.
    pub epoch: u32,
    /// First frame (index within the epoch).
    pub start: usize,
    /// One past the last frame.
    pub end: usize,
    /// Exemplar it became (None if too short or rejected).
    pub exemplar: Option<ExemplarId>,
    /// Primitive (leaf) it belongs to under the current tree, if any.
    pub primitive: Option<NodeId>,
    /// Node it was placed in.
    pub node: Option<NodeId>,
}

/// Counters of the pipeline.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LearnerCounters {
    /// Frames accepted.
    pub frames: u64,
    /// Frames rejected (bad input).
    pub rejected_frames: u64,
    /// Segments closed.
    pub segments: u64,
    /// Segments inserted into the tree.
    pub inserted: u64,
    /// Segments too short to insert.
    pub too_short: u64,
    /// Segments cut at the maximum length.
    pub truncated: u64,
    /// Times the segmenter's known states were refreshed.
    pub scaffold_refreshes: u64,
}

/// The whole learned state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Memory {
    /// Format version ([`MEMORY_VERSION`]).
    pub version: u32,
    /// Channels per frame.
    pub dim: usize,
    /// Channel names (may be empty).
    pub channels: Vec<String>,
    /// Parameters.
    pub config: LearnerConfig,
    /// Segmenter calibration (standardisation, σ, C), once known.
    pub calibration: Option<KlCalibration>,
    /// The clustering tree.
    pub tree: PrimitiveTree,
    /// The motion graph.
    pub graph: MotionGraph,
    /// Closed segments, oldest first (the latest `max_records` kept).
    pub segments: Vec<SegmentRecord>,
    /// Presentations of the stream completed (the current one has this index).
    pub epochs: u32,
    /// Counters.
    pub counters: LearnerCounters,
}

/// What the pipeline reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LearnerEvent {
    /// A segment closed.
    SegmentClosed {
        /// Its record.
        segment: SegmentRecord,
        /// Frame at which it was decided.
        decided_at: usize,
    },
    /// The segment was recognised as an existing primitive.
    PrimitiveRecognized {
        /// Primitive.
        primitive: NodeId,
        /// Distance path of the descent.
        distances: Vec<f64>,
    },
    /// A new primitive (leaf) was formed.
    PrimitiveCreated {
        /// The new leaf.
        primitive: NodeId,
        /// Its parent.
        parent: NodeId,
    },
    /// A leaf gained a child and is no longer a primitive.
    NodeSplit {
        /// The node.
        node: NodeId,
        /// Its new child.
        child: NodeId,
    },
    /// Nodes merged.
    NodeMerged {
        /// Removed.
        from: Vec<NodeId>,
        /// Kept.
        into: NodeId,
    },
    /// A transition between two primitives was counted.
    TransitionObserved {
        /// From.
        from: NodeId,
        /// To.
        to: NodeId,
    },
    /// Early recognition and prediction of the open segment ([`Predictor`], with the motion graph's
    /// prior given the previous primitive).
    EarlyRecognition {
        /// Frames of the open segment seen.
        frames: usize,
        /// (primitive, probability), best first, at most three.
        ranking: Vec<(NodeId, f64)>,
        /// Expected time left in the best primitive (s), when its chain gives one.
        #[serde(default)]
        remaining: Option<f64>,
        /// The most likely next primitive after the best one, from the graph.
        #[serde(default)]
        next: Option<NodeId>,
        /// How the motion continues ([`Prediction::predicted`]): frames in the learner's units and
        /// rate over the best primitive's expected remainder, the first being the last observed.
        #[serde(default)]
        predicted: Vec<Vec<f64>>,
        /// [`Prediction::novelty`]: nats per tree frame the prefix fits worse than the best
        /// primitive's own sequences (large: a motion the memory has not seen).
        #[serde(default)]
        novelty: f64,
    },
}

/// Where the learner's time went (not part of the memory).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerTiming {
    /// Segmenter (per-frame decoding, including known states).
    pub segmenter: f64,
    /// Encoding and inserting segments.
    pub insert: f64,
    /// Consolidation passes.
    pub consolidate: f64,
    /// Rebuilding the segmenter's known states.
    pub scaffold: f64,
}

/// Keep this many segment records (older ones only matter for the graph, which keeps its counts).
const MAX_RECORDS: usize = 100_000;

/// The on-line learner; see the crate docs.
pub struct Learner {
    memory: Memory,
    segmenter: KlSegmenter,
    /// Raw frames since the current segment's start (bounded by `max_segment`).
    open: Vec<f64>,
    /// Sum of the raw frames of the segmenter's block in progress, and how many there are.
    block_sum: Vec<f64>,
    block_frames: usize,
    /// The block's mean, as the segmenter gets it.
    block_mean: Vec<f64>,
    /// Boundaries of one segmenter step (reused).
    boundaries: Vec<SegmentBoundary>,
    open_start: usize,
    epoch_frame: usize,
    early: Option<Predictor>,
    early_frames: usize,
    last_primitive: Option<NodeId>,
    timing: LearnerTiming,
}

impl Learner {
    /// A learner with empty memory for `dim`-channel frames.
    pub fn new(dim: usize, channels: Vec<String>, config: LearnerConfig) -> Result<Self> {
        let config = config.normalised()?;
        let tree = PrimitiveTree::new(dim, config.tree.clone())?;
        let memory = Memory {
            version: MEMORY_VERSION,
            dim,
            channels,
            config,
            calibration: None,
            tree,
            graph: MotionGraph::new(),
            segments: Vec::new(),
            epochs: 0,
            counters: LearnerCounters::default(),
        };
        Self::from_memory(memory)
    }

    /// Resumes from a stored memory (its calibration and known primitives are reused).
    pub fn from_memory(memory: Memory) -> Result<Self> {
        let memory = memory.upgraded()?;
        if memory.tree.dim() != memory.dim {
            return Err(LearnerError::Memory("tree and memory disagree on the dimension".into()));
        }
        let segmenter = match &memory.calibration {
            Some(c) => KlSegmenter::with_calibration(memory.dim, memory.config.segmenter_config(), c.clone())?,
            None => KlSegmenter::new(memory.dim, memory.config.segmenter_config())?,
        };
        let dim = memory.dim;
        let mut learner = Self {
            memory,
            segmenter,
            open: Vec::new(),
            block_sum: vec![0.0; dim],
            block_frames: 0,
            block_mean: vec![0.0; dim],
            boundaries: Vec::new(),
            open_start: 0,
            epoch_frame: 0,
            early: None,
            early_frames: 0,
            last_primitive: None,
            timing: LearnerTiming::default(),
        };
        learner.refresh_scaffold()?;
        // Rebuilding the known states of a stored memory is not a new refresh.
        learner.memory.counters.scaffold_refreshes -=
            u64::from(learner.memory.calibration.is_some() && learner.memory.config.scaffold);
        Ok(learner)
    }

    /// Seconds spent in each stage since this learner was made.
    pub fn timing(&self) -> LearnerTiming {
        self.timing
    }

    /// The learned state.
    pub fn memory(&self) -> &Memory {
        &self.memory
    }

    /// The learned state, ending the learner (call [`Learner::flush`] first).
    pub fn into_memory(self) -> Memory {
        self.memory
    }

    /// Channels per frame.
    pub fn dim(&self) -> usize {
        self.memory.dim
    }

    /// Feeds one feature frame; events go to `out`. A bad frame is rejected with an error and
    /// counted; the learner is unchanged.
    pub fn push(&mut self, frame: &[f64], out: &mut Vec<LearnerEvent>) -> Result<()> {
        let index = self.epoch_frame;
        if let Err(e) = check_frame(frame, self.memory.dim, index) {
            self.memory.counters.rejected_frames += 1;
            return Err(e.into());
        }
        self.memory.counters.frames += 1;
        self.epoch_frame += 1;
        self.open.extend_from_slice(frame);
        let factor = self.memory.config.segment_decimation();
        self.block_frames += 1;
        if factor == 1 {
            self.block_mean.copy_from_slice(frame);
        } else {
            self.block_sum.iter_mut().zip(frame).for_each(|(s, v)| *s += v);
        }
        if self.block_frames == factor {
            self.segment_block(false)?;
            self.close_boundaries(index, out)?;
        }
        let max_len = (self.memory.config.max_segment * self.memory.config.rate).round() as usize;
        if index + 1 - self.open_start >= max_len {
            self.memory.counters.truncated += 1;
            self.close_segment(index + 1, index, out)?;
        }
        self.early_step(out)?;
        Ok(())
    }

    /// Ends the current presentation of the stream: settles the last boundaries and closes the last
    /// segment. The next push starts a new epoch (frame 0) with the memory kept.
    pub fn flush(&mut self, out: &mut Vec<LearnerEvent>) -> Result<()> {
        let last = self.epoch_frame.saturating_sub(1);
        if self.block_frames > 0 {
            // A last, shorter block (never with a factor of 1, whose blocks are whole frames).
            self.segment_block(false)?;
            self.close_boundaries(last, out)?;
        }
        self.segment_block(true)?;
        self.close_boundaries(last, out)?;
        if self.epoch_frame > self.open_start {
            self.close_segment(self.epoch_frame, last, out)?;
        }
        if self.memory.config.consolidate_every > 0 {
            let events = self.memory.tree.consolidate()?;
            self.apply_tree_events(&events, true, out)?;
        }
        // Known states always match the final tree, so that a learner resumed from this memory
        // continues exactly as this one would.
        self.refresh_scaffold()?;
        self.open.clear();
        self.open_start = 0;
        self.epoch_frame = 0;
        self.last_primitive = None;
        self.memory.epochs += 1;
        Ok(())
    }

    /// Gives the segmenter the mean of the block in progress (or, with `flush`, ends its stream),
    /// collecting its boundaries; takes the calibration once the segmenter has one.
    fn segment_block(&mut self, flush: bool) -> Result<()> {
        let t = std::time::Instant::now();
        let pushed = if flush {
            self.segmenter.flush(&mut self.boundaries);
            Ok(())
        } else {
            if self.memory.config.segment_decimation() > 1 {
                let n = self.block_frames as f64;
                for (m, s) in self.block_mean.iter_mut().zip(&mut self.block_sum) {
                    *m = *s / n;
                    *s = 0.0;
                }
            }
            self.block_frames = 0;
            self.segmenter.push(&self.block_mean, &mut self.boundaries)
        };
        self.timing.segmenter += t.elapsed().as_secs_f64();
        // The frame was checked; a segmenter error here is a bug in the block mean.
        pushed?;
        if self.memory.calibration.is_none()
            && let Some(c) = self.segmenter.calibration()
        {
            self.memory.calibration = Some(c.clone());
            if !flush {
                self.refresh_scaffold()?;
            }
        }
        Ok(())
    }

    /// Closes a segment at each boundary the segmenter reported, in input frames (a segmenter
    /// frame `s` starts at input frame `s · factor`); `index` is the input frame being pushed.
    fn close_boundaries(&mut self, index: usize, out: &mut Vec<LearnerEvent>) -> Result<()> {
        let factor = self.memory.config.segment_decimation();
        let mut boundaries = std::mem::take(&mut self.boundaries);
        for b in boundaries.drain(..) {
            let decided_at = (b.decided_at * factor + factor - 1).min(index);
            self.close_segment((b.frame * factor).max(self.open_start), decided_at, out)?;
        }
        self.boundaries = boundaries;
        Ok(())
    }

    /// Closes the open segment at `end` (exclusive) and learns from it.
    fn close_segment(&mut self, end: usize, decided_at: usize, out: &mut Vec<LearnerEvent>) -> Result<()> {
        if end <= self.open_start {
            return Ok(());
        }
        let dim = self.memory.dim;
        let len = end - self.open_start;
        let raw: Vec<f64> = self.open.drain(..len * dim).collect();
        let mut record = SegmentRecord {
            epoch: self.memory.epochs,
            start: self.open_start,
            end,
            exemplar: None,
            primitive: None,
            node: None,
        };
        self.open_start = end;
        self.memory.counters.segments += 1;
        let factor = self.memory.config.decimation();
        let min_len = ((self.memory.config.min_segment * self.memory.config.rate).round() as usize)
            .max(2 * self.memory.config.tree.min_states * factor);
        let Some(cal) = self.memory.calibration.clone() else {
            // No calibration yet (a stream shorter than the warm-up): nothing to learn from.
            out.push(LearnerEvent::SegmentClosed { segment: record, decided_at });
            self.push_record(record);
            return Ok(());
        };
        if len < min_len {
            self.memory.counters.too_short += 1;
            out.push(LearnerEvent::SegmentClosed { segment: record, decided_at });
            self.push_record(record);
            self.last_primitive = None;
            return Ok(());
        }
        let z = decimate(&raw, dim, factor, &cal);
        let t = std::time::Instant::now();
        let insertion = self.memory.tree.insert(&z)?;
        self.timing.insert += t.elapsed().as_secs_f64();
        self.memory.counters.inserted += 1;
        record.exemplar = Some(insertion.exemplar);
        record.node = Some(insertion.node);
        record.primitive = self.memory.tree.is_primitive(insertion.node).then_some(insertion.node);
        out.push(LearnerEvent::SegmentClosed { segment: record, decided_at });
        if let Some(p) = insertion.placement.primitive
            && record.primitive == Some(p)
        {
            out.push(LearnerEvent::PrimitiveRecognized {
                primitive: p,
                distances: insertion.placement.distances.clone(),
            });
        }
        self.push_record(record);
        let mut events = insertion.events.clone();
        let every = self.memory.config.consolidate_every;
        let consolidated = every > 0 && self.memory.counters.inserted.is_multiple_of(every as u64);
        if consolidated {
            let t = std::time::Instant::now();
            events.extend(self.memory.tree.consolidate()?);
            self.timing.consolidate += t.elapsed().as_secs_f64();
        }
        let previous = self.last_primitive;
        let rebuilt = self.apply_tree_events(&events, consolidated, out)?;
        // The graph follows the segment's (possibly re-labelled) primitive; a rebuild has counted it.
        let now = self.memory.segments.last().and_then(|r| r.primitive);
        let from = if rebuilt {
            let n = self.memory.segments.len();
            (n >= 2 && self.memory.segments[n - 2].epoch == record.epoch)
                .then(|| self.memory.segments[n - 2].primitive)
                .flatten()
        } else {
            previous
        };
        if let (Some(a), Some(b)) = (from, now) {
            if !rebuilt {
                self.memory.graph.observe(a, b);
            }
            out.push(LearnerEvent::TransitionObserved { from: a, to: b });
        }
        self.last_primitive = now;
        if let Some(p) = now {
            self.memory.graph.add_primitive(p);
        }
        self.early = None;
        Ok(())
    }

    fn push_record(&mut self, r: SegmentRecord) {
        self.memory.segments.push(r);
        if self.memory.segments.len() > MAX_RECORDS {
            let excess = self.memory.segments.len() - MAX_RECORDS;
            self.memory.segments.drain(..excess);
        }
    }

    /// Reports tree changes; when the leaves changed or exemplars may have moved (`consolidated`),
    /// re-labels the stored segments, rebuilds the graph and refreshes the segmenter's known states.
    /// Returns whether the graph was rebuilt.
    fn apply_tree_events(
        &mut self,
        events: &[TreeEvent],
        consolidated: bool,
        out: &mut Vec<LearnerEvent>,
    ) -> Result<bool> {
        let mut structural = false;
        for e in events {
            match e {
                TreeEvent::NodeCreated { node, parent, .. } => {
                    structural = true;
                    out.push(LearnerEvent::PrimitiveCreated { primitive: *node, parent: *parent });
                }
                TreeEvent::NodeSplit { node, child } => {
                    structural = true;
                    out.push(LearnerEvent::NodeSplit { node: *node, child: *child });
                }
                TreeEvent::NodeMerged { from, into } => {
                    structural = true;
                    out.push(LearnerEvent::NodeMerged { from: from.clone(), into: *into });
                }
                TreeEvent::NodeMoved { .. } => structural = true,
                TreeEvent::ExemplarDropped { .. } => {}
            }
        }
        if structural || consolidated {
            self.relabel();
        }
        if structural {
            self.refresh_scaffold()?;
        }
        Ok(structural || consolidated)
    }

    /// Segment labels follow their exemplars; segments whose exemplar was forgotten keep their last
    /// label if that primitive still exists.
    fn relabel(&mut self) {
        let tree = &self.memory.tree;
        for r in &mut self.memory.segments {
            if let Some(e) = r.exemplar
                && let Some(node) = tree.node_of(e)
            {
                r.node = Some(node);
                r.primitive = tree.is_primitive(node).then_some(node);
            } else if let Some(p) = r.primitive
                && !tree.is_primitive(p)
            {
                r.primitive = None;
            }
        }
        let labels: Vec<Option<NodeId>> = self.memory.segments.iter().map(|r| r.primitive).collect();
        // Transitions never cross epochs.
        let mut chained = Vec::with_capacity(labels.len() * 2);
        for (i, r) in self.memory.segments.iter().enumerate() {
            if i > 0 && self.memory.segments[i - 1].epoch != r.epoch {
                chained.push(None);
            }
            chained.push(labels[i]);
        }
        self.memory.graph.rebuild(&chained, &tree.primitives());
    }

    /// One known state per primitive, from up to three of its exemplars (in the caller's units).
    fn refresh_scaffold(&mut self) -> Result<()> {
        if !self.memory.config.scaffold {
            return Ok(());
        }
        let t = std::time::Instant::now();
        let r = self.refresh_scaffold_inner();
        self.timing.scaffold += t.elapsed().as_secs_f64();
        r
    }

    fn refresh_scaffold_inner(&mut self) -> Result<()> {
        let Some(cal) = &self.memory.calibration else { return Ok(()) };
        let tree = &self.memory.tree;
        let dim = self.memory.dim;
        // Tree frames to segmenter frames: `num / den` of these per tree frame.
        let (mut num, mut den) = (self.memory.config.decimation(), self.memory.config.segment_decimation());
        let g = gcd(num, den);
        (num, den) = (num / g, den / g);
        let unscale = |z: &[f64]| -> Vec<f64> {
            z.iter()
                .zip(cal.standardizer.mean.iter().zip(&cal.standardizer.scale))
                .map(|(z, (m, s))| z * s + m)
                .collect()
        };
        let mut known = Vec::new();
        let mut chosen = tree.primitives();
        chosen.sort_by_key(|&p| (std::cmp::Reverse(tree.subtree_exemplars(p)), p));
        chosen.truncate(self.memory.config.max_known_states);
        chosen.sort_unstable();
        for p in chosen {
            let node = &tree.nodes()[&p];
            let mut frames: Vec<Vec<f64>> = Vec::new();
            for e in node.exemplars.iter().take(3) {
                let ex = &tree.exemplars()[e];
                // To the segmenter's rate: linear interpolation between tree frames, frame `j` at
                // tree time `j · den / num`.
                let rows: Vec<&[f64]> = ex.frames.chunks_exact(dim).collect();
                for j in 0..rows.len() * num / den {
                    let (i, k) = ((j * den) / num, (j * den) % num);
                    let (row, next) = (rows[i], rows.get(i + 1).unwrap_or(&rows[i]));
                    let a = k as f64 / num as f64;
                    let z: Vec<f64> = row.iter().zip(next.iter()).map(|(x, y)| x + a * (y - x)).collect();
                    frames.push(unscale(&z));
                }
            }
            if frames.len() > self.segmenter.geometry().embedding_span() {
                known.push(KnownState::new(p, frames));
            }
        }
        self.segmenter.set_known_states(known)?;
        self.memory.counters.scaffold_refreshes += 1;
        Ok(())
    }

    fn early_step(&mut self, out: &mut Vec<LearnerEvent>) -> Result<()> {
        let every = self.memory.config.early_every;
        if every == 0 || !self.memory.tree.has_primitives() || self.memory.calibration.is_none() {
            return Ok(());
        }
        let dim = self.memory.dim;
        if self.early.is_none() {
            // A predictor for this segment (following the last primitive), caught up with the open
            // frames; rebuilt whenever a segment closes, so it always sees the current primitives.
            let mut p = Predictor::new(&self.memory, self.last_primitive, PredictionPrior::Graph)?;
            for row in self.open.chunks_exact(dim) {
                p.push(row)?;
            }
            self.early = Some(p);
        } else if let Some(p) = &mut self.early {
            p.push(&self.open[self.open.len() - dim..])?;
        }
        let p = self.early.as_ref().expect("predictor");
        self.early_frames = p.observed_frames();
        if self.early_frames > 0 && self.early_frames.is_multiple_of(every) {
            let prediction = p.predict(None)?;
            out.push(LearnerEvent::EarlyRecognition {
                frames: self.early_frames,
                ranking: prediction.ranking.iter().take(3).map(|x| (x.primitive, x.probability)).collect(),
                remaining: prediction.remaining,
                next: prediction
                    .next_primitives
                    .iter()
                    .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
                    .map(|x| x.0),
                predicted: prediction.predicted.chunks_exact(dim).map(<[f64]>::to_vec).collect(),
                novelty: prediction.novelty,
            });
        }
        Ok(())
    }
}

impl Memory {
    /// This memory in the current format ([`MEMORY_VERSION`]), from any version back to
    /// [`OLDEST_MEMORY_VERSION`], behaving as it did: a version-1 memory keeps segmenting at its
    /// input rate (`segment_rate = rate`).
    pub fn upgraded(mut self) -> Result<Self> {
        match self.version {
            MEMORY_VERSION => Ok(self),
            1 => {
                self.config.segment_rate = self.config.rate;
                self.config = self.config.normalised()?;
                self.version = MEMORY_VERSION;
                Ok(self)
            }
            v => Err(LearnerError::Memory(format!(
                "unsupported version {v} (this build reads {OLDEST_MEMORY_VERSION} to {MEMORY_VERSION})"
            ))),
        }
    }

    /// Frame labels of one epoch's segments (`frames` rows): each row gets the primitive of the
    /// segment it belongs to, -1 where none applies.
    pub fn frame_labels(&self, epoch: u32, frames: usize) -> Vec<i64> {
        let mut labels = vec![-1i64; frames];
        for r in self.segments.iter().filter(|r| r.epoch == epoch) {
            if let Some(p) = r.primitive {
                for l in labels.iter_mut().take(r.end.min(frames)).skip(r.start) {
                    *l = p as i64;
                }
            }
        }
        labels
    }

    /// Frames in the caller's units (row-major, `dim` channels) as the tree sees them: standardised
    /// with the calibration and averaged down to the tree rate.
    fn tree_frames(&self, raw: &[f64]) -> Result<Vec<f64>> {
        if self.dim == 0 || raw.is_empty() || !raw.len().is_multiple_of(self.dim) {
            return Err(LearnerError::Input(format!(
                "{} values are not a whole number of {}-channel frames",
                raw.len(),
                self.dim
            )));
        }
        if let Some(i) = raw.iter().position(|v| !v.is_finite()) {
            return Err(LearnerError::Input(format!("frame {} channel {} is not finite", i / self.dim, i % self.dim)));
        }
        let Some(cal) = &self.calibration else {
            return Err(LearnerError::Input("nothing learned yet (no calibration)".into()));
        };
        Ok(decimate(raw, self.dim, self.config.decimation(), cal))
    }

    /// Inserts one whole, already cut segment (raw frames) into the tree, as the learner inserts
    /// the segments it closes, consolidating at the configured cadence; the motion graph is left
    /// alone (no transition is implied). For protocols that present motions one by one (seed 003).
    /// Needs a calibration.
    pub fn insert_segment(&mut self, raw: &[f64]) -> Result<mneme_tree::Insertion> {
        let z = self.tree_frames(raw)?;
        let insertion = self.tree.insert(&z)?;
        self.counters.inserted += 1;
        let every = self.config.consolidate_every;
        if every > 0 && self.counters.inserted.is_multiple_of(every as u64) {
            self.tree.consolidate()?;
        }
        for p in self.tree.primitives() {
            self.graph.add_primitive(p);
        }
        Ok(insertion)
    }

    /// Recognition without insertion: descends the tree with a whole motion (raw frames) and
    /// returns the node path, the distances and the primitive reached.
    pub fn recognize(&self, raw: &[f64]) -> Result<mneme_tree::Placement> {
        let z = self.tree_frames(raw)?;
        Ok(self.tree.recognize(&z)?)
    }

    /// Early recognition of a partly observed motion (raw frames, from its start): every primitive
    /// ranked by the length-normalised forward log-likelihood of the prefix, best first.
    pub fn early_recognize(&self, raw: &[f64]) -> Result<Vec<mneme_tree::RankedPrimitive>> {
        let z = self.tree_frames(raw)?;
        let mut r = EarlyRecognizer::new(&self.tree)?;
        for row in z.chunks_exact(self.dim) {
            r.push(row)?;
        }
        Ok(r.ranking().to_vec())
    }

    /// Generates `steps` primitives of motion from `start` following the graph, in the caller's
    /// units (unstandardised).
    pub fn generate(&self, start: NodeId, steps: usize, mode: WalkMode, blend: f64) -> Result<Trajectory> {
        let walk = self.graph.walk(start, steps, mode)?;
        let mut t = generate(&self.tree, &walk, blend)?;
        if let Some(cal) = &self.calibration {
            for row in t.frames.chunks_exact_mut(self.dim) {
                for (c, v) in row.iter_mut().enumerate() {
                    *v = *v * cal.standardizer.scale[c] + cal.standardizer.mean[c];
                }
            }
        }
        Ok(t)
    }
}

/// Greatest common divisor.
fn gcd(a: usize, b: usize) -> usize {
    if b == 0 { a } else { gcd(b, a % b) }
}

/// Standardises `raw` (row-major, `dim` channels) and averages blocks of `factor` frames (a last,
/// shorter block is averaged over what it has).
fn decimate(raw: &[f64], dim: usize, factor: usize, cal: &KlCalibration) -> Vec<f64> {
    let mut out = vec![0.0; (raw.len() / dim).div_ceil(factor) * dim];
    for (block, o) in raw.chunks(factor * dim).zip(out.chunks_exact_mut(dim)) {
        block_mean(block, cal, o);
    }
    out
}

/// Mean of the standardised frames of `block` (row-major, `out.len()` channels), into `out`.
fn block_mean(block: &[f64], cal: &KlCalibration, out: &mut [f64]) {
    let dim = out.len();
    let rows = (block.len() / dim) as f64;
    out.iter_mut().for_each(|o| *o = 0.0);
    for row in block.chunks_exact(dim) {
        cal.standardizer.accumulate(row, out);
    }
    out.iter_mut().for_each(|o| *o /= rows);
}
