//! On-line inverse kinematics from marker positions.
//!
//! Each frame minimises Σ‖FK(q)·mᵢ − pᵢ‖² over the valid markers by Levenberg-Marquardt damped
//! least squares on the stacked marker Jacobian: `(JᵀJ + λ diag) δ = Jᵀe`, with λ adapted (a step
//! that raises the error is rejected and λ grows; an accepted one shrinks λ). Every frame starts from
//! the previous solution (warm start) and runs a fixed iteration budget, so the cost per frame is
//! bounded; hinge limits are enforced by clamping after each step. The first frame (or a frame after
//! [`IkSolver::reset`]) first aligns the root by Kabsch on the root link's markers and gets a larger
//! budget. The normal equations are assembled marker by marker over only the DoFs that move each
//! marker's link, and nothing is allocated per frame.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Point3, Translation3, UnitQuaternion};

use crate::error::{KinematicsError, Result};
use crate::fk::{DofAxes, ROOT_DOFS};
use crate::markers::MarkerSet;
use crate::model::Model;
use crate::pose::Pose;

/// Settings of the IK solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkConfig {
    /// Iterations per frame when warm-started.
    pub iterations: usize,
    /// Iterations on the first frame (cold start).
    pub first_frame_iterations: usize,
    /// Initial Levenberg-Marquardt damping λ (relative to the diagonal of JᵀJ, plus a small absolute
    /// floor so that DoFs no marker sees stay put).
    pub damping: f64,
    /// Solve the root pose (floating base); `false` keeps the root given in the pose.
    pub solve_root: bool,
    /// Also try a constant-velocity prediction (extrapolating the last two solutions) as the warm
    /// start and keep whichever fits the new markers better; helps fast motions.
    pub predict: bool,
}

impl Default for IkConfig {
    fn default() -> Self {
        Self { iterations: 4, first_frame_iterations: 60, damping: 1e-3, solve_root: true, predict: true }
    }
}

/// Outcome of one IK frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkReport {
    /// RMS distance between model markers and targets over valid markers (model units).
    pub rms: f64,
    /// Iterations run.
    pub iterations: usize,
    /// Number of valid markers used.
    pub valid_markers: usize,
}

/// Reusable IK solver with all scratch memory preallocated.
#[derive(Debug, Clone)]
pub struct IkSolver {
    config: IkConfig,
    markers: MarkerSet,
    link_dofs: Vec<Vec<usize>>,
    root_markers: Vec<usize>,
    link_poses: Vec<Isometry3<f64>>,
    predicted: Vec<Point3<f64>>,
    axes: DofAxes,
    jtj: DMatrix<f64>,
    system: DMatrix<f64>,
    jte: DVector<f64>,
    step: DVector<f64>,
    column: Vec<nalgebra::Vector3<f64>>,
    trial: Pose,
    trial_link_poses: Vec<Isometry3<f64>>,
    trial_predicted: Vec<Point3<f64>>,
    previous: Pose,
    has_previous: bool,
    velocity: Vec<f64>,
    lambda: f64,
    warm: bool,
}

impl IkSolver {
    /// A solver for `model` and `markers`.
    pub fn new(model: &Model, markers: MarkerSet, config: IkConfig) -> Self {
        let n = model.num_velocities();
        let link_dofs = (0..model.links.len()).map(|l| model.link_dofs(l)).collect();
        let root_markers = markers.markers.iter().enumerate().filter(|(_, m)| m.link == 0).map(|(i, _)| i).collect();
        let count = markers.len();
        Self {
            config,
            markers,
            link_dofs,
            root_markers,
            link_poses: vec![Isometry3::identity(); model.links.len()],
            predicted: vec![Point3::origin(); count],
            axes: DofAxes::default(),
            jtj: DMatrix::zeros(n, n),
            system: DMatrix::zeros(n, n),
            jte: DVector::zeros(n),
            step: DVector::zeros(n),
            column: vec![nalgebra::Vector3::zeros(); n],
            trial: Pose::rest(model),
            trial_link_poses: vec![Isometry3::identity(); model.links.len()],
            trial_predicted: vec![Point3::origin(); count],
            previous: Pose::rest(model),
            has_previous: false,
            velocity: vec![0.0; n],
            lambda: config.damping,
            warm: false,
        }
    }

    /// The marker set the solver fits.
    pub fn markers(&self) -> &MarkerSet {
        &self.markers
    }

