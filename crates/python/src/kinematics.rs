//! `mneme.Robot` (a URDF kinematic tree: forward kinematics, marker IK, features) and
//! `mneme.load_deepmimic` (clips as numpy arrays). A pose is a 1-D array: root position (3), root
//! orientation as a unit quaternion (w, x, y, z), then the model's joint values, the same layout as
//! the daemon's pose frames and `Clip.poses` rows.

use std::path::PathBuf;

use mneme_kinematics::nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion};
use mneme_kinematics::{
    BUNDLED_HUMANOID_URDF, Clip, FeatureExtractor, FeatureSpec, IkConfig, IkSolver, KinematicsError, LoadOptions,
    MarkerSet, Model, Pose,
};
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::convert::{array1, array2, array3, matrix, os_error, value_error, vector};

/// A kinematics error as the right Python exception (files: OSError; the rest: ValueError).
pub fn kinematics_error(e: KinematicsError) -> PyErr {
    match e {
        KinematicsError::Io { .. } => os_error(e),
        other => value_error(other),
    }
}

/// The pose in a flat `7 + num_values` vector (quaternion normalised; values checked).
pub fn pose_from(model: &Model, v: &[f64]) -> PyResult<Pose> {
    let mut pose = Pose::rest(model);
    fill_pose(model, v, &mut pose)?;
    Ok(pose)
}

/// [`pose_from`] into an existing pose of the model's size (no allocation).
fn fill_pose(model: &Model, v: &[f64], pose: &mut Pose) -> PyResult<()> {
    let n = 7 + model.num_values;
    if v.len() != n {
        return Err(PyValueError::new_err(format!(
            "a pose of {} has {n} values (root position 3, quaternion w,x,y,z 4, joints {}), got {}",
            model.name,
            model.num_values,
            v.len()
        )));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(PyValueError::new_err(format!("pose value {i} is not finite ({})", v[i])));
    }
    let q = Quaternion::new(v[3], v[4], v[5], v[6]);
    if q.norm() < 1e-9 {
        return Err(PyValueError::new_err("the root quaternion is zero"));
    }
    pose.root = Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), UnitQuaternion::from_quaternion(q));
    pose.values.clear();
    pose.values.extend_from_slice(&v[7..]);
    pose.validate(model).map_err(kinematics_error)
}

/// `pose` flattened (see the module docs).
pub fn pose_to(pose: &Pose, out: &mut Vec<f64>) {
    let t = pose.root.translation.vector;
    let q = pose.root.rotation;
    out.extend_from_slice(&[t.x, t.y, t.z, q.w, q.i, q.j, q.k]);
    out.extend_from_slice(&pose.values);
}

/// Poses from a (T, 7 + num_values) array.
pub fn poses_from(model: &Model, x: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<Pose>> {
    let m = matrix(x, what, Some(7 + model.num_values))?;
    (0..m.rows)
        .map(|i| pose_from(model, m.row(i)).map_err(|e| PyValueError::new_err(format!("{what} row {i}: {e}"))))
        .collect()
}

fn isometry_matrix(iso: &Isometry3<f64>, out: &mut [f64]) {
    let h = iso.to_homogeneous();
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = h[(r, c)];
        }
    }
}

/// A robot loaded from URDF.
#[pyclass(name = "Robot", module = "mneme._mneme", frozen)]
pub struct Robot {
    pub(crate) model: Model,
    /// Default virtual markers (None when no link has collision geometry to put them on).
    markers: Option<MarkerSet>,
    features: FeatureSpec,
    link_names: Vec<String>,
    /// Link names as a Python tuple (keys of `fk`'s dict).
    names: Py<pyo3::types::PyTuple>,
    /// Pose and link poses reused by every FK call.
    scratch: std::sync::Mutex<(Pose, Vec<Isometry3<f64>>)>,
}

impl Robot {
    pub(crate) fn from_model(model: Model) -> PyResult<Self> {
        let markers = MarkerSet::from_collision_geometry(&model).ok();
        let features = FeatureSpec::heading_invariant(&model);
        let link_names = model.links.iter().map(|l| l.name.clone()).collect();
        let scratch = std::sync::Mutex::new((Pose::rest(&model), vec![Isometry3::identity(); model.links.len()]));
        let names = Python::attach(|py| pyo3::types::PyTuple::new(py, &link_names).map(|t| t.unbind()))?;
        Ok(Self { model, markers, features, link_names, names, scratch })
    }

    fn marker_set(&self) -> PyResult<&MarkerSet> {
        self.markers.as_ref().ok_or_else(|| {
            PyValueError::new_err(format!("{}: no link has collision geometry to place markers on", self.model.name))
        })
    }

