//! `mneme.Segmenter`: the on-line Kohlmorgen-Lemm segmenter (or the window change-detector
//! baseline), frame by frame or a whole array at once, with known-primitive scaffolding.

use mneme_segment::{
    KlConfig, KlSegmenter, KnownState, SegmentBoundary, SegmentState, Segmenter as _, WindowChangeConfig,
    WindowChangeDetector,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::convert::{matrix, value_error, vector};
use crate::pyjson::{merge, to_value};

fn state<'py>(py: Python<'py>, s: SegmentState) -> PyResult<Bound<'py, PyAny>> {
    Ok(match s {
        SegmentState::Window(f) => {
            let d = PyDict::new(py);
            d.set_item("window", f)?;
            d.into_any()
        }
        SegmentState::Known(id) => {
            let d = PyDict::new(py);
            d.set_item("known", id)?;
            d.into_any()
        }
        SegmentState::Seen(id) => {
            let d = PyDict::new(py);
            d.set_item("seen", id)?;
            d.into_any()
        }
        SegmentState::Unassigned => py.None().into_bound(py),
    })
}

/// A boundary as the dict `mneme segment --json` writes for it.
fn boundary<'py>(py: Python<'py>, b: &SegmentBoundary, rate: f64) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("frame", b.frame)?;
    d.set_item("time", b.frame as f64 / rate)?;
    d.set_item("decided_at", b.decided_at)?;
    d.set_item("switch_frame", b.switch_frame)?;
    d.set_item("strength", b.strength)?;
    d.set_item("previous", state(py, b.previous)?)?;
    d.set_item("next", state(py, b.next)?)?;
    Ok(d)
}

enum Engine {
    Kl(Box<KlSegmenter>),
    Window(Box<WindowChangeDetector>),
}

impl Engine {
    fn as_dyn(&mut self) -> &mut (dyn mneme_segment::Segmenter + Send) {
        match self {
            Engine::Kl(k) => k.as_mut(),
            Engine::Window(w) => w.as_mut(),
        }
    }
}

/// An on-line segmenter; the channel count is fixed by the first frame (or `dim=`).
#[pyclass(name = "Segmenter", module = "mneme._mneme", unsendable)]
pub struct Segmenter {
    method: String,
    kl: KlConfig,
    window: WindowChangeConfig,
    engine: Option<Engine>,
    known: Vec<KnownState>,
    out: Vec<SegmentBoundary>,
}

impl Segmenter {
    fn engine(&mut self, dim: usize) -> PyResult<&mut Engine> {
        if self.engine.is_none() {
            let engine = match self.method.as_str() {
                "kl" => {
                    let mut k = KlSegmenter::new(dim, self.kl.clone()).map_err(value_error)?;
                    if !self.known.is_empty() {
                        k.set_known_states(self.known.clone()).map_err(value_error)?;
                    }
                    Engine::Kl(Box::new(k))
                }
                _ => {
                    Engine::Window(Box::new(WindowChangeDetector::new(dim, self.window.clone()).map_err(value_error)?))
                }
            };
            self.engine = Some(engine);
        }
        Ok(self.engine.as_mut().expect("engine"))
    }

    fn drain<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let rate = if self.method == "kl" { self.kl.rate } else { self.window.rate };
        let list = PyList::empty(py);
        for b in self.out.drain(..) {
            list.append(boundary(py, &b, rate)?)?;
        }
        Ok(list)
    }
}

#[pymethods]
impl Segmenter {
    /// `method` is `"kl"` (Kohlmorgen-Lemm, default) or `"window"` (the baseline). Other keyword
    /// arguments set the method's parameters by name (`rate`, `window`, `embedding`, `delay`,
    /// `history`, `commit`, `warmup`, `sigma`, `switch_cost`, ...; see `KlConfig` and
    /// `WindowChangeConfig`); unknown names are errors.
    #[new]
    #[pyo3(signature = (method = "kl", dim = None, **params))]
    fn new(method: &str, dim: Option<usize>, params: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        if !matches!(method, "kl" | "window") {
            return Err(PyValueError::new_err(format!("method must be 'kl' or 'window', got {method:?}")));
        }
        let overrides = match params {
            Some(p) => to_value(p.as_any())?,
            None => serde_json::Value::Object(Default::default()),
        };
        let rate = overrides.get("rate").and_then(|v| v.as_f64()).unwrap_or(60.0);
        let mut kl = serde_json::to_value(KlConfig::at_rate(rate)).map_err(value_error)?;
        let mut window =
            serde_json::to_value(WindowChangeConfig { rate, ..Default::default() }).map_err(value_error)?;
        if method == "kl" {
            merge(&mut kl, overrides);
        } else {
            merge(&mut window, overrides);
        }
        let kl: KlConfig =
            serde_json::from_value(kl).map_err(|e| PyValueError::new_err(format!("segmenter parameters: {e}")))?;
        let window: WindowChangeConfig =
            serde_json::from_value(window).map_err(|e| PyValueError::new_err(format!("segmenter parameters: {e}")))?;
        let mut s = Self { method: method.to_string(), kl, window, engine: None, known: Vec::new(), out: Vec::new() };
        if let Some(d) = dim {
            s.engine(d)?;
        }
        Ok(s)
    }

