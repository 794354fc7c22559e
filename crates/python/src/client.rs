//! `mneme.Client`: a client of a running `mnemed` over iceoryx2 shared memory: publishes poses or
//! markers, receives learner events, asks for status, snapshots, queries and generated motion.

use std::time::Duration;

use mneme_bus::iceoryx2::port::subscriber::Subscriber;
use mneme_bus::iceoryx2::prelude::*;
use mneme_bus::{
    BUS_VERSION, EventFrame, MAX_POSE_VALUES, MarkerFrame, PoseFrame, QueryRequest, ServiceNames, control, query,
    query_status,
};
use pyo3::exceptions::{PyConnectionError, PyTimeoutError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::convert::{matrix, value_error, vector};
use crate::pyjson::to_python;

fn bus_error(e: mneme_bus::BusError) -> PyErr {
    let msg = e.to_string();
    if msg.contains("no reply") { PyTimeoutError::new_err(msg) } else { PyConnectionError::new_err(msg) }
}

fn wall_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

fn event<'py>(py: Python<'py>, e: &EventFrame) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("kind", mneme_bus::event_kind_name(e.kind))?;
    d.set_item("epoch", e.epoch)?;
    d.set_item("frame", e.frame)?;
    d.set_item("timestamp_ns", e.timestamp_ns)?;
    d.set_item("primitive", e.primitive)?;
    d.set_item("a", e.a)?;
    d.set_item("b", e.b)?;
    d.set_item("value", e.value)?;
    Ok(d)
}

/// A connection to the daemon's services under `prefix`. Events published after the client was
/// made are buffered (up to the events service's buffer) until read.
#[pyclass(name = "Client", module = "mneme._mneme", unsendable, subclass)]
pub struct Client {
    prefix: String,
    input: mneme_bus::InputPublisher,
    events: Subscriber<ipc::Service, EventFrame, ()>,
    sequence: u64,
    marker_sequence: u64,
    _node: mneme_bus::iceoryx2::node::Node<ipc::Service>,
}

#[pymethods]
impl Client {
    /// Connects to the services under `prefix` (they are created if the daemon is not up yet).
    #[new]
    #[pyo3(signature = (prefix = "mneme"))]
    fn new(prefix: &str) -> PyResult<Self> {
        let node = mneme_bus::node(false).map_err(bus_error)?;
        let names = ServiceNames::new(prefix);
        let input = mneme_bus::InputPublisher::new(&node, &names).map_err(bus_error)?;
        // Lets a running daemon attach before the first frame (see `mneme_bus::CONNECT_SETTLE`),
        // here rather than in the first publish, whose frame would carry the wait as latency.
        input.settle();
        let event_service = mneme_bus::event_service(&node, &names).map_err(bus_error)?;
        let events = event_service
            .subscriber_builder()
            .buffer_size(mneme_bus::SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| bus_error(mneme_bus::BusError::ipc(e)))?;
        Ok(Self { prefix: prefix.to_string(), input, events, sequence: 0, marker_sequence: 0, _node: node })
    }

    /// The service prefix.
    #[getter]
    fn prefix(&self) -> String {
        self.prefix.clone()
    }

    /// Whether a daemon (or any subscriber) listens on the poses service.
    #[getter]
    fn connected(&self) -> bool {
        self.input.pose_subscribers() > 0
    }

