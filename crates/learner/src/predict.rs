//! Early recognition and prediction of the motion in progress (seed 003's early prediction, on
//! mneme's primitives): while a motion is observed, every primitive's group model runs an
//! incremental forward filter over the prefix, the primitives are ranked by the length-normalised
//! log-likelihood plus the log prior of the motion graph given the previous primitive, and the best
//! one predicts the rest from its current state posterior ([`Continuation`]: by default the chain
//! of states from the most probable one, each with the duration and the within-state shape of the
//! candidate's own sequences aligned to its model; or Inamura's expected durations and state means;
//! or the conditional mean of the chain) for its expected remaining duration (or a given horizon),
//! anchored at the last observed frame by an offset that fades out ([`DEFAULT_ANCHOR_FADE`]). The
//! graph adds the primitives likely to follow.
//!
//! Frames are in the learner's units at its rate; the models see them standardised and averaged to
//! the tree rate, exactly as the learner builds them. Pushing a frame allocates nothing.

use mneme_graph::MotionGraph;
use mneme_hmm::{ForwardFilter, GaussianHmm, Sequences};
use mneme_segment::Standardizer;
use mneme_tree::{ExemplarId, NodeId};
use serde::{Deserialize, Serialize};

use crate::{LearnerError, Memory, Result};

/// Which prior over primitives the ranking uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PredictionPrior {
    /// `P(j | previous)` from the motion graph, add-one smoothed over the primitives (uniform when
    /// there is no previous primitive).
    Graph,
    /// Every primitive equally likely.
    Uniform,
}

/// Time constant (s) of the anchor offset: a prediction starts at the last observed frame, and the
/// offset between that frame and where the model places the motion decays as `exp(-t / 0.25 s)`.
/// The offset is mostly the model's phase error within a state, not a lasting displacement, so
/// carrying it whole through the remainder (a constant shift) makes the far prediction worse: on
/// the early-prediction protocol (docs/evaluation.md) a constant shift gave DTW 3.2-3.8, this fade
/// 2.3-2.6, for the tree and for the GMM library alike.
pub const DEFAULT_ANCHOR_FADE: f64 = 0.25;

/// Knots per state of an aligned continuation ([`Continuation::Aligned`]).
const KNOTS: usize = 4;

/// Weight of the anchor offset `frames` frames (at `rate` Hz) into a prediction that fades with
/// time constant `fade` (s): 1 at the first frame, `exp(-t / fade)` after it (0 for `fade` = 0,
/// 1 throughout for an infinite one).
pub(crate) fn anchor_weight(frames: usize, rate: f64, fade: f64) -> f64 {
    match frames {
        0 => 1.0,
        _ if fade > 0.0 => (-(frames as f64) / rate / fade).exp(),
        _ => 0.0,
    }
}

/// Linear interpolation at `phase` (0-1) of `n` evenly spaced samples whose centres sit at
/// `(j + 0.5) / n`, held at the ends: the two samples and the weight of the second.
fn at_phase(phase: f64, n: usize) -> (usize, usize, f64) {
    let x = (phase * n as f64 - 0.5).clamp(0.0, (n - 1) as f64);
    let a = x.floor() as usize;
    (a, (a + 1).min(n - 1), x - x.floor())
}

/// How the best primitive continues the motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Continuation {
    /// The chain of states from the most probable current state (as in Inamura's generation), each
    /// state lasting the mean duration of its visits and following the mean shape (4 knots per
    /// state) of the frames the candidate's own sequences spend in it under its Viterbi alignment;
    /// the current state continues from the phase the frames spent in it so far imply, and the
    /// remainder is time-scaled by the pace of the prefix so far (within 0.67x-1.5x). A state no
    /// sequence visits keeps its mean and expected duration.
    #[default]
    Aligned,
    /// Inamura's deterministic generation from the most probable current state: each state held
    /// for its expected duration, emitting its mean, smoothed through the state means (sharp).
    StateSequence,
    /// The conditional mean `E[x_{t+k} | prefix]`: the state posterior propagated through the
    /// transition matrix, emitting the mixture of state means (smooth; spreads over time).
    Expected,
}

