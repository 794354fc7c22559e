//! The motion primitive graph (Kulić et al., Humanoids 2008): one node per leaf primitive, an edge
//! count `n_ij` each time primitive `j` follows primitive `i`, and `P(j|i) = n_ij / Σ_k n_ik`.
//!
//! The graph is a function of the sequence of segment labels: when the tree splits or merges nodes
//! the caller re-labels its stored segments and calls [`MotionGraph::rebuild`], so the counts always
//! agree with the current tree (merges alone can also be applied in place with
//! [`MotionGraph::merge`]). [`MotionGraph::walk`] follows the graph (most probable or sampled,
//! seeded) and [`generate`] turns a walk into one continuous trajectory: each primitive generated
//! from its group HMM (Inamura's deterministic generation), consecutive pieces cross-faded with a
//! tanh profile over a short overlap so that positions and velocities stay continuous.

use std::collections::{BTreeMap, BTreeSet};

use mneme_tree::{NodeId, PrimitiveTree};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Errors of graph walks and generation.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GraphError {
    /// The start primitive is unknown.
    #[error("primitive {0} is not in the graph")]
    UnknownPrimitive(NodeId),
    /// A primitive of the walk has no model in the tree.
    #[error("primitive {0} has no model to generate from")]
    NoModel(NodeId),
    /// The HMM layer failed.
    #[error(transparent)]
    Hmm(#[from] mneme_hmm::HmmError),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, GraphError>;

/// Transition counts between primitives.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MotionGraph {
    nodes: BTreeSet<NodeId>,
    #[serde(with = "edge_map")]
    counts: BTreeMap<(NodeId, NodeId), u64>,
}

mod edge_map {
    use std::collections::BTreeMap;

    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(map: &BTreeMap<(u64, u64), u64>, s: S) -> Result<S::Ok, S::Error> {
        map.iter().map(|(&(a, b), &n)| (a, b, n)).collect::<Vec<_>>().serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<(u64, u64), u64>, D::Error> {
        Ok(Vec::<(u64, u64, u64)>::deserialize(d)?.into_iter().map(|(a, b, n)| ((a, b), n)).collect())
    }
}

/// One edge with its count and probability.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Edge {
    /// From primitive.
    pub from: NodeId,
    /// To primitive.
    pub to: NodeId,
    /// Times observed.
    pub count: u64,
    /// `P(to | from)`.
    pub probability: f64,
}

/// How a walk picks the next primitive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum WalkMode {
    /// Always the most probable successor (ties: lowest id).
    MostProbable,
    /// Sampled from `P(·|i)` with this seed.
    Sampled(u64),
}

impl MotionGraph {
    /// An empty graph.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a primitive (a node without edges).
    pub fn add_primitive(&mut self, id: NodeId) {
        self.nodes.insert(id);
    }

    /// Counts one transition `from -> to` (both become nodes).
    pub fn observe(&mut self, from: NodeId, to: NodeId) {
        self.nodes.insert(from);
        self.nodes.insert(to);
        *self.counts.entry((from, to)).or_insert(0) += 1;
    }

    /// Recomputes everything from a sequence of segment labels (`None` = no primitive, which breaks
    /// the chain), keeping `primitives` as nodes even without edges.
    pub fn rebuild(&mut self, labels: &[Option<NodeId>], primitives: &[NodeId]) {
        self.nodes = primitives.iter().copied().collect();
        self.counts.clear();
        for w in labels.windows(2) {
            if let (Some(a), Some(b)) = (w[0], w[1]) {
                self.observe(a, b);
            }
        }
    }

    /// Merges `from` into `into`: their edges add up.
    pub fn merge(&mut self, from: NodeId, into: NodeId) {
        let old = std::mem::take(&mut self.counts);
        let map = |x: NodeId| if x == from { into } else { x };
        for ((a, b), n) in old {
            *self.counts.entry((map(a), map(b))).or_insert(0) += n;
        }
        self.nodes.remove(&from);
        self.nodes.insert(into);
    }

    /// Primitives in the graph.
    pub fn primitives(&self) -> impl Iterator<Item = NodeId> + '_ {
        self.nodes.iter().copied()
    }

    /// Count of `from -> to`.
    pub fn count(&self, from: NodeId, to: NodeId) -> u64 {
        self.counts.get(&(from, to)).copied().unwrap_or(0)
    }

    /// Total transitions out of `from`.
    pub fn out_count(&self, from: NodeId) -> u64 {
        self.counts.range((from, 0)..=(from, u64::MAX)).map(|(_, n)| n).sum()
    }

    /// `P(to | from)` (0 when `from` was never left).
    pub fn probability(&self, from: NodeId, to: NodeId) -> f64 {
        let total = self.out_count(from);
        if total == 0 { 0.0 } else { self.count(from, to) as f64 / total as f64 }
    }

    /// Successors of `from` with their probabilities, by id.
    pub fn successors(&self, from: NodeId) -> Vec<(NodeId, f64)> {
        let total = self.out_count(from) as f64;
        self.counts.range((from, 0)..=(from, u64::MAX)).map(|(&(_, b), &n)| (b, n as f64 / total)).collect()
    }

    /// Every edge.
    pub fn edges(&self) -> Vec<Edge> {
        self.counts
            .iter()
            .map(|(&(from, to), &count)| Edge { from, to, count, probability: self.probability(from, to) })
            .collect()
    }

    /// A walk of `steps` primitives starting at `start` (included). It stops early at a primitive
    /// that was never left.
    pub fn walk(&self, start: NodeId, steps: usize, mode: WalkMode) -> Result<Vec<NodeId>> {
        if !self.nodes.contains(&start) {
            return Err(GraphError::UnknownPrimitive(start));
        }
        let mut rng = match mode {
            WalkMode::Sampled(seed) => Some(ChaCha8Rng::seed_from_u64(seed)),
            WalkMode::MostProbable => None,
        };
        let mut out = vec![start];
        while out.len() < steps {
            let succ = self.successors(*out.last().expect("start"));
            if succ.is_empty() {
                break;
            }
            let next = match &mut rng {
                None => succ.iter().fold(succ[0], |best, &s| if s.1 > best.1 { s } else { best }).0,
                Some(rng) => {
                    let u: f64 = rng.random();
                    let mut acc = 0.0;
                    let mut pick = succ[succ.len() - 1].0;
                    for &(id, p) in &succ {
                        acc += p;
                        if u < acc {
                            pick = id;
                            break;
                        }
                    }
                    pick
                }
            };
            out.push(next);
        }
        Ok(out)
    }
}