    fn fk_into(&self, pose: &Bound<'_, PyAny>, out: &mut [f64]) -> PyResult<()> {
        let mut guard = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        let (scratch_pose, links) = &mut *guard;
        // A contiguous float64 vector is read in place; anything else is converted first.
        match pose.cast::<PyArray1<f64>>() {
            Ok(a) if a.is_c_contiguous() => {
                // SAFETY: the GIL is held and no Python code runs while the slice lives; it is
                // copied into the scratch pose before anything is written anywhere. (rust-numpy's
                // borrow tracking would cost as much as the FK itself here.)
                let v = unsafe { a.as_slice() }.map_err(value_error)?;
                fill_pose(&self.model, v, scratch_pose)?;
            }
            _ => fill_pose(&self.model, &vector(pose, "pose", None)?, scratch_pose)?,
        }
        self.model.forward_kinematics(scratch_pose, links).map_err(kinematics_error)?;
        for (l, o) in links.iter().zip(out.chunks_exact_mut(16)) {
            isometry_matrix(l, o);
        }
        Ok(())
    }
}

#[pymethods]
impl Robot {
    /// Loads a URDF file. `scale` multiplies every length and `up` names the world up axis
    /// (`"x"`, `"y"`, `"z"`); both default to the URDF's own units and Z up, except for the bundled
    /// DeepMimic humanoid (the file `fixtures/humanoid.urdf`, recognised by its content), which
    /// defaults to its conventions (scale 0.25 to metres, Y up) so that DeepMimic clips fit it.
    #[staticmethod]
    #[pyo3(signature = (path, scale = None, up = None))]
    fn from_urdf(path: PathBuf, scale: Option<f64>, up: Option<&str>) -> PyResult<Self> {
        let bytes = std::fs::read(&path).map_err(|e| os_error(format!("{}: {e}", path.display())))?;
        let text = String::from_utf8_lossy(&bytes);
        let is_humanoid = text.trim_end_matches(['\0', '\n', '\r', ' ']).trim()
            == BUNDLED_HUMANOID_URDF.trim_end_matches(['\0', '\n', '\r', ' ']).trim();
        let defaults = if is_humanoid { LoadOptions::deepmimic_humanoid() } else { LoadOptions::default() };
        let up = match up {
            None => defaults.up,
            Some("x") => mneme_kinematics::nalgebra::Vector3::x(),
            Some("y") => mneme_kinematics::nalgebra::Vector3::y(),
            Some("z") => mneme_kinematics::nalgebra::Vector3::z(),
            Some(other) => return Err(PyValueError::new_err(format!("up must be 'x', 'y' or 'z', got {other:?}"))),
        };
        let scale = scale.unwrap_or(defaults.scale);
        if !(scale.is_finite() && scale > 0.0) {
            return Err(PyValueError::new_err(format!("scale must be positive, got {scale}")));
        }
        let model = Model::from_urdf_str(&text, LoadOptions { scale, up })
            .map_err(|e| PyValueError::new_err(format!("{}: {e}", path.display())))?;
        Self::from_model(model)
    }

    /// The bundled DeepMimic humanoid (pybullet's `humanoid.urdf`, in metres, Y up).
    #[staticmethod]
    fn humanoid() -> PyResult<Self> {
        Self::from_model(mneme_kinematics::bundled_humanoid().map_err(kinematics_error)?)
    }

    /// Robot name from the URDF.
    #[getter]
    fn name(&self) -> String {
        self.model.name.clone()
    }

    /// Link names; index 0 is the root link.
    #[getter]
    fn link_names(&self) -> Vec<String> {
        self.link_names.clone()
    }

    /// Names of the moving joints, in pose order.
    #[getter]
    fn joint_names(&self) -> Vec<String> {
        self.model.moving_joints().map(|(_, j)| j.name.clone()).collect()
    }

    /// Values of a pose: 7 (root) + the joints' values.
    #[getter]
    fn pose_size(&self) -> usize {
        7 + self.model.num_values
    }

    /// Names of the pose's values (root_x.. root_qw.. then joint values; spherical joints as
    /// `<joint>_qw`, `_qx`, `_qy`, `_qz`).
    #[getter]
    fn pose_names(&self) -> Vec<String> {
        let mut names: Vec<String> =
            ["root_x", "root_y", "root_z", "root_qw", "root_qx", "root_qy", "root_qz"].map(String::from).to_vec();
        for (_, j) in self.model.moving_joints() {
            match j.kind.num_values() {
                1 => names.push(j.name.clone()),
                4 => names.extend(["qw", "qx", "qy", "qz"].map(|a| format!("{}_{a}", j.name))),
                n => names.extend((0..n).map(|i| format!("{}_{i}", j.name))),
            }
        }
        names
    }