/// One primitive of the ranking.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PredictedPrimitive {
    /// The primitive (leaf id, as `mneme learn` reports it); for an unclustered exemplar, the node
    /// holding it.
    pub primitive: NodeId,
    /// The unclustered exemplar this entry stands for ([`Predictor::with_unclustered`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exemplar: Option<ExemplarId>,
    /// Mean log-likelihood per tree frame of the prefix plus the log prior (the ranking key).
    pub score: f64,
    /// Softmax of the scores over the primitives: a tempered posterior, the confidence reported.
    pub probability: f64,
}

/// What the predictor says about the motion in progress.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// Frames observed (learner rate).
    pub observed_frames: usize,
    /// Every primitive, best first.
    pub ranking: Vec<PredictedPrimitive>,
    /// The predicted continuation (row-major, learner units and rate); its first frame is the last
    /// observed one.
    pub predicted: Vec<f64>,
    /// Channels per predicted frame.
    pub dim: usize,
    /// Expected remaining duration of the best primitive (s), when its chain allows computing it.
    pub remaining: Option<f64>,
    /// Primitives likely to follow the best one, with `P(next | best)` from the graph.
    pub next_primitives: Vec<(NodeId, f64)>,
    /// Probability of the best primitive (0 when there is none).
    pub confidence: f64,
    /// [`Predictor::novelty`] of the best candidate (nats per tree frame; large: an unseen motion).
    pub novelty: f64,
}

/// A candidate's states as its own sequences traverse them (Viterbi alignment to its model): the
/// mean frames per visit and the mean shape within a visit, in the model's (standardised) units.
#[derive(Debug, Clone)]
struct StateShapes {
    /// Mean frames per visit of each state.
    durations: Vec<f64>,
    /// `KNOTS` points per state at phases `(i + 0.5) / KNOTS` of a visit (`k × KNOTS × D`).
    knots: Vec<f64>,
}

impl StateShapes {
    /// Aligns `sequences` (tree frames) to `model`; states no sequence visits keep the model's mean
    /// and expected duration.
    fn new(model: &GaussianHmm, sequences: &[&[f64]]) -> Result<Self> {
        let (k, d) = (model.n_states(), model.dim());
        let mut sums = vec![0.0; k * KNOTS * d];
        let mut visits = vec![0usize; k];
        let mut frames = vec![0usize; k];
        for seq in sequences.iter().filter(|q| !q.is_empty() && q.len().is_multiple_of(d)) {
            let (_, path) = model.decode(&Sequences::single(seq, d)?)?;
            let mut start = 0;
            while start < path.len() {
                let state = path[start];
                let end = start + path[start..].iter().take_while(|&&p| p == state).count();
                let len = end - start;
                for i in 0..KNOTS {
                    let (a, b, u) = at_phase((i as f64 + 0.5) / KNOTS as f64, len);
                    let out = &mut sums[(state * KNOTS + i) * d..(state * KNOTS + i + 1) * d];
                    for (c, o) in out.iter_mut().enumerate() {
                        *o += seq[(start + a) * d + c] * (1.0 - u) + seq[(start + b) * d + c] * u;
                    }
                }
                visits[state] += 1;
                frames[state] += len;
                start = end;
            }
        }
        let transmat = model.transmat();
        let mut durations = Vec::with_capacity(k);
        for s in 0..k {
            if visits[s] > 0 {
                durations.push(frames[s] as f64 / visits[s] as f64);
                for v in &mut sums[s * KNOTS * d..(s + 1) * KNOTS * d] {
                    *v /= visits[s] as f64;
                }
            } else {
                let stay = transmat[s * k + s];
                durations.push(if stay < 1.0 { 1.0 / (1.0 - stay) } else { 1.0 });
                let mean = &model.means()[s * d..(s + 1) * d];
                for i in 0..KNOTS {
                    sums[(s * KNOTS + i) * d..(s * KNOTS + i + 1) * d].copy_from_slice(mean);
                }
            }
        }
        Ok(Self { durations, knots: sums })
    }

