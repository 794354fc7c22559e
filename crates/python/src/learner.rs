//! `mneme.Learner` (the on-line pipeline: segmenter, primitive tree, motion graph) and
//! `mneme.Memory` (what it learned: summaries as plain Python structures, recognition,
//! generation, and MCAP snapshots).

use std::path::PathBuf;

use mneme_learner::{Learner as RustLearner, LearnerConfig, LearnerEvent, Memory as RustMemory, WalkMode};
use numpy::PyArray1;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString};

use crate::convert::{FramesAndLabels, array2, finite, index_array, matrix, os_error, value_error, vector};
use crate::pyjson::{merge, to_python, to_value};

/// Storage errors: unreadable files are OSError, content problems ValueError.
pub fn storage_error(e: mneme_mcap::StorageError) -> PyErr {
    match e {
        mneme_mcap::StorageError::Io { .. } => os_error(e),
        other => value_error(other),
    }
}

/// A learner event as a dict: `{"event": "SegmentClosed", ...its fields}`.
pub fn event_dict<'py>(py: Python<'py>, e: &LearnerEvent) -> PyResult<Bound<'py, PyAny>> {
    let v = serde_json::to_value(e).map_err(value_error)?;
    let serde_json::Value::Object(map) = v else { return to_python(py, &v) };
    let (name, fields) = map.into_iter().next().expect("externally tagged event");
    let mut out = serde_json::Map::new();
    out.insert("event".into(), serde_json::Value::String(name));
    match fields {
        serde_json::Value::Object(f) => out.extend(f),
        other => {
            out.insert("value".into(), other);
        }
    }
    to_python(py, &serde_json::Value::Object(out))
}

fn events<'py>(py: Python<'py>, events: &[LearnerEvent]) -> PyResult<Bound<'py, PyList>> {
    let list = PyList::empty(py);
    for e in events {
        list.append(event_dict(py, e)?)?;
    }
    Ok(list)
}

/// A learner configuration from None, a dict (top-level keys, `segmenter` and `tree` sub-dicts),
/// TOML text, or a path to a TOML file.
fn config(config: Option<&Bound<'_, PyAny>>) -> PyResult<LearnerConfig> {
    let Some(c) = config.filter(|c| !c.is_none()) else { return Ok(LearnerConfig::default()) };
    if let Ok(s) = c.cast::<PyString>() {
        return LearnerConfig::from_toml(s.to_str()?).map_err(|e| PyValueError::new_err(format!("config: {e}")));
    }
    if let Ok(p) = c.extract::<PathBuf>()
        && !c.is_instance_of::<PyDict>()
    {
        let text = std::fs::read_to_string(&p).map_err(|e| os_error(format!("{}: {e}", p.display())))?;
        return LearnerConfig::from_toml(&text).map_err(|e| PyValueError::new_err(format!("{}: {e}", p.display())));
    }
    let mut base = serde_json::to_value(LearnerConfig::default()).map_err(value_error)?;
    merge(&mut base, to_value(c)?);
    serde_json::from_value(base).map_err(|e| PyValueError::new_err(format!("config: {e}")))
}

/// The on-line learner. Channels are fixed by the first frame unless `dim` is given.
#[pyclass(name = "Learner", module = "mneme._mneme")]
pub struct Learner {
    config: LearnerConfig,
    channels: Vec<String>,
    inner: Option<RustLearner>,
    out: Vec<LearnerEvent>,
}

impl Learner {
    fn learner(&mut self, dim: usize) -> PyResult<&mut RustLearner> {
        if self.inner.is_none() {
            if !self.channels.is_empty() && self.channels.len() != dim {
                return Err(PyValueError::new_err(format!(
                    "{} channel names for {dim}-channel frames",
                    self.channels.len()
                )));
            }
            self.inner = Some(RustLearner::new(dim, self.channels.clone(), self.config.clone()).map_err(value_error)?);
        }
        Ok(self.inner.as_mut().expect("learner"))
    }

    fn started(&self) -> PyResult<&RustLearner> {
        self.inner.as_ref().ok_or_else(|| PyValueError::new_err("the learner has seen no frame yet"))
    }
}