    /// Forgets the warm start: the next frame is solved as a first frame.
    pub fn reset(&mut self) {
        self.warm = false;
        self.has_previous = false;
        self.lambda = self.config.damping;
    }

    /// Solves one frame: updates `pose` (warm start) so that its markers match `targets`.
    ///
    /// `valid[i] = false` ignores marker `i` (occluded). Targets with NaN/Inf among the valid ones,
    /// or wrong sizes, are typed errors and leave `pose` unchanged.
    pub fn solve(
        &mut self,
        model: &Model,
        targets: &[Point3<f64>],
        valid: Option<&[bool]>,
        pose: &mut Pose,
    ) -> Result<IkReport> {
        let m = self.markers.len();
        if targets.len() != m {
            return Err(KinematicsError::Dimension { what: "marker targets", expected: m, got: targets.len() });
        }
        if let Some(v) = valid
            && v.len() != m
        {
            return Err(KinematicsError::Dimension { what: "marker validity flags", expected: m, got: v.len() });
        }
        let is_valid = |i: usize| valid.is_none_or(|v| v[i]);
        let valid_markers = (0..m).filter(|&i| is_valid(i)).count();
        if (0..m).any(|i| is_valid(i) && !targets[i].coords.iter().all(|x| x.is_finite())) {
            return Err(KinematicsError::NonFinite("marker targets"));
        }
        pose.validate(model)?;
        let budget = if self.warm { self.config.iterations } else { self.config.first_frame_iterations };
        if !self.warm {
            self.align_root(targets, valid, pose);
        }
        // Damping adapts within a frame only: a hard frame must not slow down the next ones.
        self.lambda = self.config.damping;
        let n = model.num_velocities();
        let mut err =
            marker_error(model, &self.markers, pose, targets, valid, &mut self.link_poses, &mut self.predicted)?;
        if self.warm && self.config.predict && self.has_previous {
            // Constant-velocity prediction from the last two solutions.
            model.difference(&self.previous, pose, &mut self.velocity);
            if !self.config.solve_root {
                self.velocity[..ROOT_DOFS].fill(0.0);
            }
            self.trial.clone_from(pose);
            model.integrate(&mut self.trial, &self.velocity);
            self.previous.clone_from(pose);
            if let Some(better) = self.accept_trial_if_better(model, pose, targets, valid, err)? {
                err = better;
            }
        } else {
            self.previous.clone_from(pose);
        }
        self.has_previous = true;
        for _ in 0..budget {
            // Normal equations at the current pose (link poses and predictions describe it).
            model.velocity_axes(&self.link_poses, &mut self.axes);
            self.jtj.fill(0.0);
            self.jte.fill(0.0);
            {
                // Column-major n x n: entry (row a, column b) at b * n + a; only a >= b is filled.
                let jtj = self.jtj.as_mut_slice();
                let jte = self.jte.as_mut_slice();
                for (i, marker) in self.markers.markers.iter().enumerate() {
                    if !is_valid(i) {
                        continue;
                    }
                    let p = self.predicted[i];
                    let e = targets[i] - p;
                    let dofs = &self.link_dofs[marker.link];
                    let cols = &mut self.column[..dofs.len()];
                    for (c, &d) in cols.iter_mut().zip(dofs) {
                        *c = self.axes.column(d, &p);
                    }
                    for (a, &da) in dofs.iter().enumerate() {
                        let ca = cols[a];
                        jte[da] += ca.dot(&e);
                        for (cb, &db) in cols[..=a].iter().zip(&dofs[..=a]) {
                            jtj[db * n + da] += ca.dot(cb);
                        }
                    }
                }
            }
            let first = if self.config.solve_root { 0 } else { ROOT_DOFS };
            // Damped system over the solved DoFs: mirror the lower triangle, damp the diagonal, and
            // pin the root DoFs (identity rows) when the root is not solved.
            let mut system = std::mem::take(&mut self.system);
            {
                let src = self.jtj.as_slice();
                let dst = system.as_mut_slice();
                for b in 0..n {
                    for a in b..n {
                        let v = src[b * n + a];
                        dst[b * n + a] = v;
                        dst[a * n + b] = v;
                    }
                }
                for a in 0..first {
                    for b in 0..n {
                        dst[b * n + a] = 0.0;
                        dst[a * n + b] = 0.0;
                    }
                    dst[a * n + a] = 1.0;
                }
                for a in first..n {
                    let v = dst[a * n + a];
                    dst[a * n + a] = v * (1.0 + self.lambda) + 1e-9;
                }
            }
            self.step.copy_from(&self.jte);
            for d in 0..first {
                self.step[d] = 0.0;
            }
            match nalgebra::Cholesky::new(system) {
                Some(chol) => {
                    chol.solve_mut(&mut self.step);
                    self.system = chol.unpack();
                }
                None => {
                    self.system = DMatrix::zeros(n, n);
                    self.lambda = (self.lambda * 10.0).min(1e6);
                    continue;
                }
            }
            if self.step.iter().any(|v| !v.is_finite()) {
                self.lambda = (self.lambda * 10.0).min(1e6);
                continue;
            }
            self.trial.clone_from(pose);
            model.integrate(&mut self.trial, self.step.as_slice());
            if let Some(better) = self.accept_trial_if_better(model, pose, targets, valid, err)? {
                err = better;
                self.lambda = (self.lambda * 0.1).max(1e-9);
            } else {
                self.lambda = (self.lambda * 10.0).min(1e6);
            }
        }
        self.warm = true;
        let rms = if valid_markers > 0 { (err / valid_markers as f64).sqrt() } else { 0.0 };
        Ok(IkReport { rms, iterations: budget, valid_markers })
    }