    fn knot(&self, state: usize, i: usize, d: usize) -> &[f64] {
        &self.knots[(state * KNOTS + i) * d..(state * KNOTS + i + 1) * d]
    }
}

/// Incremental early recognition and prediction over a memory's primitives. It owns copies of what
/// it needs (the candidates' models, the calibration, the motion graph), so it outlives changes to
/// the memory it was made from; make a new one to see new primitives.
#[derive(Debug, Clone)]
pub struct Predictor {
    /// (primitive or, for an unclustered exemplar, the node holding it; the exemplar; its filter).
    filters: Vec<(NodeId, Option<ExemplarId>, ForwardFilter)>,
    models: Vec<GaussianHmm>,
    /// Each candidate's states as its sequences traverse them.
    shapes: Vec<StateShapes>,
    /// Per candidate: the most probable state after the last tree frame and the tree frames it has
    /// been the most probable one without a break.
    dwell: Vec<(usize, usize)>,
    /// Mean log-likelihood per tree frame of each candidate's own sequences under its model (its
    /// representatives', or the exemplar's own): the level a motion of that kind reaches.
    typical: Vec<f64>,
    graph: MotionGraph,
    standardizer: Standardizer,
    rate: f64,
    dim: usize,
    log_prior: Vec<f64>,
    prior: PredictionPrior,
    continuation: Continuation,
    anchor_fade: f64,
    factor: usize,
    block: Vec<f64>,
    block_len: usize,
    scratch: Vec<f64>,
    last: Vec<f64>,
    observed: usize,
}

impl Predictor {
    /// A predictor over `memory`'s primitives for a motion that follows `previous` (if known).
    pub fn new(memory: &Memory, previous: Option<NodeId>, prior: PredictionPrior) -> Result<Self> {
        Self::build(memory, previous, prior, false)
    }

    /// [`Predictor::new`] that also ranks the exemplars no primitive holds yet (motions seen too
    /// few times to form a primitive), each by its own HMM: a motion seen once can be recognised
    /// the second time. Their entries carry [`PredictedPrimitive::exemplar`].
    pub fn with_unclustered(memory: &Memory, previous: Option<NodeId>, prior: PredictionPrior) -> Result<Self> {
        Self::build(memory, previous, prior, true)
    }

    fn build(memory: &Memory, previous: Option<NodeId>, prior: PredictionPrior, unclustered: bool) -> Result<Self> {
        let Some(cal) = &memory.calibration else {
            return Err(LearnerError::Input("nothing learned yet (no calibration)".into()));
        };
        let mut filters = Vec::new();
        let mut models = Vec::new();
        let mut shapes = Vec::new();
        let mut typical = Vec::new();
        let exemplars = memory.tree.exemplars();
        for id in memory.tree.primitives() {
            let node = &memory.tree.nodes()[&id];
            if let Some(model) = &node.model {
                filters.push((id, None, model.filter()?));
                models.push(model.clone());
                let sequences: Vec<&[f64]> =
                    node.representatives.iter().filter_map(|e| exemplars.get(e)).map(|e| &e.frames[..]).collect();
                shapes.push(StateShapes::new(model, &sequences)?);
                let frames: usize = node.representatives.iter().filter_map(|e| exemplars.get(e)).map(|e| e.len).sum();
                typical.push(node.self_log_likelihood / frames.max(1) as f64);
            }
        }
        if unclustered {
            for (e, ex) in exemplars {
                if !memory.tree.is_primitive(ex.node) {
                    filters.push((ex.node, Some(*e), ex.model.filter()?));
                    models.push(ex.model.clone());
                    shapes.push(StateShapes::new(&ex.model, &[&ex.frames[..]])?);
                    typical.push(ex.self_log_likelihood / ex.len.max(1) as f64);
                }
            }
        }
        if filters.is_empty() {
            return Err(LearnerError::Input("the memory has no primitive to predict with".into()));
        }
        let dim = memory.dim;
        let dwell = vec![(0, 0); filters.len()];
        let mut p = Self {
            filters,
            models,
            shapes,
            dwell,
            typical,
            graph: memory.graph.clone(),
            standardizer: cal.standardizer.clone(),
            rate: memory.config.rate,
            dim,
            log_prior: Vec::new(),
            prior,
            continuation: Continuation::default(),
            anchor_fade: DEFAULT_ANCHOR_FADE,
            factor: memory.config.decimation(),
            block: vec![0.0; dim],
            block_len: 0,
            scratch: vec![0.0; dim],
            last: vec![0.0; dim],
            observed: 0,
        };
        p.reset(previous);
        Ok(p)
    }

