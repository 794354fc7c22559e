//! Kulić's incremental hierarchical clustering of motion segments into a tree of HMMs.
//!
//! Every segment (an exemplar: standardised feature frames) is encoded as a left-to-right HMM and
//! placed by descent: from the root, go to the closest child (symmetric log-likelihood-ratio
//! distance, [`mneme_hmm::ScoredModel`]) while that distance is below the child's acceptance
//! threshold. The exemplars held directly by the node reached are then re-clustered (agglomerative,
//! complete linkage); a group of at least `min_cluster` exemplars tighter than the node's cut-off
//! (`μ - K·σ` of the node's pairwise distances) becomes a child node with its own group model trained
//! on their sequences. Leaves are the specific primitives; every node keeps a group model usable for
//! recognition ([`PrimitiveTree::recognize`]) and generation. Below the root the cut-off is never
//! tighter than the node's own radius, unless its own cut-off finds groups lying well apart
//! (`split_separation`); a leaf divides only into two or more groups (one would be itself), an
//! internal node also into one (those exemplars fitted none of its children), and an internal node
//! whose cut-off finds nothing accepts groups as tight as the tree's median leaf.
//!
//! Identifiers are stable: a node keeps its id for life. Structural changes are reported as
//! [`TreeEvent`]s (a leaf that gains a child stops being a primitive: `NodeSplit`; consolidation can
//! merge indistinguishable leaves: `NodeMerged`), so that the motion graph and every other consumer
//! can follow them. Memory consolidation ([`PrimitiveTree::consolidate`]) re-inserts the stored
//! exemplars and repairs nodes. Memory is bounded: at most `max_exemplars_per_node` exemplars per node
//! (the most redundant is forgotten) and `max_total_frames` frames overall (the most redundant
//! exemplar of the fullest node goes first); what is dropped is counted in [`TreeCounters`].
//!
//! Everything is deterministic: HMM training is seeded, and every loop runs in id order.

mod error;
pub mod recognize;

pub use error::{Result, TreeError};
pub use recognize::{EarlyRecognizer, RankedPrimitive};

use std::collections::BTreeMap;

use mneme_hmm::{Covariance, GaussianHmm, GaussianPrior, ScoredModel, Sequences, Tolerance, Topology, TrainConfig};
use serde::{Deserialize, Serialize};

/// Identifier of a node (stable for the node's life; a leaf's id is its primitive id).
pub type NodeId = u64;
/// Identifier of an exemplar (one inserted segment).
pub type ExemplarId = u64;

/// Parameters of the tree. Durations are in seconds; distances are calibrated from the observed
/// distance distributions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TreeConfig {
    /// Frame rate of the exemplars (Hz), to size HMMs by duration.
    pub rate: f64,
    /// Seconds of motion per HMM state: an exemplar of `T` frames gets
    /// `clamp(round(T / (rate · state_duration)), min_states, max_states)` states.
    pub state_duration: f64,
    /// Fewest HMM states.
    pub min_states: usize,
    /// Most HMM states.
    pub max_states: usize,
    /// Baum-Welch iterations per model.
    pub train_iterations: usize,
    /// Variance floor of every HMM state (standardised units²): keeps distances finite between
    /// exemplars where a channel barely moves.
    pub min_variance: f64,
    /// Fewest exemplars that can form a node (Kulić's N_min).
    pub min_cluster: usize,
    /// Cut-off of a node's clustering: `μ - cutoff_k · σ` of its pairwise exemplar distances.
    pub cutoff_k: f64,
    /// A child accepts an exemplar during descent when its distance is below
    /// `threshold_factor ·` (the child's largest intra-node distance).
    pub threshold_factor: f64,
    /// Consolidation merges sibling leaves whose group distance is below `merge_factor ·` the smaller
    /// of their thresholds.
    pub merge_factor: f64,
    /// A node below the root also divides below its own radius when the cut-off of its own
    /// distances gives groups (of at least `min_cluster`) that lie farther apart, nearest members,
    /// than `split_separation ×` the larger group diameter: two motions in one loose node.
    pub split_separation: f64,
    /// Sequences that stand for a node in distances and in its group model.
    pub representatives: usize,
    /// Most exemplars held directly by one node.
    pub max_exemplars_per_node: usize,
    /// Most frames stored over all exemplars.
    pub max_total_frames: usize,
    /// Exemplars re-inserted per consolidation pass (a rotating sample; all when fewer).
    pub consolidate_sample: usize,
    /// Seed of HMM training.
    pub seed: u64,
}

impl Default for TreeConfig {
    fn default() -> Self {
        Self {
            rate: 60.0,
            state_duration: 0.2,
            min_states: 4,
            max_states: 12,
            train_iterations: 15,
            min_variance: 0.01,
            min_cluster: 3,
            cutoff_k: 1.0,
            threshold_factor: 2.0,
            merge_factor: 0.5,
            split_separation: 2.0,
            representatives: 3,
            max_exemplars_per_node: 24,
            max_total_frames: 60 * 60 * 60,
            consolidate_sample: 100,
            seed: 0,
        }
    }
}

/// One stored segment: its frames and its own model.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Exemplar {
    /// Identifier.
    pub id: ExemplarId,
    /// Frames, row-major `len × dim`.
    #[serde(with = "mneme_hmm::packed_f64")]
    pub frames: Vec<f64>,
    /// Number of frames.
    pub len: usize,
    /// The exemplar's own HMM.
    pub model: GaussianHmm,
    /// `ln P(frames | model)`.
    pub self_log_likelihood: f64,
    /// Node holding it.
    pub node: NodeId,
}

