//! MCAP files from Python: pose recordings as numpy arrays (read and write), and a listing of any
//! mneme MCAP file (channels, counts, damage) in the spirit of `mcap info`.

use std::path::PathBuf;

use mneme_mcap::{GroundTruth, McapWriter, PoseRecording, WriterOptions, read_mcap};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::convert::{array1, array2, matrix, os_error, value_error, vector};
use crate::kinematics::{Robot, pose_to, poses_from};

fn model_of(robot: Option<&Robot>) -> PyResult<std::borrow::Cow<'_, mneme_kinematics::Model>> {
    Ok(match robot {
        Some(r) => std::borrow::Cow::Borrowed(&r.model),
        None => {
            std::borrow::Cow::Owned(mneme_kinematics::bundled_humanoid().map_err(crate::kinematics::kinematics_error)?)
        }
    })
}

/// `(offset, what)` of every problem reading worked around.
fn damage_list<'py>(py: Python<'py>, contents: &mneme_mcap::McapContents) -> PyResult<Bound<'py, PyList>> {
    let damage = PyList::empty(py);
    for d in &contents.damage {
        damage.append((d.offset, d.what.clone()))?;
    }
    Ok(damage)
}

fn read_contents(path: &PathBuf) -> PyResult<mneme_mcap::McapContents> {
    let bytes = std::fs::read(path).map_err(|e| os_error(format!("{}: {e}", path.display())))?;
    read_mcap(&bytes).map_err(|e| PyValueError::new_err(format!("{}: {e}", path.display())))
}

/// Reads the pose recording of an MCAP file (for `robot`, the bundled humanoid by default):
/// a dict of `times` (T,), `poses` (T, pose_size), `rate`, `source`, `skipped` (unusable pose
/// messages), `truth` (None, or `names` and `segments` as (N, 3) start/end/label rows) and
/// `damage` (what was wrong with the file and worked around).
#[pyfunction]
#[pyo3(signature = (path, robot = None))]
pub fn read_recording_raw<'py>(py: Python<'py>, path: PathBuf, robot: Option<&Robot>) -> PyResult<Bound<'py, PyDict>> {
    let model = model_of(robot)?;
    let contents = read_contents(&path)?;
    let rec = mneme_mcap::read_recording(&contents, &model)
        .map_err(|e| PyValueError::new_err(format!("{}: {e}", path.display())))?;
    let width = 7 + model.num_values;
    let mut flat = Vec::with_capacity(rec.poses.len() * width);
    for p in &rec.poses {
        pose_to(p, &mut flat);
    }
    let out = PyDict::new(py);
    out.set_item("times", array1(py, rec.times.clone()))?;
    out.set_item("poses", array2(py, flat, rec.poses.len(), width)?)?;
    out.set_item("rate", rec.rate)?;
    out.set_item("source", rec.source.clone())?;
    out.set_item("skipped", rec.skipped)?;
    match &rec.truth {
        Some(t) => {
            let d = PyDict::new(py);
            d.set_item("names", t.names.clone())?;
            let rows: Vec<f64> = t.segments.iter().flat_map(|&(s, e, l)| [s as f64, e as f64, l as f64]).collect();
            let seg = array2(py, rows, t.segments.len(), 3)?.call_method1("astype", ("int64",))?;
            d.set_item("segments", seg)?;
            out.set_item("truth", d)?;
        }
        None => out.set_item("truth", py.None())?,
    }
    out.set_item("damage", damage_list(py, &contents)?)?;
    Ok(out)
}