    /// Chooses how the best primitive continues the motion (default: [`Continuation::Aligned`]).
    pub fn with_continuation(mut self, continuation: Continuation) -> Self {
        self.continuation = continuation;
        self
    }

    /// Sets the time constant (s) with which the offset between the last observed frame and the
    /// model's continuation fades ([`DEFAULT_ANCHOR_FADE`]; `f64::INFINITY` keeps it constant, a
    /// plain shift; 0 drops it after the first frame).
    pub fn with_anchor_fade(mut self, seconds: f64) -> Result<Self> {
        if seconds.is_nan() || seconds < 0.0 {
            return Err(LearnerError::Input(format!("anchor fade must be a non-negative time, got {seconds}")));
        }
        self.anchor_fade = seconds;
        Ok(self)
    }

    /// Starts a new motion that follows `previous`.
    pub fn reset(&mut self, previous: Option<NodeId>) {
        for (_, _, f) in &mut self.filters {
            f.reset();
        }
        self.dwell.fill((0, 0));
        let n = self.filters.len() as f64;
        let graph = &self.graph;
        self.log_prior = self
            .filters
            .iter()
            .map(|(id, _, _)| match (self.prior, previous) {
                (PredictionPrior::Graph, Some(prev)) => {
                    ((graph.count(prev, *id) as f64 + 1.0) / (graph.out_count(prev) as f64 + n)).ln()
                }
                _ => -n.ln(),
            })
            .collect();
        self.block.fill(0.0);
        self.block_len = 0;
        self.observed = 0;
    }

    /// Frames observed since the motion began.
    pub fn observed_frames(&self) -> usize {
        self.observed
    }

    /// Adds one frame (learner units); a wrong size or a non-finite value is an error and changes
    /// nothing.
    pub fn push(&mut self, frame: &[f64]) -> Result<()> {
        let dim = self.dim;
        if frame.len() != dim {
            return Err(LearnerError::Input(format!("frame has {} channels, expected {dim}", frame.len())));
        }
        if let Some(c) = frame.iter().position(|v| !v.is_finite()) {
            return Err(LearnerError::Input(format!("channel {c} is not finite")));
        }
        self.standardizer.accumulate(frame, &mut self.block);
        self.block_len += 1;
        self.last.copy_from_slice(frame);
        self.observed += 1;
        if self.block_len == self.factor {
            for (s, b) in self.scratch.iter_mut().zip(&self.block) {
                *s = b / self.factor as f64;
            }
            for ((_, _, f), dwell) in self.filters.iter_mut().zip(&mut self.dwell) {
                f.push(&self.scratch)?;
                let state = argmax(f.state_posterior());
                *dwell = if dwell.1 > 0 && dwell.0 == state { (state, dwell.1 + 1) } else { (state, 1) };
            }
            self.block.fill(0.0);
            self.block_len = 0;
        }
        Ok(())
    }