/// A node of the tree.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Node {
    /// Identifier.
    pub id: NodeId,
    /// Parent (`None` for the root).
    pub parent: Option<NodeId>,
    /// Children in creation order.
    pub children: Vec<NodeId>,
    /// Exemplars held directly.
    pub exemplars: Vec<ExemplarId>,
    /// Group model over the node's representative sequences (`None` for the root and before training).
    pub model: Option<GaussianHmm>,
    /// Exemplars whose sequences stand for the node.
    pub representatives: Vec<ExemplarId>,
    /// `ln P(representatives | model)`.
    pub self_log_likelihood: f64,
    /// Acceptance threshold of the descent into this node (`f64::MAX` for the root).
    pub threshold: f64,
    /// Depth (root = 0).
    pub depth: usize,
    /// Exemplars in the subtree when the group model was last trained.
    pub trained_on: usize,
}

/// What changed in the tree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum TreeEvent {
    /// A new node (a new primitive: it is a leaf) was formed under `parent` from these exemplars.
    NodeCreated {
        /// The new node.
        node: NodeId,
        /// Its parent.
        parent: NodeId,
        /// Exemplars it took.
        exemplars: Vec<ExemplarId>,
    },
    /// A leaf gained its first child and is no longer a primitive.
    NodeSplit {
        /// The former leaf.
        node: NodeId,
        /// Its new child.
        child: NodeId,
    },
    /// Nodes merged into `into` (consolidation); `from` no longer exist.
    NodeMerged {
        /// Removed nodes.
        from: Vec<NodeId>,
        /// The node that took their exemplars.
        into: NodeId,
    },
    /// A node moved under another parent (consolidation).
    NodeMoved {
        /// The node.
        node: NodeId,
        /// Old parent.
        from: NodeId,
        /// New parent.
        to: NodeId,
    },
    /// An exemplar was forgotten to keep memory bounded.
    ExemplarDropped {
        /// The exemplar.
        exemplar: ExemplarId,
        /// Node it was in.
        node: NodeId,
    },
}

/// Where an insertion or a recognition ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    /// Nodes visited from the root's child down (the last is where the descent stopped).
    pub path: Vec<NodeId>,
    /// Distance to each visited node.
    pub distances: Vec<f64>,
    /// The node reached (the root if no child accepted).
    pub node: NodeId,
    /// The primitive (leaf) reached, if the node is a leaf other than the root.
    pub primitive: Option<NodeId>,
}

/// Result of inserting a segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Insertion {
    /// The new exemplar.
    pub exemplar: ExemplarId,
    /// Where it was placed (before re-clustering).
    pub placement: Placement,
    /// Node holding it after re-clustering.
    pub node: NodeId,
    /// Structural changes.
    pub events: Vec<TreeEvent>,
}

/// Counters kept for reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TreeCounters {
    /// Segments inserted.
    pub inserted: u64,
    /// Exemplars forgotten (memory caps).
    pub dropped_exemplars: u64,
    /// Frames forgotten with them.
    pub dropped_frames: u64,
    /// Consolidation passes.
    pub consolidations: u64,
    /// Exemplars that changed node during consolidation.
    pub moved_exemplars: u64,
    /// Nodes merged away.
    pub merged_nodes: u64,
    /// Segments rejected (too short, non-finite).
    pub rejected: u64,
}

/// The incremental clustering tree; see the crate docs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PrimitiveTree {
    config: TreeConfig,
    dim: usize,
    nodes: BTreeMap<NodeId, Node>,
    exemplars: BTreeMap<ExemplarId, Exemplar>,
    /// Cached symmetric distances between exemplars, keyed `(low id, high id)`.
    #[serde(with = "pair_map")]
    pair_distances: BTreeMap<(ExemplarId, ExemplarId), f64>,
    next_node: NodeId,
    next_exemplar: ExemplarId,
    counters: TreeCounters,
    /// Next exemplar id the rotating rehearsal starts from.
    rehearsal_cursor: ExemplarId,
    /// Nodes that received exemplars since the last consolidation.
    touched: std::collections::BTreeSet<NodeId>,
    /// Distances of stored exemplars to group models met in rehearsal descents (not part of the
    /// state: a cache, so a restored tree behaves the same without it).
    #[serde(skip)]
    rehearsal: RehearsalCache,
}

/// Distances `(exemplar, node) → d` from rehearsal descents, valid while the node keeps the group
/// model it had (each training gives the node a new generation). Exemplar models never change, so
/// an exemplar that descends again past unchanged nodes costs no forward passes there.
#[derive(Debug, Clone, Default)]
struct RehearsalCache {
    distances: std::collections::HashMap<(ExemplarId, NodeId), (u64, f64)>,
    generations: std::collections::HashMap<NodeId, u64>,
    next_generation: u64,
}

impl RehearsalCache {
    /// Entries kept at most (about 3 MB); past that the cache starts over.
    const MAX_ENTRIES: usize = 100_000;

    fn generation(&self, node: NodeId) -> u64 {
        self.generations.get(&node).copied().unwrap_or(0)
    }

    fn retrained(&mut self, node: NodeId) {
        self.next_generation += 1;
        self.generations.insert(node, self.next_generation);
    }