#[pymethods]
impl Learner {
    /// `config`: None (defaults), a dict of `LearnerConfig` keys (with `segmenter` and `tree`
    /// sub-dicts), TOML text, or a TOML file path; `rate` (Hz) overrides the config's.
    #[new]
    #[pyo3(signature = (config = None, *, rate = None, dim = None, channels = None))]
    fn new(
        config: Option<&Bound<'_, PyAny>>,
        rate: Option<f64>,
        dim: Option<usize>,
        channels: Option<Vec<String>>,
    ) -> PyResult<Self> {
        let mut config = self::config(config)?;
        if let Some(r) = rate {
            config.rate = r;
        }
        let mut l = Self { config, channels: channels.unwrap_or_default(), inner: None, out: Vec::new() };
        if let Some(d) = dim {
            l.learner(d)?;
        }
        Ok(l)
    }

    /// A learner that continues from `memory` (a copy of it).
    #[staticmethod]
    fn from_memory(memory: &Memory) -> PyResult<Self> {
        let inner = RustLearner::from_memory(memory.inner.clone()).map_err(value_error)?;
        Ok(Self {
            config: memory.inner.config.clone(),
            channels: memory.inner.channels.clone(),
            inner: Some(inner),
            out: Vec::new(),
        })
    }

    /// Feeds one frame; returns the events it caused (dicts).
    fn push<'py>(&mut self, py: Python<'py>, frame: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyList>> {
        let f = vector(frame, "frame", None)?;
        let mut out = std::mem::take(&mut self.out);
        let r = self.learner(f.len())?.push(&f, &mut out);
        let list = events(py, &out);
        out.clear();
        self.out = out;
        r.map_err(value_error)?;
        list
    }

    /// Feeds every row of `X` (frames x channels) with the GIL released and returns the events.
    /// A bad row (NaN, wrong size) is skipped and counted, as the CLI and the daemon do, unless
    /// `strict=True`, which raises ValueError at it (the rows before it are learned).
    #[pyo3(signature = (X, *, strict = false))]
    #[allow(non_snake_case)]
    fn push_many<'py>(&mut self, py: Python<'py>, X: &Bound<'py, PyAny>, strict: bool) -> PyResult<Bound<'py, PyList>> {
        let dim = self.inner.as_ref().map(|l| l.dim());
        let x = matrix(X, "X", dim)?;
        if strict {
            finite(&x, "X")?;
        }
        if x.rows == 0 {
            return Ok(PyList::empty(py));
        }
        let mut out = std::mem::take(&mut self.out);
        let learner = self.learner(x.cols)?;
        let r = py.detach(|| {
            for i in 0..x.rows {
                match learner.push(x.row(i), &mut out) {
                    Ok(()) => {}
                    Err(mneme_learner::LearnerError::Frame(_)) if !strict => {}
                    Err(e) => return Err(format!("row {i}: {e}")),
                }
            }
            Ok(())
        });
        let list = events(py, &out);
        out.clear();
        self.out = out;
        r.map_err(PyValueError::new_err)?;
        list
    }

    /// Ends the presentation of the stream (an epoch): closes the last segment, consolidates, and
    /// returns the events. The next frame starts a new epoch with the memory kept.
    fn flush<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let mut out = std::mem::take(&mut self.out);
        let r = match &mut self.inner {
            Some(l) => py.detach(|| l.flush(&mut out)),
            None => Ok(()),
        };
        let list = events(py, &out);
        out.clear();
        self.out = out;
        r.map_err(value_error)?;
        list
    }

    /// A copy of the memory learned so far.
    #[getter]
    fn memory(&self) -> PyResult<Memory> {
        Ok(Memory { inner: self.started()?.memory().clone() })
    }

    /// Counters (frames, rejected frames, segments, inserted, ...).
    #[getter]
    fn counters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &serde_json::to_value(self.started()?.memory().counters).map_err(value_error)?)
    }

    /// Seconds spent per stage (segmenter, insert, consolidate, scaffold).
    #[getter]
    fn timing<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &serde_json::to_value(self.started()?.timing()).map_err(value_error)?)
    }

    /// See `Memory.recognize`.
    #[allow(non_snake_case)]
    fn recognize<'py>(&self, py: Python<'py>, X: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        recognize(py, self.started()?.memory(), X)
    }

    /// See `Memory.early_recognize`.
    #[allow(non_snake_case)]
    fn early_recognize<'py>(&self, py: Python<'py>, X_partial: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        early_recognize(py, self.started()?.memory(), X_partial)
    }

    /// See `Memory.predict`.
    #[pyo3(signature = (X_partial, *, previous = None, prior = "graph", horizon = None))]
    #[allow(non_snake_case)]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        X_partial: &Bound<'py, PyAny>,
        previous: Option<u64>,
        prior: &str,
        horizon: Option<f64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        predict(py, self.started()?.memory(), X_partial, previous, prior, horizon)
    }

    /// See `Memory.generate`.
    #[pyo3(signature = (start, n, *, sample = false, seed = 0, blend = 0.2))]
    fn generate<'py>(
        &self,
        py: Python<'py>,
        start: u64,
        n: usize,
        sample: bool,
        seed: u64,
        blend: f64,
    ) -> PyResult<FramesAndLabels<'py>> {
        generate(py, self.started()?.memory(), start, n, sample, seed, blend)
    }
}