    /// Scores `self.trial`; if its marker error is below `err`, makes it the current pose (with its
    /// link poses and marker positions) and returns the new error.
    fn accept_trial_if_better(
        &mut self,
        model: &Model,
        pose: &mut Pose,
        targets: &[Point3<f64>],
        valid: Option<&[bool]>,
        err: f64,
    ) -> Result<Option<f64>> {
        let trial_err = marker_error(
            model,
            &self.markers,
            &self.trial,
            targets,
            valid,
            &mut self.trial_link_poses,
            &mut self.trial_predicted,
        )?;
        if trial_err >= err {
            return Ok(None);
        }
        std::mem::swap(pose, &mut self.trial);
        std::mem::swap(&mut self.link_poses, &mut self.trial_link_poses);
        std::mem::swap(&mut self.predicted, &mut self.trial_predicted);
        Ok(Some(trial_err))
    }

    /// Sets the root pose by Kabsch alignment of the root link's markers (needs 3 valid ones).
    fn align_root(&self, targets: &[Point3<f64>], valid: Option<&[bool]>, pose: &mut Pose) {
        let used: Vec<usize> = self.root_markers.iter().copied().filter(|&i| valid.is_none_or(|v| v[i])).collect();
        if used.len() < 3 {
            return;
        }
        let k = used.len() as f64;
        let local: Vec<Point3<f64>> = used.iter().map(|&i| self.markers.markers[i].offset).collect();
        let world: Vec<Point3<f64>> = used.iter().map(|&i| targets[i]).collect();
        let cl = local.iter().fold(nalgebra::Vector3::zeros(), |a, p| a + p.coords) / k;
        let cw = world.iter().fold(nalgebra::Vector3::zeros(), |a, p| a + p.coords) / k;
        let mut h = Matrix3::zeros();
        for (l, w) in local.iter().zip(&world) {
            h += (l.coords - cl) * (w.coords - cw).transpose();
        }
        let svd = h.svd(true, true);
        let (Some(u), Some(vt)) = (svd.u, svd.v_t) else { return };
        let mut d = Matrix3::identity();
        if (vt.transpose() * u.transpose()).determinant() < 0.0 {
            d[(2, 2)] = -1.0;
        }
        let r = vt.transpose() * d * u.transpose();
        let rot = UnitQuaternion::from_matrix(&r);
        pose.root = Isometry3::from_parts(Translation3::from(cw - rot * cl), rot);
    }
}

/// Sum of squared marker errors of `pose`, leaving its link poses and marker positions in the buffers.
fn marker_error(
    model: &Model,
    markers: &MarkerSet,
    pose: &Pose,
    targets: &[Point3<f64>],
    valid: Option<&[bool]>,
    link_poses: &mut [Isometry3<f64>],
    predicted: &mut [Point3<f64>],
) -> Result<f64> {
    model.forward_kinematics(pose, link_poses)?;
    markers.positions(link_poses, predicted)?;
    Ok(predicted
        .iter()
        .zip(targets)
        .enumerate()
        .filter(|(i, _)| valid.is_none_or(|v| v[*i]))
        .map(|(_, (p, t))| (t - p).norm_squared())
        .sum())
}