    /// Names of the heading-invariant feature channels [`Robot::features`] returns.
    #[getter]
    fn feature_names(&self) -> Vec<String> {
        self.features.names.clone()
    }

    /// Names of the default virtual markers (on the collision shapes), in IK order.
    #[getter]
    fn marker_names(&self) -> Vec<String> {
        self.markers.as_ref().map_or_else(Vec::new, |s| s.markers.iter().map(|m| m.name.clone()).collect())
    }

    /// Total mass (kg) from the URDF's inertials.
    #[getter]
    fn mass(&self) -> f64 {
        self.model.total_mass()
    }

    /// The rest pose (root at the origin, zero angles).
    fn rest_pose<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let mut v = Vec::new();
        pose_to(&Pose::rest(&self.model), &mut v);
        array1(py, v)
    }

    /// Forward kinematics: a dict from link name to its 4x4 world transform.
    fn fk<'py>(&self, py: Python<'py>, pose: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyDict>> {
        // One (n_links, 4, 4) array; the dict holds a 4x4 view of it per link, built by
        // `dict.update(zip(names, stacked))` so that the views are made in C.
        let stacked = self.fk_array(py, pose, None)?;
        let out = PyDict::new(py);
        let zip = py.import(pyo3::intern!(py, "builtins"))?.getattr(pyo3::intern!(py, "zip"))?;
        out.call_method1(pyo3::intern!(py, "update"), (zip.call1((self.names.bind(py), stacked))?,))?;
        Ok(out)
    }

    /// Forward kinematics into one (n_links, 4, 4) array (`out`, when given, is filled in place and
    /// returned: no allocation per call).
    #[pyo3(signature = (pose, out = None))]
    fn fk_array<'py>(
        &self,
        py: Python<'py>,
        pose: &Bound<'py, PyAny>,
        out: Option<Bound<'py, PyArray3<f64>>>,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let n = self.model.links.len();
        match out {
            Some(out) => {
                if !out.is_c_contiguous() {
                    return Err(PyValueError::new_err("out must be a C-contiguous float64 array"));
                }
                if out.shape() != [n, 4, 4] {
                    return Err(PyValueError::new_err(format!(
                        "out must have shape ({n}, 4, 4), got {:?}",
                        out.shape()
                    )));
                }
                // SAFETY: reading the flags of a live array object.
                let flags = unsafe { (*out.as_array_ptr()).fields.flags };
                if flags & numpy::npyffi::flags::NPY_ARRAY_WRITEABLE == 0 {
                    return Err(PyValueError::new_err("out is read-only"));
                }
                let mut links = [0.0; 16 * 64];
                let buf: &mut [f64] = if n <= 64 { &mut links[..n * 16] } else { &mut vec![0.0; n * 16] };
                self.fk_into(pose, buf)?;
                // SAFETY: the GIL is held, `out` is C-contiguous, writeable and of the checked
                // shape, and no other Rust reference to its data exists during this copy.
                unsafe { out.as_slice_mut() }.map_err(value_error)?.copy_from_slice(buf);
                Ok(out)
            }
            None => {
                let mut buf = vec![0.0; n * 16];
                self.fk_into(pose, &mut buf)?;
                array3(py, buf, (n, 4, 4))
            }
        }
    }

    /// World positions (n_markers, 3) of the default virtual markers at `pose`.
    fn markers<'py>(&self, py: Python<'py>, pose: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let v = vector(pose, "pose", None)?;
        let pose = pose_from(&self.model, &v)?;
        let links = self.model.link_poses(&pose).map_err(kinematics_error)?;
        let set = self.marker_set()?;
        let mut points = vec![Point3::origin(); set.len()];
        set.positions(&links, &mut points).map_err(kinematics_error)?;
        array2(py, points.iter().flat_map(|p| [p.x, p.y, p.z]).collect(), points.len(), 3)
    }

    /// Inverse kinematics: the pose whose virtual markers best fit `markers` (n_markers, 3),
    /// warm-started from `pose0` (the rest pose when absent); `valid` flags occluded markers.
    /// Returns (pose, rms marker error).
    #[pyo3(signature = (markers, pose0 = None, valid = None, iterations = 60))]
    fn ik<'py>(
        &self,
        py: Python<'py>,
        markers: &Bound<'py, PyAny>,
        pose0: Option<&Bound<'py, PyAny>>,
        valid: Option<Vec<bool>>,
        iterations: usize,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64)> {
        let m = matrix(markers, "markers", Some(3))?;
        let mut pose = match pose0 {
            Some(p) => pose_from(&self.model, &vector(p, "pose0", None)?)?,
            None => Pose::rest(&self.model),
        };
        let targets: Vec<Point3<f64>> =
            (0..m.rows).map(|i| Point3::new(m.data[i * 3], m.data[i * 3 + 1], m.data[i * 3 + 2])).collect();
        let config = IkConfig { first_frame_iterations: iterations, ..IkConfig::default() };
        let mut solver = IkSolver::new(&self.model, self.marker_set()?.clone(), config);
        let report = solver.solve(&self.model, &targets, valid.as_deref(), &mut pose).map_err(kinematics_error)?;
        let mut v = Vec::new();
        pose_to(&pose, &mut v);
        Ok((array1(py, v), report.rms))
    }

    /// Heading-invariant feature vectors (T, n_features) of a pose sequence (T, pose_size) sampled
    /// at `rate` Hz (or at the given `times`), the learner's input.
    #[pyo3(signature = (poses, rate = None, times = None))]
    fn features<'py>(
        &self,
        py: Python<'py>,
        poses: &Bound<'py, PyAny>,
        rate: Option<f64>,
        times: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let poses = poses_from(&self.model, poses, "poses")?;
        let times = match (times, rate) {
            (Some(t), _) => vector(t, "times", Some(poses.len()))?,
            (None, Some(r)) if r.is_finite() && r > 0.0 => (0..poses.len()).map(|i| i as f64 / r).collect(),
            (None, Some(r)) => return Err(PyValueError::new_err(format!("rate must be positive, got {r}"))),
            (None, None) => return Err(PyValueError::new_err("give rate= or times=")),
        };
        if times.windows(2).any(|w| w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater)) {
            return Err(PyValueError::new_err("times must increase strictly"));
        }
        let rows =
            FeatureExtractor::extract_all(&self.model, &self.features, &times, &poses).map_err(kinematics_error)?;
        let dim = self.features.dim();
        array2(py, rows.into_iter().flatten().collect(), poses.len(), dim)
    }

    fn __repr__(&self) -> String {
        format!(
            "Robot({:?}: {} links, {} moving joints, pose size {})",
            self.model.name,
            self.model.links.len(),
            self.model.moving_joints().count(),
            7 + self.model.num_values
        )
    }
}