    /// Publishes one pose (root position 3, quaternion w,x,y,z 4, joint values; see `Robot`).
    /// `timestamp_ns` defaults to the wall clock and `sequence` to one more than the last frame's.
    /// Blocks while the daemon's buffer is full (lossless).
    #[pyo3(signature = (pose, *, timestamp_ns = None, sequence = None, subject = 0))]
    fn publish(
        &mut self,
        pose: &Bound<'_, PyAny>,
        timestamp_ns: Option<u64>,
        sequence: Option<u64>,
        subject: u32,
    ) -> PyResult<u64> {
        let v = vector(pose, "pose", None)?;
        if v.len() < 7 || v.len() > MAX_POSE_VALUES {
            return Err(PyValueError::new_err(format!(
                "a pose frame holds 7..={MAX_POSE_VALUES} values, got {}",
                v.len()
            )));
        }
        let seq = sequence.unwrap_or(self.sequence);
        let mut frame = PoseFrame {
            sequence: seq,
            timestamp_ns: timestamp_ns.unwrap_or_else(wall_ns),
            subject,
            len: v.len() as u32,
            ..PoseFrame::default()
        };
        frame.values[..v.len()].copy_from_slice(&v);
        self.input.send_pose(frame).map_err(bus_error)?;
        self.sequence = seq + 1;
        Ok(seq)
    }

    /// Publishes every row of `poses` (frames x values) with timestamps `start_ns + i / rate`
    /// (start: the wall clock), paced at `rate` Hz unless `realtime=False`. Returns frames sent.
    #[pyo3(signature = (poses, rate, *, realtime = true, start_ns = None, subject = 0))]
    fn publish_many(
        &mut self,
        py: Python<'_>,
        poses: &Bound<'_, PyAny>,
        rate: f64,
        realtime: bool,
        start_ns: Option<u64>,
        subject: u32,
    ) -> PyResult<usize> {
        if !(rate.is_finite() && rate > 0.0) {
            return Err(PyValueError::new_err(format!("rate must be positive, got {rate}")));
        }
        let m = matrix(poses, "poses", None)?;
        if m.cols < 7 || m.cols > MAX_POSE_VALUES {
            return Err(PyValueError::new_err(format!(
                "a pose frame holds 7..={MAX_POSE_VALUES} values, got {}",
                m.cols
            )));
        }
        let start = start_ns.unwrap_or_else(wall_ns);
        let began = std::time::Instant::now();
        for i in 0..m.rows {
            if realtime {
                let due = Duration::from_secs_f64(i as f64 / rate);
                if let Some(wait) = due.checked_sub(began.elapsed()) {
                    std::thread::sleep(wait);
                }
            }
            if i % 256 == 0 {
                py.check_signals()?;
            }
            let mut frame = PoseFrame {
                sequence: self.sequence,
                timestamp_ns: start + (i as f64 * 1e9 / rate) as u64,
                subject,
                len: m.cols as u32,
                ..PoseFrame::default()
            };
            frame.values[..m.cols].copy_from_slice(m.row(i));
            self.input.send_pose(frame).map_err(bus_error)?;
            self.sequence += 1;
        }
        Ok(m.rows)
    }

    /// Publishes one marker frame ((n_markers, 3) positions; `valid` flags, all valid by default).
    #[pyo3(signature = (positions, *, valid = None, timestamp_ns = None, subject = 0))]
    fn publish_markers(
        &mut self,
        positions: &Bound<'_, PyAny>,
        valid: Option<Vec<bool>>,
        timestamp_ns: Option<u64>,
        subject: u32,
    ) -> PyResult<u64> {
        let m = matrix(positions, "positions", Some(3))?;
        let points: Vec<[f64; 3]> = (0..m.rows).map(|i| [m.row(i)[0], m.row(i)[1], m.row(i)[2]]).collect();
        let valid = valid.unwrap_or_else(|| vec![true; m.rows]);
        let frame =
            MarkerFrame::new(self.marker_sequence, timestamp_ns.unwrap_or_else(wall_ns), subject, &points, &valid)
                .map_err(value_error)?;
        self.input.send_markers(frame).map_err(bus_error)?;
        self.marker_sequence += 1;
        Ok(self.marker_sequence - 1)
    }

