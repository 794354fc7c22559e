//! Compact, serialisable views of a memory's tree, graph and primitives, for status queries (the
//! daemon's query service, `mneme learn --json`) where the full memory would be too large.

use mneme_graph::Edge;
use mneme_tree::NodeId;
use serde::{Deserialize, Serialize};

use crate::Memory;

/// One node of the clustering tree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeSummary {
    /// Identifier.
    pub id: NodeId,
    /// Parent (`None` for the root).
    pub parent: Option<NodeId>,
    /// Children in creation order.
    pub children: Vec<NodeId>,
    /// Exemplars held directly.
    pub exemplars: usize,
    /// Exemplars in the subtree.
    pub subtree_exemplars: usize,
    /// Depth (root = 0).
    pub depth: usize,
    /// Whether it is a primitive (a leaf with a model).
    pub primitive: bool,
    /// States of its group model, if it has one.
    pub states: Option<usize>,
}

/// One primitive with its place in the tree and the graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrimitiveSummary {
    /// The tree node.
    pub node: NodeSummary,
    /// Primitives observed after it, with `P(next | this)`.
    pub successors: Vec<(NodeId, f64)>,
    /// Primitives observed before it, with the transition counts.
    pub predecessors: Vec<(NodeId, u64)>,
    /// Stored segments recognised as it.
    pub segments: usize,
    /// Mean length of those segments (frames).
    pub mean_frames: f64,
}

/// The motion graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GraphSummary {
    /// Its primitives.
    pub primitives: Vec<NodeId>,
    /// Its edges.
    pub edges: Vec<Edge>,
}

impl Memory {
    /// Every node of the tree, by id.
    pub fn tree_summary(&self) -> Vec<NodeSummary> {
        self.tree.nodes().keys().filter_map(|&id| self.node_summary(id)).collect()
    }

    /// One node, if it exists.
    pub fn node_summary(&self, id: NodeId) -> Option<NodeSummary> {
        let n = self.tree.nodes().get(&id)?;
        Some(NodeSummary {
            id,
            parent: n.parent,
            children: n.children.clone(),
            exemplars: n.exemplars.len(),
            subtree_exemplars: self.tree.subtree_exemplars(id),
            depth: n.depth,
            primitive: self.tree.is_primitive(id),
            states: n.model.as_ref().map(|m| m.n_states()),
        })
    }

    /// One primitive (or any node) with its graph neighbours and segments, if it exists.
    pub fn primitive_summary(&self, id: NodeId) -> Option<PrimitiveSummary> {
        let node = self.node_summary(id)?;
        let predecessors = self.graph.edges().into_iter().filter(|e| e.to == id).map(|e| (e.from, e.count)).collect();
        let lengths: Vec<usize> =
            self.segments.iter().filter(|s| s.primitive == Some(id)).map(|s| s.end - s.start).collect();
        let mean_frames =
            if lengths.is_empty() { 0.0 } else { lengths.iter().sum::<usize>() as f64 / lengths.len() as f64 };
        Some(PrimitiveSummary {
            node,
            successors: self.graph.successors(id),
            predecessors,
            segments: lengths.len(),
            mean_frames,
        })
    }

    /// The graph's primitives and edges.
    pub fn graph_summary(&self) -> GraphSummary {
        GraphSummary { primitives: self.graph.primitives().collect(), edges: self.graph.edges() }
    }
}