/// A motion clip: frame times (s) and poses (one row per frame, the pose layout of `Robot`).
#[pyclass(name = "Clip", module = "mneme._mneme", frozen)]
pub struct PyClip {
    /// Clip name (file stem without `humanoid3d_`).
    #[pyo3(get)]
    name: String,
    times: Vec<f64>,
    poses: Vec<f64>,
    width: usize,
    looped: bool,
}

#[pymethods]
impl PyClip {
    /// Frame times (T,), from 0.
    #[getter]
    fn times<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array1(py, self.times.clone())
    }

    /// Poses (T, pose_size).
    #[getter]
    fn poses<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        array2(py, self.poses.clone(), self.times.len(), self.width)
    }

    /// Whether the motion repeats (DeepMimic `Loop: wrap`).
    #[getter]
    fn looped(&self) -> bool {
        self.looped
    }

    /// Duration (s) from the first to the last frame.
    #[getter]
    fn duration(&self) -> f64 {
        self.times.last().copied().unwrap_or(0.0) - self.times.first().copied().unwrap_or(0.0)
    }

    fn __len__(&self) -> usize {
        self.times.len()
    }

    fn __repr__(&self) -> String {
        format!("Clip({:?}: {} frames, {:.2} s)", self.name, self.times.len(), self.duration())
    }
}

/// Loads a DeepMimic motion file for `robot` (the bundled humanoid by default): the file's own
/// frames, or resampled at `rate` Hz when given.
#[pyfunction]
#[pyo3(signature = (path, rate = None, robot = None))]
pub fn load_deepmimic(path: PathBuf, rate: Option<f64>, robot: Option<&Robot>) -> PyResult<PyClip> {
    let bundled;
    let model = match robot {
        Some(r) => &r.model,
        None => {
            bundled = mneme_kinematics::bundled_humanoid().map_err(kinematics_error)?;
            &bundled
        }
    };
    let mut clip = Clip::load_deepmimic(model, &path).map_err(|e| match e {
        KinematicsError::Io { .. } => os_error(e),
        other => PyValueError::new_err(format!("{}: {other}", path.display())),
    })?;
    if let Some(r) = rate {
        if !(r.is_finite() && r > 0.0) {
            return Err(PyValueError::new_err(format!("rate must be positive, got {r}")));
        }
        clip = clip.resample(model, r).map_err(kinematics_error)?;
    }
    let mut poses = Vec::with_capacity(clip.poses.len() * (7 + model.num_values));
    for p in &clip.poses {
        pose_to(p, &mut poses);
    }
    Ok(PyClip {
        name: clip.name.clone(),
        times: clip.times.clone(),
        poses,
        width: 7 + model.num_values,
        looped: clip.loop_mode == mneme_kinematics::LoopMode::Wrap,
    })
}