    /// The primitives ranked best first (scores are the log priors before the first tree frame).
    pub fn ranking(&self) -> Vec<PredictedPrimitive> {
        let mut r: Vec<PredictedPrimitive> = self
            .filters
            .iter()
            .zip(&self.log_prior)
            .map(|((id, exemplar, f), lp)| PredictedPrimitive {
                primitive: *id,
                exemplar: *exemplar,
                score: if f.frames() > 0 { f.normalized_log_likelihood() } else { 0.0 } + lp,
                probability: 0.0,
            })
            .collect();
        let max = r.iter().map(|x| x.score).fold(f64::NEG_INFINITY, f64::max);
        let total: f64 = r.iter().map(|x| (x.score - max).exp()).sum();
        for x in &mut r {
            x.probability = (x.score - max).exp() / total;
        }
        r.sort_by(|a, b| {
            b.score.total_cmp(&a.score).then(a.primitive.cmp(&b.primitive)).then(a.exemplar.cmp(&b.exemplar))
        });
        r
    }

    /// How far (nats per tree frame) the best candidate's mean log-likelihood of the prefix lies
    /// below the level its own sequences reach (positive: the prefix fits worse than what the
    /// candidate was learned from). A large value flags a motion the memory has not seen.
    pub fn novelty(&self) -> f64 {
        let ranking = self.ranking();
        let best = ranking[0];
        let at =
            self.filters.iter().position(|(id, e, _)| *id == best.primitive && *e == best.exemplar).expect("ranked");
        let f = &self.filters[at].2;
        if f.frames() == 0 { 0.0 } else { self.typical[at] - f.normalized_log_likelihood() }
    }

    /// The ranking and the predicted continuation: `horizon` seconds ahead, or the best primitive's
    /// expected remainder when `None` (at least one tree frame).
    pub fn predict(&self, horizon: Option<f64>) -> Result<Prediction> {
        let ranking = self.ranking();
        let best = ranking[0];
        let at =
            self.filters.iter().position(|(id, e, _)| *id == best.primitive && *e == best.exemplar).expect("ranked");
        let (filter, model) = (&self.filters[at].2, &self.models[at]);
        let tree_rate = self.rate / self.factor as f64;
        let posterior: Vec<f64> =
            if filter.frames() > 0 { filter.state_posterior().to_vec() } else { model.startprob().to_vec() };
        let plan = match self.continuation {
            Continuation::Aligned => Some(self.aligned_plan(at)),
            _ => None,
        };
        let remaining_tree = match &plan {
            Some(plan) => Some(plan.total),
            None => model.expected_remaining(&posterior)?,
        };
        let tree_frames = match (horizon, remaining_tree) {
            (Some(h), _) if h.is_finite() && h >= 0.0 => (h * tree_rate).ceil() as usize,
            (Some(h), _) => return Err(LearnerError::Input(format!("horizon must be a non-negative time, got {h}"))),
            (None, Some(r)) => r.round().max(1.0) as usize,
            (None, None) => 1,
        };
        let out_frames = match horizon {
            Some(h) => (h * self.rate).round() as usize,
            None => tree_frames * self.factor,
        }
        .max(1);
        // Tree frames ahead, unstandardised; the current frame is where the motion is now.
        let dim = self.dim;
        let ahead = match (self.continuation, &plan) {
            (_, Some(plan)) => plan.sample(dim, tree_frames + 1),
            (Continuation::Expected, None) => model.continuation(&posterior, tree_frames + 1)?,
            (_, None) => model.generate_from(&posterior, Some(tree_frames + 1))?,
        };
        let mut keys: Vec<f64> = Vec::with_capacity((tree_frames + 1) * dim);
        for row in ahead.chunks_exact(dim) {
            for (c, v) in row.iter().enumerate() {
                keys.push(v * self.standardizer.scale[c] + self.standardizer.mean[c]);
            }
        }
        // Learner-rate frames by linear interpolation between tree frames (`factor` apart), anchored
        // so that the first is the last observed frame, the offset fading with `anchor_fade`
        // (no offset before any frame was seen).
        let shift: Vec<f64> =
            if self.observed > 0 { (0..dim).map(|c| self.last[c] - keys[c]).collect() } else { vec![0.0; dim] };
        let mut predicted = Vec::with_capacity(out_frames * dim);
        let n_keys = keys.len() / dim;
        for f in 0..out_frames {
            let x = f as f64 / self.factor as f64;
            let i = (x.floor() as usize).min(n_keys - 1);
            let j = (i + 1).min(n_keys - 1);
            let u = (x - i as f64).min(1.0);
            let w = anchor_weight(f, self.rate, self.anchor_fade);
            for c in 0..dim {
                predicted.push(keys[i * dim + c] * (1.0 - u) + keys[j * dim + c] * u + shift[c] * w);
            }
        }
        Ok(Prediction {
            observed_frames: self.observed,
            next_primitives: if best.exemplar.is_none() { self.graph.successors(best.primitive) } else { Vec::new() },
            confidence: best.probability,
            novelty: self.novelty(),
            remaining: remaining_tree.map(|r| r / tree_rate),
            ranking,
            predicted,
            dim,
        })
    }
}