/// A generated trajectory: frames in the tree's (standardised) feature units at the tree's rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Channels per frame.
    pub dim: usize,
    /// Frame rate (Hz).
    pub rate: f64,
    /// Frames, row-major.
    pub frames: Vec<f64>,
    /// Primitive generating each frame (the later one inside a blend).
    pub primitive: Vec<NodeId>,
}

impl Trajectory {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.primitive.len()
    }

    /// Whether it has no frames.
    pub fn is_empty(&self) -> bool {
        self.primitive.is_empty()
    }

    /// Frame times (s).
    pub fn times(&self) -> Vec<f64> {
        (0..self.len()).map(|i| i as f64 / self.rate).collect()
    }
}

/// Generates the primitives of `walk` from their group models and joins them: consecutive pieces
/// overlap by `blend` seconds (at most a third of either piece) and are cross-faded with
/// `b(s) = (1 + tanh(6 (s - 1/2))) / 2` normalised to run from 0 to 1, after the next piece is offset so
/// that it starts where the previous one is at the start of the overlap (no jump in position).
pub fn generate(tree: &PrimitiveTree, walk: &[NodeId], blend: f64) -> Result<Trajectory> {
    let dim = tree.dim();
    let rate = tree.config().rate;
    let mut frames: Vec<f64> = Vec::new();
    let mut primitive: Vec<NodeId> = Vec::new();
    let profile = |s: f64| {
        let b = |x: f64| (1.0 + (6.0 * (x - 0.5)).tanh()) / 2.0;
        (b(s) - b(0.0)) / (b(1.0) - b(0.0))
    };
    for &id in walk {
        let model = tree.nodes().get(&id).and_then(|n| n.model.as_ref()).ok_or(GraphError::NoModel(id))?;
        let piece = model.generate(None)?;
        let n = piece.len() / dim;
        let have = primitive.len();
        let overlap = ((blend * rate).round() as usize).min(n / 3).min(have / 3);
        if overlap == 0 {
            frames.extend_from_slice(&piece);
            primitive.extend(std::iter::repeat_n(id, n));
            continue;
        }
        // Offset the new piece so that its first frame meets the old trajectory at the overlap start.
        let start = have - overlap;
        let offset: Vec<f64> = (0..dim).map(|c| frames[start * dim + c] - piece[c]).collect();
        for k in 0..n {
            // The offset fades out over the overlap too, so the piece ends at its own values.
            let fade = if k < overlap { 1.0 - profile(k as f64 / overlap as f64) } else { 0.0 };
            let row: Vec<f64> = (0..dim).map(|c| piece[k * dim + c] + fade * offset[c]).collect();
            if k < overlap {
                let w = profile((k + 1) as f64 / (overlap + 1) as f64);
                let at = (start + k) * dim;
                for c in 0..dim {
                    frames[at + c] = (1.0 - w) * frames[at + c] + w * row[c];
                }
                primitive[start + k] = id;
            } else {
                frames.extend_from_slice(&row);
                primitive.push(id);
            }
        }
    }
    Ok(Trajectory { dim, rate, frames, primitive })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_probabilities_merges_and_walks() {
        let mut g = MotionGraph::new();
        g.rebuild(&[Some(1), Some(2), Some(1), Some(3), None, Some(2), Some(1), Some(2)], &[1, 2, 3, 4]);
        assert_eq!(g.count(1, 2), 2);
        assert_eq!(g.count(3, 2), 0, "None breaks the chain");
        assert!((g.probability(1, 2) - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(g.primitives().count(), 4);
        assert_eq!(g.walk(1, 4, WalkMode::MostProbable).unwrap(), vec![1, 2, 1, 2]);
        assert_eq!(g.walk(4, 5, WalkMode::MostProbable).unwrap(), vec![4], "never left");
        let a = g.walk(1, 20, WalkMode::Sampled(3)).unwrap();
        assert_eq!(a, g.walk(1, 20, WalkMode::Sampled(3)).unwrap(), "seeded");
        assert!(a.windows(2).all(|w| g.count(w[0], w[1]) > 0));
        assert!(g.walk(9, 3, WalkMode::MostProbable).is_err());
        g.merge(3, 2);
        assert_eq!(g.count(1, 2), 3);
        assert!(!g.primitives().any(|p| p == 3));
        let json = serde_json::to_string(&g).unwrap();
        assert_eq!(serde_json::from_str::<MotionGraph>(&json).unwrap(), g);
    }
}