/// Writes a pose recording (what `mneme record` writes: poses, link transforms and the robot
/// description for Foxglove, ground truth, optionally virtual markers) to `path`.
#[pyfunction]
#[pyo3(signature = (path, poses, *, times = None, rate = None, truth = None, robot = None, markers = false, source = "python"))]
#[allow(clippy::too_many_arguments)]
pub fn write_recording(
    py: Python<'_>,
    path: PathBuf,
    poses: &Bound<'_, PyAny>,
    times: Option<&Bound<'_, PyAny>>,
    rate: Option<f64>,
    truth: Option<&Bound<'_, PyDict>>,
    robot: Option<&Robot>,
    markers: bool,
    source: &str,
) -> PyResult<()> {
    let model = model_of(robot)?;
    let poses = poses_from(&model, poses, "poses")?;
    if poses.len() < 2 {
        return Err(PyValueError::new_err("a recording needs at least two poses"));
    }
    let times = match (times, rate) {
        (Some(t), _) => vector(t, "times", Some(poses.len()))?,
        (None, Some(r)) if r.is_finite() && r > 0.0 => (0..poses.len()).map(|i| i as f64 / r).collect(),
        _ => return Err(PyValueError::new_err("give times= or a positive rate=")),
    };
    if times.iter().any(|t| !t.is_finite() || *t < 0.0)
        || times.windows(2).any(|w| w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater))
    {
        return Err(PyValueError::new_err("times must be finite, non-negative and strictly increasing"));
    }
    let rate = match rate {
        Some(r) => r,
        None => {
            let mut dt: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
            dt.sort_by(f64::total_cmp);
            1.0 / dt[dt.len() / 2]
        }
    };
    let truth = match truth {
        None => None,
        Some(d) => {
            let names: Vec<String> =
                d.get_item("names")?.ok_or_else(|| PyValueError::new_err("truth needs 'names'"))?.extract()?;
            let seg = d.get_item("segments")?.ok_or_else(|| PyValueError::new_err("truth needs 'segments'"))?;
            let m = matrix(&seg, "truth['segments']", Some(3))?;
            let mut segments = Vec::new();
            for i in 0..m.rows {
                let r = m.row(i);
                let (s, e, l) = (r[0] as usize, r[1] as usize, r[2] as usize);
                if !(s < e && e <= poses.len() && l < names.len()) {
                    return Err(PyValueError::new_err(format!("truth segment {i} ({s}, {e}, {l}) is out of range")));
                }
                segments.push((s, e, l));
            }
            Some(GroundTruth { names, segments })
        }
    };
    let recording = PoseRecording { rate, times, poses, truth, source: source.to_string(), skipped: 0 };
    let model = model.into_owned();
    py.detach(move || -> Result<(), String> {
        let file = std::fs::File::create(&path).map_err(|e| format!("io:{}: {e}", path.display()))?;
        let mut w =
            McapWriter::new(std::io::BufWriter::new(file), WriterOptions::default()).map_err(|e| e.to_string())?;
        let set = if markers {
            Some(mneme_kinematics::MarkerSet::from_collision_geometry(&model).map_err(|e| e.to_string())?)
        } else {
            None
        };
        mneme_mcap::write_recording(&mut w, &model, &recording, set.as_ref()).map_err(|e| e.to_string())?;
        use std::io::Write;
        w.finish().map_err(|e| e.to_string())?.flush().map_err(|e| format!("io:{}: {e}", path.display()))?;
        Ok(())
    })
    .map_err(|e| match e.strip_prefix("io:") {
        Some(m) => os_error(m),
        None => value_error(e),
    })
}

/// What an MCAP file holds: `channels` (topic, schema, encoding, count), `time_range` (ns) and
/// `damage`, plus `indexed` and `complete` flags.
#[pyfunction]
pub fn inspect<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let contents = read_contents(&path)?;
    let counts = contents.counts();
    let out = PyDict::new(py);
    let channels = PyList::empty(py);
    for (id, c) in &contents.channels {
        let d = PyDict::new(py);
        d.set_item("topic", c.topic.clone())?;
        d.set_item("schema", c.schema_name.clone())?;
        d.set_item("encoding", c.message_encoding.clone())?;
        d.set_item("count", counts.get(id).copied().unwrap_or(0))?;
        channels.append(d)?;
    }
    out.set_item("channels", channels)?;
    out.set_item("time_range", contents.time_range())?;
    out.set_item("indexed", contents.indexed)?;
    out.set_item("complete", contents.complete)?;
    out.set_item("profile", contents.profile.clone())?;
    out.set_item("damage", damage_list(py, &contents)?)?;
    Ok(out)
}

/// Dynamic time warping between two trajectories (frames x channels): the mean Euclidean frame
/// distance along the optimal alignment, within a Sakoe-Chiba `band` (frames) when given; the
/// prediction error `mneme predict` reports.
#[pyfunction]
#[pyo3(signature = (a, b, band = None))]
pub fn dtw(py: Python<'_>, a: &Bound<'_, PyAny>, b: &Bound<'_, PyAny>, band: Option<usize>) -> PyResult<f64> {
    let a = matrix(a, "a", None)?;
    let b = matrix(b, "b", Some(a.cols))?;
    py.detach(|| mneme_eval::dtw(&a.data, &b.data, a.cols, band)).map(|r| r.mean()).map_err(value_error)
}