impl Predictor {
    /// The aligned continuation of candidate `at` ([`Continuation::Aligned`]) as timed keys.
    fn aligned_plan(&self, at: usize) -> Plan {
        let (model, shapes, filter) = (&self.models[at], &self.shapes[at], &self.filters[at].2);
        let d = self.dim;
        let first = argmax(model.startprob());
        let (state, dwell) = if filter.frames() > 0 { self.dwell[at] } else { (first, 0) };
        // Pace: the frames the prefix took to reach the current state against the aligned
        // durations of the states before it on the chain from the start.
        let from_start = model.likely_chain(first);
        let pace = match from_start.iter().position(|&s| s == state) {
            Some(q) if q > 0 && filter.frames() > dwell => {
                let expected: f64 = from_start[..q].iter().map(|&s| shapes.durations[s]).sum();
                ((filter.frames() - dwell) as f64 / expected).clamp(2.0 / 3.0, 1.5)
            }
            _ => 1.0,
        };
        let span = |s: usize| shapes.durations[s] * pace;
        // Phase of the current frame in its visit (frame centres at (j + 0.5) / duration), at most
        // the last frame's when the visit has lasted longer than usual.
        let current = span(state);
        let phase =
            if dwell == 0 { 0.0 } else { ((dwell as f64 - 0.5) / current).min(1.0 - 0.5 / current.max(1.0)).max(0.0) };
        let knot_phase = |i: usize| (i as f64 + 0.5) / KNOTS as f64;
        let mut times = Vec::with_capacity((model.n_states() + 1) * KNOTS);
        let mut values = Vec::with_capacity((model.n_states() + 1) * KNOTS * d);
        // Where the model is now: between the current state's knots around `phase`.
        times.push(0.0);
        let (a, b, u) = at_phase(phase, KNOTS);
        for c in 0..d {
            values.push(shapes.knot(state, a, d)[c] * (1.0 - u) + shapes.knot(state, b, d)[c] * u);
        }
        for i in (0..KNOTS).filter(|&i| knot_phase(i) > phase) {
            times.push((knot_phase(i) - phase) * current);
            values.extend_from_slice(shapes.knot(state, i, d));
        }
        let mut t = (1.0 - phase) * current;
        for &s in &model.likely_chain(state)[1..] {
            for i in 0..KNOTS {
                times.push(t + knot_phase(i) * span(s));
                values.extend_from_slice(shapes.knot(s, i, d));
            }
            t += span(s);
        }
        Plan { times, values, total: t }
    }
}

/// Timed keys of an aligned continuation: key times in tree frames from now, their values
/// (standardised), and the time at which the chain ends.
struct Plan {
    times: Vec<f64>,
    values: Vec<f64>,
    total: f64,
}

impl Plan {
    /// `frames` tree frames from now (row-major), linear between keys and held beyond them.
    fn sample(&self, d: usize, frames: usize) -> Vec<f64> {
        let n = self.times.len();
        let mut out = Vec::with_capacity(frames * d);
        let mut i = 0;
        for f in 0..frames {
            let t = f as f64;
            while i + 1 < n && self.times[i + 1] <= t {
                i += 1;
            }
            if i + 1 == n || t <= self.times[i] {
                out.extend_from_slice(&self.values[i * d..(i + 1) * d]);
                continue;
            }
            let u = (t - self.times[i]) / (self.times[i + 1] - self.times[i]);
            for c in 0..d {
                out.push(self.values[i * d + c] * (1.0 - u) + self.values[(i + 1) * d + c] * u);
            }
        }
        out
    }
}

