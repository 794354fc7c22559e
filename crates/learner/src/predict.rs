//! Early recognition and prediction of the motion in progress (seed 003's early prediction, on
//! mneme's primitives): while a motion is observed, every primitive's group model runs an
//! incremental forward filter over the prefix, the primitives are ranked by the length-normalised
//! log-likelihood plus the log prior of the motion graph given the previous primitive, and the best
//! one predicts the rest from its current state posterior ([`Continuation`]: Inamura's expected
//! durations and state means from the most probable state, or the conditional mean of the chain) for
//! its expected remaining duration (or a given horizon), shifted to start at the last observed frame.
//! The graph adds the primitives likely to follow.
//!
//! Frames are in the learner's units at its rate; the models see them standardised and averaged to
//! the tree rate, exactly as the learner builds them. Pushing a frame allocates nothing.

use mneme_graph::MotionGraph;
use mneme_hmm::{ForwardFilter, GaussianHmm};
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

/// How the best primitive continues the motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Continuation {
    /// Inamura's deterministic generation from the most probable current state: each state held
    /// for its expected duration, emitting its mean, smoothed through the state means (sharp).
    #[default]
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

/// Incremental early recognition and prediction over a memory's primitives. It owns copies of what
/// it needs (the candidates' models, the calibration, the motion graph), so it outlives changes to
/// the memory it was made from; make a new one to see new primitives.
#[derive(Debug, Clone)]
pub struct Predictor {
    /// (primitive or, for an unclustered exemplar, the node holding it; the exemplar; its filter).
    filters: Vec<(NodeId, Option<ExemplarId>, ForwardFilter)>,
    models: Vec<GaussianHmm>,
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
        let mut typical = Vec::new();
        let exemplars = memory.tree.exemplars();
        for id in memory.tree.primitives() {
            let node = &memory.tree.nodes()[&id];
            if let Some(model) = &node.model {
                filters.push((id, None, model.filter()?));
                models.push(model.clone());
                let frames: usize = node.representatives.iter().filter_map(|e| exemplars.get(e)).map(|e| e.len).sum();
                typical.push(node.self_log_likelihood / frames.max(1) as f64);
            }
        }
        if unclustered {
            for (e, ex) in exemplars {
                if !memory.tree.is_primitive(ex.node) {
                    filters.push((ex.node, Some(*e), ex.model.filter()?));
                    models.push(ex.model.clone());
                    typical.push(ex.self_log_likelihood / ex.len.max(1) as f64);
                }
            }
        }
        if filters.is_empty() {
            return Err(LearnerError::Input("the memory has no primitive to predict with".into()));
        }
        let dim = memory.dim;
        let mut p = Self {
            filters,
            models,
            typical,
            graph: memory.graph.clone(),
            standardizer: cal.standardizer.clone(),
            rate: memory.config.rate,
            dim,
            log_prior: Vec::new(),
            prior,
            continuation: Continuation::default(),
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

    /// Chooses how the best primitive continues the motion (default: [`Continuation::StateSequence`]).
    pub fn with_continuation(mut self, continuation: Continuation) -> Self {
        self.continuation = continuation;
        self
    }

    /// Starts a new motion that follows `previous`.
    pub fn reset(&mut self, previous: Option<NodeId>) {
        for (_, _, f) in &mut self.filters {
            f.reset();
        }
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
            for (_, _, f) in &mut self.filters {
                f.push(&self.scratch)?;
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
        let remaining_tree = model.expected_remaining(&posterior)?;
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
        let ahead = match self.continuation {
            Continuation::Expected => model.continuation(&posterior, tree_frames + 1)?,
            Continuation::StateSequence => model.generate_from(&posterior, Some(tree_frames + 1))?,
        };
        let mut keys: Vec<f64> = Vec::with_capacity((tree_frames + 1) * dim);
        for row in ahead.chunks_exact(dim) {
            for (c, v) in row.iter().enumerate() {
                keys.push(v * self.standardizer.scale[c] + self.standardizer.mean[c]);
            }
        }
        // Learner-rate frames by linear interpolation between tree frames (`factor` apart), shifted
        // so that the first is the last observed frame (unshifted before any frame was seen).
        let shift: Vec<f64> =
            if self.observed > 0 { (0..dim).map(|c| self.last[c] - keys[c]).collect() } else { vec![0.0; dim] };
        let mut predicted = Vec::with_capacity(out_frames * dim);
        let n_keys = keys.len() / dim;
        for f in 0..out_frames {
            let x = f as f64 / self.factor as f64;
            let i = (x.floor() as usize).min(n_keys - 1);
            let j = (i + 1).min(n_keys - 1);
            let u = (x - i as f64).min(1.0);
            for c in 0..dim {
                predicted.push(keys[i * dim + c] * (1.0 - u) + keys[j * dim + c] * u + shift[c]);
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