    /// Events received so far (dicts: kind, epoch, frame, timestamp_ns, primitive, a, b, value),
    /// waiting up to `timeout` seconds for the first one when none is there.
    #[pyo3(signature = (timeout = 0.0))]
    fn receive_events<'py>(&self, py: Python<'py>, timeout: f64) -> PyResult<Bound<'py, PyList>> {
        let list = PyList::empty(py);
        let began = std::time::Instant::now();
        loop {
            while let Some(sample) = self.events.receive().map_err(|e| bus_error(mneme_bus::BusError::ipc(e)))? {
                list.append(event(py, &sample)?)?;
            }
            if !list.is_empty() || began.elapsed().as_secs_f64() >= timeout {
                return Ok(list);
            }
            py.check_signals()?;
            py.detach(|| std::thread::sleep(Duration::from_millis(1)));
        }
    }

    /// The daemon's status (the document of `mneme status --json`).
    #[pyo3(signature = (timeout = 5.0))]
    fn status<'py>(&self, py: Python<'py>, timeout: f64) -> PyResult<Bound<'py, PyAny>> {
        let prefix = self.prefix.clone();
        let s = py
            .detach(move || mneme_bus::request_status(&prefix, control::STATUS, Duration::from_secs_f64(timeout)))
            .map_err(bus_error)?;
        to_python(py, &s.to_json())
    }

    /// Asks the daemon to write a snapshot now and waits (up to `timeout` s) until it is on disk;
    /// returns the status after it.
    #[pyo3(signature = (timeout = 30.0))]
    fn snapshot<'py>(&self, py: Python<'py>, timeout: f64) -> PyResult<Bound<'py, PyAny>> {
        let prefix = self.prefix.clone();
        let budget = Duration::from_secs_f64(timeout);
        let s = py
            .detach(move || -> mneme_bus::Result<mneme_bus::StatusReply> {
                let began = std::time::Instant::now();
                let asked = mneme_bus::request_status(&prefix, control::SNAPSHOT, budget)?;
                // The reply comes when the request is queued; the learner thread writes the file.
                loop {
                    let left = budget.saturating_sub(began.elapsed());
                    let now =
                        mneme_bus::request_status(&prefix, control::STATUS, left.max(Duration::from_millis(100)))?;
                    if now.snapshots > asked.snapshots {
                        return Ok(now);
                    }
                    if began.elapsed() >= budget {
                        return Err(mneme_bus::BusError::Ipc(format!(
                            "no reply: no snapshot written within {budget:?}"
                        )));
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            })
            .map_err(bus_error)?;
        to_python(py, &s.to_json())
    }

    /// Asks the daemon about `what`: `"tree"`, `"graph"` or `"primitive"` (with `id`); returns the
    /// parsed JSON answer.
    #[pyo3(signature = (what, id = 0, timeout = 5.0))]
    fn query<'py>(&self, py: Python<'py>, what: &str, id: u64, timeout: f64) -> PyResult<Bound<'py, PyAny>> {
        let kind = match what {
            "tree" => query::TREE,
            "graph" => query::GRAPH,
            "primitive" => query::PRIMITIVE,
            other => {
                return Err(PyValueError::new_err(format!(
                    "query takes 'tree', 'graph' or 'primitive', got {other:?}"
                )));
            }
        };
        let prefix = self.prefix.clone();
        let request = QueryRequest { version: BUS_VERSION, reserved: 0, kind, id };
        let reply = py
            .detach(move || mneme_bus::request_query(&prefix, request, Duration::from_secs_f64(timeout)))
            .map_err(bus_error)?;
        let text = reply.text();
        match reply.status {
            query_status::OK => {
                let v: serde_json::Value = serde_json::from_str(&text).map_err(value_error)?;
                to_python(py, &v)
            }
            query_status::UNKNOWN_ID => Err(pyo3::exceptions::PyKeyError::new_err(text)),
            query_status::TRUNCATED => Err(PyValueError::new_err("the answer did not fit the reply")),
            _ => Err(PyValueError::new_err(text)),
        }
    }

    fn __repr__(&self) -> String {
        format!("Client(prefix={:?}, connected={})", self.prefix, self.connected())
    }
}