fn recognize<'py>(py: Python<'py>, memory: &RustMemory, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    let m = matrix(x, "X", Some(memory.dim))?;
    let placement = py.detach(|| memory.recognize(&m.data)).map_err(value_error)?;
    to_python(py, &serde_json::to_value(placement).map_err(value_error)?)
}

fn early_recognize<'py>(py: Python<'py>, memory: &RustMemory, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    let m = matrix(x, "X_partial", Some(memory.dim))?;
    let ranking = py.detach(|| memory.early_recognize(&m.data)).map_err(value_error)?;
    to_python(py, &serde_json::to_value(ranking).map_err(value_error)?)
}

fn predict<'py>(
    py: Python<'py>,
    memory: &RustMemory,
    x: &Bound<'py, PyAny>,
    previous: Option<u64>,
    prior: &str,
    horizon: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let prior = match prior {
        "graph" => mneme_learner::PredictionPrior::Graph,
        "uniform" => mneme_learner::PredictionPrior::Uniform,
        other => return Err(PyValueError::new_err(format!("prior must be 'graph' or 'uniform', got {other:?}"))),
    };
    let m = matrix(x, "X_partial", Some(memory.dim))?;
    let p = py.detach(|| memory.predict(&m.data, previous, prior, horizon)).map_err(value_error)?;
    let out = PyDict::new(py);
    out.set_item("observed_frames", p.observed_frames)?;
    out.set_item("ranking", to_python(py, &serde_json::to_value(&p.ranking).map_err(value_error)?)?)?;
    let rows = p.predicted.len() / p.dim.max(1);
    out.set_item("predicted", array2(py, p.predicted, rows, p.dim)?)?;
    let next: Vec<(u64, f64)> = p.next_primitives;
    out.set_item("next_primitives", next)?;
    out.set_item("remaining", p.remaining)?;
    out.set_item("confidence", p.confidence)?;
    out.set_item("novelty", p.novelty)?;
    Ok(out)
}

fn generate<'py>(
    py: Python<'py>,
    memory: &RustMemory,
    start: u64,
    n: usize,
    sample: bool,
    seed: u64,
    blend: f64,
) -> PyResult<FramesAndLabels<'py>> {
    let mode = if sample { WalkMode::Sampled(seed) } else { WalkMode::MostProbable };
    let t = py.detach(|| memory.generate(start, n, mode, blend)).map_err(value_error)?;
    let rows = t.primitive.len();
    Ok((array2(py, t.frames, rows, t.dim)?, index_array(py, t.primitive.iter().map(|&p| p as usize))))
}

/// What a learner learned.
#[pyclass(name = "Memory", module = "mneme._mneme", frozen)]
pub struct Memory {
    pub(crate) inner: RustMemory,
}

