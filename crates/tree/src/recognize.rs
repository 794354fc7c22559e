//! Early recognition of a partly observed motion: every primitive's group model runs an incremental
//! forward filter over the frames seen so far, and primitives are ranked by length-normalised
//! log-likelihood, a ranking that sharpens as frames arrive.

use mneme_hmm::ForwardFilter;
use serde::{Deserialize, Serialize};

use crate::{NodeId, PrimitiveTree, Result, TreeError};

/// A primitive with its current score.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RankedPrimitive {
    /// The primitive (leaf id).
    pub primitive: NodeId,
    /// Mean log-likelihood per frame so far.
    pub score: f64,
    /// Posterior share among the primitives (softmax of total log-likelihoods).
    pub probability: f64,
}

/// Incremental forward scoring of one open segment against every primitive.
#[derive(Debug, Clone)]
pub struct EarlyRecognizer {
    filters: Vec<(NodeId, ForwardFilter)>,
    ranking: Vec<RankedPrimitive>,
    dim: usize,
}

impl EarlyRecognizer {
    /// Filters for the tree's current primitives.
    pub fn new(tree: &PrimitiveTree) -> Result<Self> {
        let mut filters = Vec::new();
        for id in tree.primitives() {
            if let Some(model) = &tree.nodes()[&id].model {
                filters.push((id, model.filter()?));
            }
        }
        let ranking = Vec::with_capacity(filters.len());
        Ok(Self { filters, ranking, dim: tree.dim() })
    }

    /// Starts a new segment.
    pub fn reset(&mut self) {
        for (_, f) in &mut self.filters {
            f.reset();
        }
        self.ranking.clear();
    }

    /// Frames seen in the current segment.
    pub fn frames(&self) -> usize {
        self.filters.first().map_or(0, |(_, f)| f.frames())
    }

    /// Adds one frame and returns the primitives ranked best first.
    pub fn push(&mut self, frame: &[f64]) -> Result<&[RankedPrimitive]> {
        if frame.len() != self.dim {
            return Err(TreeError::Segment(format!("frame has {} channels, expected {}", frame.len(), self.dim)));
        }
        if frame.iter().any(|v| !v.is_finite()) {
            return Err(TreeError::Segment("frame is not finite".into()));
        }
        for (_, f) in &mut self.filters {
            f.push(frame)?;
        }
        self.ranking.clear();
        let max = self.filters.iter().map(|(_, f)| f.log_likelihood()).fold(f64::NEG_INFINITY, f64::max);
        let total: f64 = self.filters.iter().map(|(_, f)| (f.log_likelihood() - max).exp()).sum();
        for (id, f) in &self.filters {
            self.ranking.push(RankedPrimitive {
                primitive: *id,
                score: f.normalized_log_likelihood(),
                probability: (f.log_likelihood() - max).exp() / total,
            });
        }
        self.ranking.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.primitive.cmp(&b.primitive)));
        Ok(&self.ranking)
    }

    /// The current ranking (empty before the first frame).
    pub fn ranking(&self) -> &[RankedPrimitive] {
        &self.ranking
    }
}