/// Index of the largest value (the first on ties).
fn argmax(v: &[f64]) -> usize {
    v.iter().enumerate().fold(0, |best, (i, x)| if *x > v[best] { i } else { best })
}

impl Memory {
    /// Predicts the continuation of a motion whose first frames are `prefix` (row-major, learner
    /// units), following `previous`; see [`Predictor`].
    pub fn predict(
        &self,
        prefix: &[f64],
        previous: Option<NodeId>,
        prior: PredictionPrior,
        horizon: Option<f64>,
    ) -> Result<Prediction> {
        let mut p = Predictor::new(self, previous, prior)?;
        if self.dim == 0 || !prefix.len().is_multiple_of(self.dim) {
            return Err(LearnerError::Input(format!(
                "{} values are not whole {}-channel frames",
                prefix.len(),
                self.dim
            )));
        }
        for row in prefix.chunks_exact(self.dim) {
            p.push(row)?;
        }
        p.predict(horizon)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mneme_hmm::{Covariance, Topology};

    /// Three well-separated states; one sequence that ramps within each: 4, 5 and 3 frames.
    fn ramp_model() -> (GaussianHmm, Vec<f64>) {
        let mut m = GaussianHmm::new(3, 1, Covariance::Diagonal, Topology::LeftToRight).unwrap();
        m.set_means(&[0.0, 10.0, 20.0]).unwrap();
        m.set_covars(&[1.0, 1.0, 1.0]).unwrap();
        m.set_transmat(&[0.8, 0.2, 0.0, 0.0, 0.8, 0.2, 0.0, 0.0, 1.0]).unwrap();
        (m, vec![-1.5, -0.5, 0.5, 1.5, 8.0, 9.0, 10.0, 11.0, 12.0, 19.0, 20.0, 21.0])
    }

    #[test]
    fn state_shapes_follow_the_aligned_frames() {
        let (m, seq) = ramp_model();
        let shapes = StateShapes::new(&m, &[&seq]).unwrap();
        assert_eq!(shapes.durations, vec![4.0, 5.0, 3.0]);
        // Knots at phases 1/8, 3/8, 5/8, 7/8 of each visit, between frame centres.
        assert_eq!(&shapes.knots[..4], &[-1.5, -0.5, 0.5, 1.5]);
        for (k, want) in shapes.knots[4..8].iter().zip([8.125, 9.375, 10.625, 11.875]) {
            assert!((k - want).abs() < 1e-12, "{k} vs {want}");
        }
        // Two sequences average; a state no sequence visits keeps its mean and expected duration.
        let shifted: Vec<f64> = seq.iter().map(|v| v + 1.0).collect();
        let two = StateShapes::new(&m, &[&seq, &shifted]).unwrap();
        assert_eq!(&two.knots[..4], &[-1.0, 0.0, 1.0, 2.0]);
        let short = StateShapes::new(&m, &[&seq[..4]]).unwrap();
        assert!((short.durations[1] - 5.0).abs() < 1e-12, "1 / (1 - 0.8)");
        assert_eq!(&short.knots[4..8], &[10.0; 4]);
        // Nothing to align: the model alone, never NaN.
        let none = StateShapes::new(&m, &[]).unwrap();
        assert!(none.knots.iter().chain(&none.durations).all(|v| v.is_finite()));
    }

    #[test]
    fn plans_are_sampled_linearly_and_held_at_the_ends() {
        let plan = Plan { times: vec![0.0, 1.0, 3.0], values: vec![0.0, 10.0, 10.0, 20.0, 30.0, 40.0], total: 3.5 };
        let out = plan.sample(2, 6);
        assert_eq!(out, vec![0.0, 10.0, 10.0, 20.0, 20.0, 30.0, 30.0, 40.0, 30.0, 40.0, 30.0, 40.0]);
    }
}