    fn get(&self, exemplar: ExemplarId, node: NodeId) -> Option<f64> {
        self.distances.get(&(exemplar, node)).filter(|(g, _)| *g == self.generation(node)).map(|x| x.1)
    }

    fn put(&mut self, exemplar: ExemplarId, node: NodeId, d: f64) {
        if self.distances.len() >= Self::MAX_ENTRIES {
            self.distances.clear();
        }
        self.distances.insert((exemplar, node), (self.generation(node), d));
    }
}

/// Serialises the pair map as a list (JSON keys must be strings).
mod pair_map {
    use std::collections::BTreeMap;

    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(map: &BTreeMap<(u64, u64), f64>, s: S) -> Result<S::Ok, S::Error> {
        let v: Vec<(u64, u64, f64)> = map.iter().map(|(&(a, b), &d)| (a, b, d)).collect();
        v.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<(u64, u64), f64>, D::Error> {
        let v: Vec<(u64, u64, f64)> = Vec::deserialize(d)?;
        Ok(v.into_iter().map(|(a, b, x)| ((a, b), x)).collect())
    }
}

/// The root's id.
pub const ROOT: NodeId = 0;

fn key(a: ExemplarId, b: ExemplarId) -> (ExemplarId, ExemplarId) {
    if a < b { (a, b) } else { (b, a) }
}

impl PrimitiveTree {
    /// An empty tree (only the root) for `dim`-channel exemplars.
    pub fn new(dim: usize, config: TreeConfig) -> Result<Self> {
        if dim == 0 {
            return Err(TreeError::Config("exemplars need at least one channel".into()));
        }
        if !(config.rate.is_finite() && config.rate > 0.0 && config.state_duration > 0.0) {
            return Err(TreeError::Config("rate and state_duration must be positive".into()));
        }
        if config.min_states == 0 || config.min_states > config.max_states {
            return Err(TreeError::Config("need 1 <= min_states <= max_states".into()));
        }
        if config.min_cluster < 2 || config.representatives == 0 || config.max_exemplars_per_node < config.min_cluster {
            return Err(TreeError::Config(
                "need min_cluster >= 2, representatives >= 1 and max_exemplars_per_node >= min_cluster".into(),
            ));
        }
        if !(config.min_variance > 0.0 && config.threshold_factor > 0.0 && config.merge_factor >= 0.0) {
            return Err(TreeError::Config("min_variance and threshold_factor must be positive".into()));
        }
        let mut nodes = BTreeMap::new();
        nodes.insert(
            ROOT,
            Node {
                id: ROOT,
                parent: None,
                children: Vec::new(),
                exemplars: Vec::new(),
                model: None,
                representatives: Vec::new(),
                self_log_likelihood: 0.0,
                threshold: f64::MAX,
                depth: 0,
                trained_on: 0,
            },
        );
        Ok(Self {
            config,
            dim,
            nodes,
            exemplars: BTreeMap::new(),
            pair_distances: BTreeMap::new(),
            next_node: 1,
            next_exemplar: 0,
            counters: TreeCounters::default(),
            rehearsal_cursor: 0,
            touched: std::collections::BTreeSet::new(),
            rehearsal: RehearsalCache::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TreeConfig {
        &self.config
    }

    /// Channels per frame.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Every node, by id.
    pub fn nodes(&self) -> &BTreeMap<NodeId, Node> {
        &self.nodes
    }

    /// Every stored exemplar, by id.
    pub fn exemplars(&self) -> &BTreeMap<ExemplarId, Exemplar> {
        &self.exemplars
    }

    /// Counters.
    pub fn counters(&self) -> TreeCounters {
        self.counters
    }

    /// The leaves other than the root: the primitives, in id order.
    pub fn primitives(&self) -> Vec<NodeId> {
        self.nodes.values().filter(|n| n.id != ROOT && n.children.is_empty()).map(|n| n.id).collect()
    }

    /// Whether there is at least one primitive (without collecting them).
    pub fn has_primitives(&self) -> bool {
        self.nodes.values().any(|n| n.id != ROOT && n.children.is_empty())
    }

    /// Whether `node` is a primitive (a leaf other than the root).
    pub fn is_primitive(&self, node: NodeId) -> bool {
        node != ROOT && self.nodes.get(&node).is_some_and(|n| n.children.is_empty())
    }

    /// Number of exemplars in the subtree of `node`.
    pub fn subtree_exemplars(&self, node: NodeId) -> usize {
        let n = &self.nodes[&node];
        n.exemplars.len() + n.children.iter().map(|&c| self.subtree_exemplars(c)).sum::<usize>()
    }

    /// Exemplar ids in the subtree of `node`, in id order.
    pub fn subtree_exemplar_ids(&self, node: NodeId) -> Vec<ExemplarId> {
        let mut out = Vec::new();
        self.collect(node, &mut out);
        out.sort_unstable();
        out
    }

    fn collect(&self, node: NodeId, out: &mut Vec<ExemplarId>) {
        let n = &self.nodes[&node];
        out.extend_from_slice(&n.exemplars);
        for &c in &n.children {
            self.collect(c, out);
        }
    }

    /// Total frames stored.
    pub fn stored_frames(&self) -> usize {
        self.exemplars.values().map(|e| e.len).sum()
    }

    /// Number of HMM states for a segment of `len` frames.
    pub fn states_for(&self, len: usize) -> usize {
        let per = self.config.rate * self.config.state_duration;
        ((len as f64 / per).round() as usize).clamp(self.config.min_states, self.config.max_states).min(len.max(1))
    }

    fn prior(&self) -> GaussianPrior {
        GaussianPrior { min_variance: self.config.min_variance, ..GaussianPrior::default() }
    }

    fn train_config(&self) -> TrainConfig {
        TrainConfig {
            max_iter: self.config.train_iterations,
            tolerance: Tolerance::Relative(1e-5),
            seed: self.config.seed,
            parallel: false,
            ..TrainConfig::default()
        }
    }

    /// Trains a left-to-right HMM on `seqs` with `states` states.
    fn train(&self, seqs: &Sequences, states: usize) -> Result<GaussianHmm> {
        let mut m = GaussianHmm::new(states, self.dim, Covariance::Diagonal, Topology::LeftToRight)?;
        m.fit(seqs, &self.train_config(), &self.prior())?;
        Ok(m)
    }

    /// Checks a segment and encodes it as an HMM (not stored).
    pub fn encode(&self, frames: &[f64]) -> Result<(GaussianHmm, f64)> {
        if frames.is_empty() || !frames.len().is_multiple_of(self.dim) {
            return Err(TreeError::Segment(format!(
                "{} values is not a whole number of {}-channel frames",
                frames.len(),
                self.dim
            )));
        }
        if let Some(i) = frames.iter().position(|v| !v.is_finite()) {
            return Err(TreeError::Segment(format!("value {i} is not finite")));
        }
        let len = frames.len() / self.dim;
        let min_len = 2 * self.config.min_states;
        if len < min_len {
            return Err(TreeError::Segment(format!("{len} frames, at least {min_len} needed")));
        }
        let seqs = Sequences::single(frames, self.dim)?;
        let model = self.train(&seqs, self.states_for(len))?;
        let ll = model.score(&seqs)?;
        Ok((model, ll))
    }

    /// Distance between a probe (model + frames + self-likelihood) and a node's group model.
    fn probe_node_distance(&self, probe: &ScoredModel, node: &Node) -> Result<f64> {
        let model = node.model.as_ref().expect("non-root nodes have a model");
        let (data, lengths) = self.concat(&node.representatives);
        let seqs = Sequences::new(&data, self.dim, &lengths)?;
        let scored = ScoredModel { model, sequences: seqs, self_log_likelihood: node.self_log_likelihood };
        Ok(probe.distance(&scored)?)
    }

    fn concat(&self, ids: &[ExemplarId]) -> (Vec<f64>, Vec<usize>) {
        let mut data = Vec::new();
        let mut lengths = Vec::new();
        for id in ids {
            let e = &self.exemplars[id];
            data.extend_from_slice(&e.frames);
            lengths.push(e.len);
        }
        (data, lengths)
    }

    fn exemplar_distance(&mut self, a: ExemplarId, b: ExemplarId) -> Result<f64> {
        if a == b {
            return Ok(0.0);
        }
        if let Some(&d) = self.pair_distances.get(&key(a, b)) {
            return Ok(d);
        }
        let (ea, eb) = (&self.exemplars[&a], &self.exemplars[&b]);
        let sa = ScoredModel {
            model: &ea.model,
            sequences: Sequences::single(&ea.frames, self.dim)?,
            self_log_likelihood: ea.self_log_likelihood,
        };
        let sb = ScoredModel {
            model: &eb.model,
            sequences: Sequences::single(&eb.frames, self.dim)?,
            self_log_likelihood: eb.self_log_likelihood,
        };
        let d = sa.distance(&sb)?;
        self.pair_distances.insert(key(a, b), d);
        Ok(d)
    }

    /// Descends from the root with a probe, without changing anything.
    fn descend(&self, probe: &ScoredModel, skip: Option<NodeId>) -> Result<Placement> {
        self.descend_cached(probe, skip, None)
    }

    /// [`Self::descend`]; when the probe is stored exemplar `cached.0`, its distances to nodes are
    /// looked up in and added to the rehearsal cache `cached.1`.
    fn descend_cached(
        &self,
        probe: &ScoredModel,
        skip: Option<NodeId>,
        mut cached: Option<(ExemplarId, &mut RehearsalCache)>,
    ) -> Result<Placement> {
        let mut at = ROOT;
        let mut path = Vec::new();
        let mut distances = Vec::new();
        loop {
            let mut best: Option<(NodeId, f64)> = None;
            for &c in &self.nodes[&at].children {
                if Some(c) == skip {
                    continue;
                }
                let d = match &mut cached {
                    Some((e, cache)) => match cache.get(*e, c) {
                        Some(d) => d,
                        None => {
                            let d = self.probe_node_distance(probe, &self.nodes[&c])?;
                            cache.put(*e, c, d);
                            d
                        }
                    },
                    None => self.probe_node_distance(probe, &self.nodes[&c])?,
                };
                if best.is_none_or(|(_, bd)| d < bd) {
                    best = Some((c, d));
                }
            }
            match best {
                Some((c, d)) if d < self.nodes[&c].threshold => {
                    path.push(c);
                    distances.push(d);
                    at = c;
                }
                _ => break,
            }
        }
        Ok(Placement { path, distances, node: at, primitive: self.is_primitive(at).then_some(at) })
    }

    /// Recognition without insertion: encodes `frames` and descends. The deepest node reached is the
    /// label; `primitive` is set when it is a leaf.
    pub fn recognize(&self, frames: &[f64]) -> Result<Placement> {
        let (model, ll) = self.encode(frames)?;
        let probe =
            ScoredModel { model: &model, sequences: Sequences::single(frames, self.dim)?, self_log_likelihood: ll };
        self.descend(&probe, None)
    }

    /// Inserts a segment (standardised frames, row-major): encode, descend, place, re-cluster the
    /// node reached, enforce the memory caps.
    pub fn insert(&mut self, frames: &[f64]) -> Result<Insertion> {
        let (model, ll) = match self.encode(frames) {
            Ok(x) => x,
            Err(e) => {
                self.counters.rejected += 1;
                return Err(e);
            }
        };
        // The exemplar's distances go into the rehearsal cache under the id it is about to get.
        let id = self.next_exemplar;
        let mut cache = std::mem::take(&mut self.rehearsal);
        let placement = {
            let probe =
                ScoredModel { model: &model, sequences: Sequences::single(frames, self.dim)?, self_log_likelihood: ll };
            self.descend_cached(&probe, None, Some((id, &mut cache)))?
        };
        self.rehearsal = cache;
        self.next_exemplar += 1;
        let len = frames.len() / self.dim;
        self.exemplars.insert(
            id,
            Exemplar { id, frames: frames.to_vec(), len, model, self_log_likelihood: ll, node: placement.node },
        );
        self.nodes.get_mut(&placement.node).expect("node").exemplars.push(id);
        self.touched.insert(placement.node);
        self.counters.inserted += 1;
        let mut events = Vec::new();
        self.recluster(placement.node, &mut events)?;
        self.refresh_models(placement.node)?;
        self.enforce_caps(&mut events)?;
        let node = self.exemplars.get(&id).map_or(placement.node, |e| e.node);
        Ok(Insertion { exemplar: id, placement, node, events })
    }

    /// Clusters the exemplars held directly by `node`; forms a child for each tight enough group.
    fn recluster(&mut self, node: NodeId, events: &mut Vec<TreeEvent>) -> Result<()> {
        let ids = self.nodes[&node].exemplars.clone();
        let n = ids.len();
        if n < self.config.min_cluster {
            return Ok(());
        }
        let mut dist = vec![0.0; n * n];
        for i in 0..n {
            for j in i + 1..n {
                let d = self.exemplar_distance(ids[i], ids[j])?;
                dist[i * n + j] = d;
                dist[j * n + i] = d;
            }
        }
        let pairs: Vec<f64> =
            (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).map(|(i, j)| dist[i * n + j]).collect();
        let mean = pairs.iter().sum::<f64>() / pairs.len() as f64;
        let sd = (pairs.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / pairs.len() as f64).sqrt();
        let own = mean - self.config.cutoff_k * sd;
        let mut cutoff = own;
        // Inside a node that already is a tight group (a leaf of one motion), the spread of its own
        // distances would cut it apart: never cut below the node's own acceptance radius.
        if node != ROOT {
            let n_ = &self.nodes[&node];
            if n_.threshold.is_finite() {
                cutoff = cutoff.max(n_.threshold / self.config.threshold_factor);
            }
        }
        let min_cluster = self.config.min_cluster;
        let mut groups: Vec<Vec<usize>> =
            complete_linkage(&dist, n, cutoff).into_iter().filter(|c| c.len() >= min_cluster).collect();
        // Exemplars of one motion alone in an internal node (the root, say) spread about their own
        // mean, and `μ - k·σ` of their distances cuts them all apart. Groups as tight as the
        // tree's typical leaf (median leaf radius) are motions too.
        if groups.is_empty() && !self.is_primitive(node) {
            let mut radii: Vec<f64> = self
                .nodes
                .values()
                .filter(|x| x.id != ROOT && x.children.is_empty() && x.threshold.is_finite())
                .map(|x| x.threshold / self.config.threshold_factor)
                .collect();
            if !radii.is_empty() {
                radii.sort_by(f64::total_cmp);
                let typical = radii[radii.len() / 2];
                if typical > cutoff {
                    groups =
                        complete_linkage(&dist, n, typical).into_iter().filter(|c| c.len() >= min_cluster).collect();
                }
            }
        }
        // That floor must not keep apart-lying motions together: a node formed as a loose group
        // (its radius set by the spread of its parent) may hold two motions, each tight, far apart.
        if node != ROOT && groups.len() < 2 && cutoff > own {
            let sep = self.config.split_separation;
            let split: Vec<Vec<usize>> =
                complete_linkage(&dist, n, own).into_iter().filter(|c| c.len() >= min_cluster).collect();
            let d = &dist;
            let diameter =
                |g: &[usize]| g.iter().flat_map(|&i| g.iter().map(move |&j| d[i * n + j])).fold(0.0f64, f64::max);
            let gap = |a: &[usize], b: &[usize]| {
                a.iter().flat_map(|&i| b.iter().map(move |&j| d[i * n + j])).fold(f64::INFINITY, f64::min)
            };
            let separated = split.len() >= 2
                && (0..split.len()).all(|a| {
                    (a + 1..split.len())
                        .all(|b| gap(&split[a], &split[b]) >= sep * diameter(&split[a]).max(diameter(&split[b])))
                });
            if separated {
                groups = split;
            }
        }
        // Below the root a leaf only divides when it holds two distinct groups: one tight group inside
        // an already tight leaf is the leaf itself (splitting it would grow a chain). An internal node's
        // own exemplars fitted none of its children, so one tight group of them is a new motion.
        if node != ROOT && groups.len() < 2 && self.is_primitive(node) {
            return Ok(());
        }
        for members in groups {
            let member_ids: Vec<ExemplarId> = members.iter().map(|&i| ids[i]).collect();
            let diameter = members
                .iter()
                .flat_map(|&i| members.iter().map(move |&j| (i, j)))
                .map(|(i, j)| dist[i * n + j])
                .fold(0.0f64, f64::max);
            let was_leaf = self.is_primitive(node);
            let child = self.next_node;
            self.next_node += 1;
            let depth = self.nodes[&node].depth + 1;
            self.nodes.insert(
                child,
                Node {
                    id: child,
                    parent: Some(node),
                    children: Vec::new(),
                    exemplars: member_ids.clone(),
                    model: None,
                    representatives: Vec::new(),
                    self_log_likelihood: 0.0,
                    threshold: self.config.threshold_factor * diameter.max(1e-6),
                    depth,
                    trained_on: 0,
                },
            );
            {
                let parent = self.nodes.get_mut(&node).expect("node");
                parent.children.push(child);
                parent.exemplars.retain(|e| !member_ids.contains(e));
            }
            for e in &member_ids {
                self.exemplars.get_mut(e).expect("exemplar").node = child;
            }
            self.train_node(child)?;
            events.push(TreeEvent::NodeCreated { node: child, parent: node, exemplars: member_ids });
            if was_leaf {
                events.push(TreeEvent::NodeSplit { node, child });
            }
        }
        Ok(())
    }

    /// Picks representatives (spread over the subtree) and trains the node's group model.
    fn train_node(&mut self, node: NodeId) -> Result<()> {
        if node == ROOT {
            return Ok(());
        }
        let ids = self.subtree_exemplar_ids(node);
        if ids.is_empty() {
            return Ok(());
        }
        let r = self.config.representatives.min(ids.len());
        let reps: Vec<ExemplarId> = (0..r).map(|k| ids[k * ids.len() / r]).collect();
        let (data, lengths) = self.concat(&reps);
        let seqs = Sequences::new(&data, self.dim, &lengths)?;
        let mut lens = lengths.clone();
        lens.sort_unstable();
        let states = self.states_for(lens[lens.len() / 2]);
        // A node that already has a model of this size is refined from it (a few warm-started
        // iterations); otherwise trained from scratch.
        let model = match self.nodes[&node].model.as_ref().filter(|m| m.n_states() == states) {
            Some(old) => {
                let mut m = old.clone();
                let config = TrainConfig {
                    max_iter: self.config.train_iterations.div_ceil(3),
                    initialize: mneme_hmm::ParamSet::NONE,
                    ..self.train_config()
                };
                m.fit(&seqs, &config, &self.prior())?;
                m
            }
            None => self.train(&seqs, states)?,
        };
        let ll = model.score(&seqs)?;
        let n = self.nodes.get_mut(&node).expect("node");
        n.model = Some(model);
        n.representatives = reps;
        n.self_log_likelihood = ll;
        self.rehearsal.retrained(node);
        n.trained_on = ids.len();
        Ok(())
    }

    /// Retrains the group models of `node` and its ancestors whose subtree grew by a quarter since
    /// they were trained.
    fn refresh_models(&mut self, node: NodeId) -> Result<()> {
        let mut at = Some(node);
        while let Some(n) = at {
            let count = self.subtree_exemplars(n);
            let trained = self.nodes[&n].trained_on;
            if n != ROOT && (self.nodes[&n].model.is_none() || count * 4 >= trained * 5 || count < trained) {
                self.train_node(n)?;
            }
            at = self.nodes[&n].parent;
        }
        Ok(())
    }

    /// Forgets the most redundant exemplars until the caps hold.
    fn enforce_caps(&mut self, events: &mut Vec<TreeEvent>) -> Result<()> {
        loop {
            let over_node = self
                .nodes
                .values()
                .filter(|n| n.exemplars.len() > self.config.max_exemplars_per_node)
                .map(|n| n.id)
                .next();
            let target = match over_node {
                Some(n) => n,
                None if self.stored_frames() > self.config.max_total_frames && self.exemplars.len() > 1 => {
                    // The fullest node gives up its most redundant exemplar.
                    self.nodes
                        .values()
                        .max_by_key(|n| (n.exemplars.len(), std::cmp::Reverse(n.id)))
                        .map(|n| n.id)
                        .expect("root")
                }
                None => return Ok(()),
            };
            let ids = self.nodes[&target].exemplars.clone();
            if ids.len() < 2 {
                // Only the frame cap can get here with a single exemplar: drop the oldest anywhere.
                let oldest = *self.exemplars.keys().next().expect("exemplars");
                self.drop_exemplar(oldest, events);
                continue;
            }
            // Most redundant: smallest distance to its nearest neighbour in the node; ties: oldest.
            let mut worst: Option<(f64, ExemplarId)> = None;
            for &a in &ids {
                let mut nearest = f64::INFINITY;
                for &b in &ids {
                    if a != b {
                        nearest = nearest.min(self.exemplar_distance(a, b)?);
                    }
                }
                if worst.is_none_or(|(w, _)| nearest < w) {
                    worst = Some((nearest, a));
                }
            }
            let victim = worst.expect("two exemplars").1;
            self.drop_exemplar(victim, events);
            // Representatives may have pointed at it.
            let mut at = Some(target);
            while let Some(n) = at {
                if self.nodes[&n].representatives.contains(&victim) {
                    self.train_node(n)?;
                }
                at = self.nodes[&n].parent;
            }
        }
    }

    fn drop_exemplar(&mut self, id: ExemplarId, events: &mut Vec<TreeEvent>) {
        let e = self.exemplars.remove(&id).expect("exemplar");
        self.nodes.get_mut(&e.node).expect("node").exemplars.retain(|x| *x != id);
        self.pair_distances.retain(|&(a, b), _| a != id && b != id);
        self.counters.dropped_exemplars += 1;
        self.counters.dropped_frames += e.len as u64;
        events.push(TreeEvent::ExemplarDropped { exemplar: id, node: e.node });
    }

    /// Memory consolidation (rehearsal): stored exemplars (a rotating sample of
    /// `consolidate_sample`) are taken out and re-inserted by descent; sibling leaves that became
    /// indistinguishable are merged, empty leaves removed, and the nodes that changed (by moves,
    /// merges or insertions since the last pass, with their ancestors) are re-clustered and
    /// retrained.
    pub fn consolidate(&mut self) -> Result<Vec<TreeEvent>> {
        let mut events = Vec::new();
        self.counters.consolidations += 1;
        let mut dirty: std::collections::BTreeSet<NodeId> = std::collections::BTreeSet::new();
        // Motion level: re-insert a rotating sample of the stored exemplars (all of them when there
        // are no more than `consolidate_sample`), so that a pass costs the same however long the
        // daemon has run and every exemplar is rehearsed in turn.
        let all: Vec<ExemplarId> = self.exemplars.keys().copied().collect();
        let sample: Vec<ExemplarId> = if all.len() <= self.config.consolidate_sample {
            all
        } else {
            let start = all.partition_point(|&e| e < self.rehearsal_cursor);
            let picked: Vec<ExemplarId> =
                (0..self.config.consolidate_sample).map(|k| all[(start + k) % all.len()]).collect();
            self.rehearsal_cursor = all[(start + self.config.consolidate_sample) % all.len()];
            picked
        };
        let mut cache = std::mem::take(&mut self.rehearsal);
        for id in sample {
            let old = self.exemplars[&id].node;
            let placement = {
                let e = &self.exemplars[&id];
                let probe = ScoredModel {
                    model: &e.model,
                    sequences: Sequences::single(&e.frames, self.dim)?,
                    self_log_likelihood: e.self_log_likelihood,
                };
                // (On an error the cache is dropped: it only saves work.)
                self.descend_cached(&probe, None, Some((id, &mut cache)))?
            };
            // A node only moves an exemplar out when the descent reaches a different node that is not
            // above it (going up would undo the clustering that formed the node).
            let to = placement.node;
            if to != old && !self.is_ancestor(to, old) {
                self.nodes.get_mut(&old).expect("node").exemplars.retain(|x| *x != id);
                self.nodes.get_mut(&to).expect("node").exemplars.push(id);
                self.exemplars.get_mut(&id).expect("exemplar").node = to;
                self.counters.moved_exemplars += 1;
                self.mark_dirty(old, &mut dirty);
                self.mark_dirty(to, &mut dirty);
            }
        }
        self.rehearsal = cache;
        // Nodes that changed since the last pass (insertions) are examined too.
        let touched = std::mem::take(&mut self.touched);
        for n in touched {
            if self.nodes.contains_key(&n) {
                self.mark_dirty(n, &mut dirty);
            }
        }
        // Node level: merge indistinguishable sibling leaves (pairs with at least one changed leaf).
        let parents: Vec<NodeId> = self.nodes.keys().copied().collect();
        for p in parents {
            if !self.nodes.contains_key(&p) {
                continue;
            }
            loop {
                let leaves: Vec<NodeId> =
                    self.nodes[&p].children.iter().copied().filter(|&c| self.is_primitive(c)).collect();
                let mut merge: Option<(NodeId, NodeId)> = None;
                'outer: for (i, &a) in leaves.iter().enumerate() {
                    for &b in &leaves[i + 1..] {
                        if !dirty.contains(&a) && !dirty.contains(&b) {
                            continue;
                        }
                        let (na, nb) = (&self.nodes[&a], &self.nodes[&b]);
                        if na.model.is_none() || nb.model.is_none() {
                            continue;
                        }
                        let d = self.node_distance(a, b)?;
                        if d < self.config.merge_factor * na.threshold.min(nb.threshold) {
                            merge = Some((a, b));
                            break 'outer;
                        }
                    }
                }
                let Some((a, b)) = merge else { break };
                let moved = std::mem::take(&mut self.nodes.get_mut(&b).expect("node").exemplars);
                for e in &moved {
                    self.exemplars.get_mut(e).expect("exemplar").node = a;
                }
                let threshold_b = self.nodes[&b].threshold;
                {
                    let na = self.nodes.get_mut(&a).expect("node");
                    na.exemplars.extend(moved);
                    na.threshold = na.threshold.max(threshold_b);
                }
                self.nodes.get_mut(&p).expect("node").children.retain(|&c| c != b);
                self.nodes.remove(&b);
                dirty.remove(&b);
                self.counters.merged_nodes += 1;
                self.train_node(a)?;
                self.mark_dirty(a, &mut dirty);
                events.push(TreeEvent::NodeMerged { from: vec![b], into: a });
            }
        }
        self.remove_empty_leaves(&mut events);
        dirty.retain(|n| self.nodes.contains_key(n));
        // Re-cluster and retrain the changed nodes, deepest first so that parents see their
        // children's final content.
        let mut order: Vec<(usize, NodeId)> = dirty.iter().map(|n| (self.nodes[n].depth, *n)).collect();
        order.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        for (_, n) in &order {
            if self.nodes.contains_key(n) {
                self.recluster(*n, &mut events)?;
            }
        }
        for (_, n) in &order {
            if *n != ROOT && self.nodes.contains_key(n) && self.needs_training(*n) {
                self.train_node(*n)?;
            }
        }
        self.enforce_caps(&mut events)?;
        self.remove_empty_leaves(&mut events);
        self.touched.clear();
        Ok(events)
    }

    /// A group model is retrained when it has none, when its subtree grew or shrank by a quarter
    /// since it was trained, or when one of its representatives left the subtree.
    fn needs_training(&self, node: NodeId) -> bool {
        let n = &self.nodes[&node];
        let count = self.subtree_exemplars(node);
        if count == 0 {
            return false;
        }
        if n.model.is_none() || count * 4 >= n.trained_on * 5 || count * 5 <= n.trained_on * 4 {
            return true;
        }
        let members = self.subtree_exemplar_ids(node);
        n.representatives.iter().any(|r| members.binary_search(r).is_err())
    }

    /// Marks `node` and its ancestors as changed.
    fn mark_dirty(&self, node: NodeId, dirty: &mut std::collections::BTreeSet<NodeId>) {
        let mut at = Some(node);
        while let Some(n) = at {
            dirty.insert(n);
            at = self.nodes.get(&n).and_then(|x| x.parent);
        }
    }

    /// Leaves left without exemplars (moved or forgotten) disappear; reported as merged into their
    /// parent, which becomes a leaf again if it has no other child.
    fn remove_empty_leaves(&mut self, events: &mut Vec<TreeEvent>) {
        loop {
            let empty: Vec<NodeId> = self
                .nodes
                .values()
                .filter(|n| n.id != ROOT && n.children.is_empty() && n.exemplars.is_empty())
                .map(|n| n.id)
                .collect();
            if empty.is_empty() {
                return;
            }
            for e in empty {
                let parent = self.nodes[&e].parent.expect("non-root");
                self.nodes.get_mut(&parent).expect("node").children.retain(|&c| c != e);
                self.nodes.remove(&e);
                self.counters.merged_nodes += 1;
                events.push(TreeEvent::NodeMerged { from: vec![e], into: parent });
            }
        }
    }

    fn is_ancestor(&self, a: NodeId, mut b: NodeId) -> bool {
        while let Some(p) = self.nodes[&b].parent {
            if p == a {
                return true;
            }
            b = p;
        }
        false
    }

    /// Symmetric distance between two nodes' group models on their representatives.
    pub fn node_distance(&self, a: NodeId, b: NodeId) -> Result<f64> {
        let (na, nb) = (&self.nodes[&a], &self.nodes[&b]);
        let (ma, mb) = match (&na.model, &nb.model) {
            (Some(x), Some(y)) => (x, y),
            _ => return Err(TreeError::Config(format!("node {a} or {b} has no model"))),
        };
        let (da, la) = self.concat(&na.representatives);
        let (db, lb) = self.concat(&nb.representatives);
        let sa = ScoredModel {
            model: ma,
            sequences: Sequences::new(&da, self.dim, &la)?,
            self_log_likelihood: na.self_log_likelihood,
        };
        let sb = ScoredModel {
            model: mb,
            sequences: Sequences::new(&db, self.dim, &lb)?,
            self_log_likelihood: nb.self_log_likelihood,
        };
        Ok(sa.distance(&sb)?)
    }

    /// The node holding an exemplar (if still stored).
    pub fn node_of(&self, exemplar: ExemplarId) -> Option<NodeId> {
        self.exemplars.get(&exemplar).map(|e| e.node)
    }
}

/// Complete-linkage agglomerative clustering of `n` items with a full distance matrix, stopping when
/// the closest pair of clusters is farther than `cutoff` (complete linkage: farthest members).
/// Clusters come out ordered by their smallest member.
pub fn complete_linkage(dist: &[f64], n: usize, cutoff: f64) -> Vec<Vec<usize>> {
    let mut clusters: Vec<Vec<usize>> = (0..n).map(|i| vec![i]).collect();
    let mut link = dist.to_vec();
    let mut alive: Vec<usize> = (0..n).collect();
    loop {
        let mut best: Option<(f64, usize, usize)> = None;
        for (x, &a) in alive.iter().enumerate() {
            for &b in &alive[x + 1..] {
                let d = link[a * n + b];
                if best.is_none_or(|(bd, _, _)| d < bd) {
                    best = Some((d, a, b));
                }
            }
        }
        match best {
            Some((d, a, b)) if d <= cutoff => {
                let moved = std::mem::take(&mut clusters[b]);
                clusters[a].extend(moved);
                for &c in &alive {
                    let v = link[a * n + c].max(link[b * n + c]);
                    link[a * n + c] = v;
                    link[c * n + a] = v;
                }
                alive.retain(|&c| c != b);
            }
            _ => break,
        }
    }
    let mut out: Vec<Vec<usize>> = alive
        .iter()
        .map(|&a| {
            let mut c = clusters[a].clone();
            c.sort_unstable();
            c
        })
        .collect();
    out.sort_by_key(|c| c[0]);
    out
}