#[pymethods]
impl Memory {
    /// Loads a memory: an MCAP snapshot file (`mneme replay`'s result or a daemon snapshot), a
    /// snapshot directory (the newest valid snapshot; a damaged newest one is skipped with a
    /// warning), or the JSON of `mneme learn --memory-out`.
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        if path.is_dir() {
            let store = mneme_mcap::SnapshotStore::open(&path, usize::MAX).map_err(storage_error)?;
            let loaded = store
                .load_latest()
                .map_err(storage_error)?
                .ok_or_else(|| PyValueError::new_err(format!("{}: no snapshot in the directory", path.display())))?;
            for r in &loaded.rejected {
                let msg = format!("skipped snapshot {}: {}", r.path.display(), r.reason);
                PyErr::warn(py, &py.get_type::<pyo3::exceptions::PyUserWarning>(), &std::ffi::CString::new(msg)?, 1)?;
            }
            return Ok(Self { inner: loaded.memory });
        }
        if path.extension().is_some_and(|e| e == "json") {
            let text = std::fs::read_to_string(&path).map_err(|e| os_error(format!("{}: {e}", path.display())))?;
            let inner: RustMemory =
                serde_json::from_str(&text).map_err(|e| PyValueError::new_err(format!("{}: {e}", path.display())))?;
            return Ok(Self { inner });
        }
        let inner = mneme_mcap::read_snapshot_file(&path).map_err(|e| match e {
            mneme_mcap::StorageError::Io { .. } => os_error(e),
            other => PyValueError::new_err(format!("{}: {other}", path.display())),
        })?;
        Ok(Self { inner })
    }

    /// Writes the memory as an MCAP snapshot file, atomically (temporary file, fsync, rename);
    /// a `.json` path writes the JSON of `mneme learn --memory-out` instead. Returns bytes written.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<u64> {
        if path.extension().is_some_and(|e| e == "json") {
            let text = serde_json::to_string(&self.inner).map_err(value_error)?;
            mneme_mcap::write_atomic(&path, text.as_bytes()).map_err(storage_error)?;
            return Ok(text.len() as u64);
        }
        let memory = &self.inner;
        py.detach(|| mneme_mcap::write_snapshot_file(&path, memory)).map_err(storage_error)
    }

    /// Channels per frame.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim
    }

    /// Channel names.
    #[getter]
    fn channels(&self) -> Vec<String> {
        self.inner.channels.clone()
    }

    /// Frame rate (Hz) it learned at.
    #[getter]
    fn rate(&self) -> f64 {
        self.inner.config.rate
    }

    /// Completed presentations of the stream.
    #[getter]
    fn epochs(&self) -> u32 {
        self.inner.epochs
    }

    /// The primitive (leaf) ids.
    #[getter]
    fn primitives(&self) -> Vec<u64> {
        self.inner.tree.primitives()
    }

    /// Counters of the pipeline.
    #[getter]
    fn counters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &serde_json::to_value(self.inner.counters).map_err(value_error)?)
    }

    /// The configuration it learned with (a dict).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &serde_json::to_value(&self.inner.config).map_err(value_error)?)
    }

    /// Closed segments (dicts: epoch, start, end, exemplar, primitive, node), oldest first.
    #[getter]
    fn segments<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &serde_json::to_value(&self.inner.segments).map_err(value_error)?)
    }

    /// The tree's nodes as a list of dicts (id, parent, children, exemplars, subtree_exemplars,
    /// depth, primitive, states), root first: the `tree.nodes` of `mneme learn --json`.
    fn tree<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &serde_json::to_value(self.inner.tree_summary()).map_err(value_error)?)
    }

    /// The motion graph: `{"primitives": [...], "edges": [{"from", "to", "count", "probability"}]}`.
    fn graph<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &serde_json::to_value(self.inner.graph_summary()).map_err(value_error)?)
    }

    /// One primitive: its node, successors, predecessors, segment count and mean length; None for
    /// an unknown id.
    fn primitive<'py>(&self, py: Python<'py>, id: u64) -> PyResult<Bound<'py, PyAny>> {
        match self.inner.primitive_summary(id) {
            Some(s) => to_python(py, &serde_json::to_value(s).map_err(value_error)?),
            None => Ok(py.None().into_bound(py)),
        }
    }

    /// Per-frame primitive labels (-1: none) of epoch `epoch` (default: the last) over `frames`
    /// frames, as `mneme learn --json` reports `frame_labels`.
    #[pyo3(signature = (frames, epoch = None))]
    fn frame_labels<'py>(&self, py: Python<'py>, frames: usize, epoch: Option<u32>) -> Bound<'py, PyArray1<i64>> {
        let epoch = epoch.unwrap_or(self.inner.epochs.saturating_sub(1));
        numpy::IntoPyArray::into_pyarray(self.inner.frame_labels(epoch, frames), py)
    }

    /// Recognition without insertion of a whole motion `X` (frames x channels, the learner's
    /// units): `{"path", "distances", "node", "primitive"}`.
    #[allow(non_snake_case)]
    fn recognize<'py>(&self, py: Python<'py>, X: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        recognize(py, &self.inner, X)
    }

    /// Early recognition of the first frames of a motion: every primitive ranked by the
    /// length-normalised forward log-likelihood so far, best first
    /// (`[{"primitive", "score", "probability"}, ...]`).
    #[allow(non_snake_case)]
    fn early_recognize<'py>(&self, py: Python<'py>, X_partial: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        early_recognize(py, &self.inner, X_partial)
    }

    /// Generates `n` primitives of motion from primitive `start` along the motion graph (most
    /// probable successors, or sampled with `seed`), blended over `blend` s at the junctions.
    /// Returns (frames x channels in the learner's units, the primitive of each frame).
    #[pyo3(signature = (start, n, *, sample = false, seed = 0, blend = 0.2))]
    fn generate<'py>(
        &self,
        py: Python<'py>,
        start: u64,
        n: usize,
        sample: bool,
        seed: u64,
        blend: f64,
    ) -> PyResult<FramesAndLabels<'py>> {
        generate(py, &self.inner, start, n, sample, seed, blend)
    }

    /// Early prediction from the first frames of a motion (`X_partial`, frames x channels): the
    /// primitives ranked by the length-normalised forward log-likelihood plus the log prior
    /// (`prior="graph"`: the motion graph given `previous`; `"uniform"`), the predicted continuation
    /// (`horizon` seconds, or the best primitive's expected remainder; its first frame is the last
    /// observed one), the primitives likely to follow, the expected remaining time and the
    /// confidence. The same computation as `mneme predict`.
    #[pyo3(signature = (X_partial, *, previous = None, prior = "graph", horizon = None))]
    #[allow(non_snake_case)]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        X_partial: &Bound<'py, PyAny>,
        previous: Option<u64>,
        prior: &str,
        horizon: Option<f64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        predict(py, &self.inner, X_partial, previous, prior, horizon)
    }

    /// A `networkx.DiGraph` of the motion graph (`which="graph"`: a node per primitive, edges with
    /// `count` and `probability`) or of the tree (`which="tree"`: parent -> child, node attributes
    /// as in `tree()`). Needs networkx installed.
    #[pyo3(signature = (which = "graph"))]
    fn to_networkx<'py>(&self, py: Python<'py>, which: &str) -> PyResult<Bound<'py, PyAny>> {
        let nx = py.import("networkx").map_err(|_| {
            pyo3::exceptions::PyImportError::new_err("to_networkx needs networkx (pip install networkx)")
        })?;
        let g = nx.getattr("DiGraph")?.call0()?;
        match which {
            "graph" => {
                let summary = self.inner.graph_summary();
                for p in &summary.primitives {
                    let attrs = PyDict::new(py);
                    if let Some(n) = self.inner.node_summary(*p) {
                        attrs.set_item("exemplars", n.subtree_exemplars)?;
                        attrs.set_item("depth", n.depth)?;
                    }
                    g.call_method("add_node", (*p,), Some(&attrs))?;
                }
                for e in &summary.edges {
                    let attrs = PyDict::new(py);
                    attrs.set_item("count", e.count)?;
                    attrs.set_item("probability", e.probability)?;
                    g.call_method("add_edge", (e.from, e.to), Some(&attrs))?;
                }
            }
            "tree" => {
                for n in self.inner.tree_summary() {
                    let v = serde_json::to_value(&n).map_err(value_error)?;
                    let attrs = to_python(py, &v)?;
                    let attrs = attrs.cast::<PyDict>()?;
                    g.call_method("add_node", (n.id,), Some(attrs))?;
                    if let Some(parent) = n.parent {
                        g.call_method1("add_edge", (parent, n.id))?;
                    }
                }
            }
            other => return Err(PyValueError::new_err(format!("which must be 'graph' or 'tree', got {other:?}"))),
        }
        Ok(g)
    }

    /// The memory as the JSON of `mneme learn --memory-out` (exact round trip).
    fn to_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.inner).map_err(value_error)
    }

    /// A memory from [`Memory::to_json`]'s output.
    #[staticmethod]
    fn from_json(text: &str) -> PyResult<Self> {
        Ok(Self { inner: serde_json::from_str(text).map_err(value_error)? })
    }

    fn __eq__(&self, other: &Memory) -> PyResult<bool> {
        Ok(self.to_json()? == other.to_json()?)
    }

    fn __repr__(&self) -> String {
        format!(
            "Memory({} channels at {} Hz: {} primitives, {} nodes, {} exemplars, {} graph edges, {} epochs)",
            self.inner.dim,
            self.inner.config.rate,
            self.inner.tree.primitives().len(),
            self.inner.tree.nodes().len(),
            self.inner.tree.exemplars().len(),
            self.inner.graph.edges().len(),
            self.inner.epochs
        )
    }
}