    /// Feeds one frame; returns the boundaries that became final (dicts as in `mneme segment`).
    /// A bad frame raises ValueError and leaves the segmenter as it was.
    fn push<'py>(&mut self, py: Python<'py>, frame: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyList>> {
        let f = vector(frame, "frame", None)?;
        let mut out = std::mem::take(&mut self.out);
        let r = self.engine(f.len())?.as_dyn().push(&f, &mut out);
        self.out = out;
        r.map_err(value_error)?;
        self.drain(py)
    }

    /// Feeds every row of `X` (frames x channels), the GIL released; returns the boundaries that
    /// became final. Stops at the first bad row with a ValueError naming it (earlier rows are kept).
    #[allow(non_snake_case)]
    fn push_many<'py>(&mut self, py: Python<'py>, X: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyList>> {
        let dim = match &self.engine {
            Some(Engine::Kl(k)) => Some(k.dim()),
            Some(Engine::Window(w)) => Some(w.dim()),
            None => None,
        };
        let x = matrix(X, "X", dim)?;
        if x.rows == 0 {
            return self.drain(py);
        }
        let mut out = std::mem::take(&mut self.out);
        let engine = self.engine(x.cols)?;
        let seg = engine.as_dyn();
        let r = py.detach(|| {
            for i in 0..x.rows {
                seg.push(x.row(i), &mut out).map_err(|e| format!("row {i}: {e}"))?;
            }
            Ok::<(), String>(())
        });
        self.out = out;
        r.map_err(PyValueError::new_err)?;
        self.drain(py)
    }

    /// Ends the stream: returns the remaining boundaries; the next frame starts a new stream
    /// (calibration and known states are kept).
    fn flush<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let mut out = std::mem::take(&mut self.out);
        if let Some(e) = &mut self.engine {
            e.as_dyn().flush(&mut out);
        }
        self.out = out;
        self.drain(py)
    }

    /// Scaffolds the segmenter with known primitives: `known` maps an id to an array of example
    /// frames (L x channels); `weights`, when given, maps ids to per-channel activity weights
    /// (otherwise computed from the frames). Replaces any earlier set; allowed mid-stream.
    #[pyo3(signature = (known, weights = None))]
    fn set_known(&mut self, known: &Bound<'_, PyDict>, weights: Option<&Bound<'_, PyDict>>) -> PyResult<()> {
        if self.method != "kl" {
            return Err(PyValueError::new_err("known states need the 'kl' method"));
        }
        let mut states = Vec::new();
        for (id, frames) in known.iter() {
            let id: u64 = id.extract()?;
            let m = matrix(&frames, &format!("known[{id}]"), None)?;
            let mut state = KnownState::new(id, (0..m.rows).map(|i| m.row(i).to_vec()).collect());
            if let Some(w) = weights.map(|w| w.get_item(id)).transpose()?.flatten() {
                state.weights = Some(vector(&w, &format!("weights[{id}]"), Some(m.cols))?);
            }
            states.push(state);
        }
        if let Some(Engine::Kl(k)) = &mut self.engine {
            k.set_known_states(states.clone()).map_err(value_error)?;
        }
        self.known = states;
        Ok(())
    }

    /// Frames accepted in the current stream.
    #[getter]
    fn frames(&self) -> usize {
        match &self.engine {
            Some(Engine::Kl(k)) => k.frames(),
            Some(Engine::Window(w)) => w.frames(),
            None => 0,
        }
    }

    /// The calibration (`sigma`, `switch_cost`, standardiser) once the warm-up is over, else None.
    #[getter]
    fn calibration<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        match &self.engine {
            Some(Engine::Kl(k)) => match k.calibration() {
                Some(c) => crate::pyjson::to_python(py, &serde_json::to_value(c).map_err(value_error)?),
                None => Ok(py.None().into_bound(py)),
            },
            _ => Ok(py.None().into_bound(py)),
        }
    }

    /// The effective parameters (after defaults) as a dict.
    #[getter]
    fn params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let v = if self.method == "kl" { serde_json::to_value(&self.kl) } else { serde_json::to_value(&self.window) };
        crate::pyjson::to_python(py, &v.map_err(value_error)?)
    }
}
