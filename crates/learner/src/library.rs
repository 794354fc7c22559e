//! The unsupervised on-line GMM library of Luo and Berenson (seed 003), a second model family and
//! the baseline of mneme's tree-based predictor: every class of trajectories is a Gaussian mixture
//! over ξ = [time; features]; a new trajectory is scored by its geometric-mean likelihood plus the
//! log of a prior over classes (the ratio prior `arctan(10 r)/arctan(10)` on each class's share of
//! the trajectories, uniform, or none), joins the best class by the incremental EM update when that
//! score clears a threshold, and founds a new class otherwise, initialised from the trajectory and
//! random trajectories around it (Random Trajectory Generation: smooth perturbations with the
//! finite-difference covariance `(AᵀA)⁻¹`, shrunk until their DTW to the trajectory is below a
//! bound). Early prediction recognises a prefix (MAP) and regresses the rest by GMR on time, shifted
//! to start at the last observed frame. [`TwoLayerLibrary`] is the paper's two-layer variant:
//! coarse channels recognise, and a library of full-feature classes under each coarse class
//! predicts.

use mneme_hmm::Gmm;
use mneme_kinematics::nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::{LearnerError, Result};

/// Prior over the library's classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LibraryPrior {
    /// Luo and Berenson's ratio prior: `f(r) = arctan(10 r)/arctan(10)`, normalised over classes.
    Ratio,
    /// `1/M`.
    Uniform,
    /// Maximum likelihood (no prior term).
    None,
}

/// Parameters of a [`GmmLibrary`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LibraryConfig {
    /// Gaussian components per class.
    pub components: usize,
    /// A trajectory whose best log posterior (mean log density + log prior) is below this founds a
    /// new class.
    pub threshold: f64,
    /// Prior over classes.
    pub prior: LibraryPrior,
    /// Random trajectories generated around the first trajectory of a class.
    pub generated: usize,
    /// DTW bound (mean frame distance) of a generated trajectory to the original.
    pub max_dtw: f64,
    /// EM rounds when a class is founded.
    pub em_iterations: usize,
    /// EM rounds of an incremental update.
    pub update_iterations: usize,
    /// Added to every covariance diagonal.
    pub reg: f64,
    /// Frame rate (Hz): time in ξ is in seconds.
    pub rate: f64,
    /// Seed of k-means and of the random trajectories.
    pub seed: u64,
    /// Time constant (s) with which a prediction's offset to the last observed frame fades (as
    /// the tree's predictor does, [`crate::DEFAULT_ANCHOR_FADE`]); `f64::INFINITY`: a constant shift.
    #[serde(default = "default_anchor_fade")]
    pub anchor_fade: f64,
}

fn default_anchor_fade() -> f64 {
    crate::DEFAULT_ANCHOR_FADE
}

impl Default for LibraryConfig {
    fn default() -> Self {
        Self {
            components: 6,
            threshold: -60.0,
            prior: LibraryPrior::Ratio,
            generated: 10,
            max_dtw: 0.3,
            em_iterations: 20,
            update_iterations: 5,
            reg: 1e-3,
            rate: 30.0,
            seed: 0,
            anchor_fade: crate::DEFAULT_ANCHOR_FADE,
        }
    }
}

/// One class of trajectories.
#[derive(Debug, Clone)]
pub struct LibraryClass {
    /// Its mixture over [time; features].
    pub gmm: Gmm,
    /// Trajectories assigned to it.
    pub trajectories: usize,
    /// Mean length of its trajectories (frames).
    pub mean_frames: f64,
}

/// Where a trajectory went.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LibraryAssignment {
    /// Class index.
    pub class: usize,
    /// Whether it founded the class.
    pub created: bool,
    /// Its best log posterior before the assignment (`-inf` for the first trajectory).
    pub score: f64,
}

/// An early prediction of the library.
#[derive(Debug, Clone, PartialEq)]
pub struct LibraryPrediction {
    /// Classes with their posterior share (softmax of the log posteriors), best first.
    pub ranking: Vec<(usize, f64)>,
    /// The remainder (row-major, caller's units), starting at the last observed frame.
    pub predicted: Vec<f64>,
}

/// An on-line library of trajectory classes (see the module docs).
#[derive(Debug, Clone)]
pub struct GmmLibrary {
    dim: usize,
    config: LibraryConfig,
    classes: Vec<LibraryClass>,
    total: usize,
    founded: u64,
}

impl GmmLibrary {
    /// An empty library for `dim`-channel trajectories.
    pub fn new(dim: usize, config: LibraryConfig) -> Result<Self> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if dim == 0 || config.components == 0 || !positive(config.rate) || !positive(config.reg) {
            return Err(LearnerError::Config("library: need dim, components, rate and reg positive".into()));
        }
        Ok(Self { dim, config, classes: Vec::new(), total: 0, founded: 0 })
    }

    /// The classes.
    pub fn classes(&self) -> &[LibraryClass] {
        &self.classes
    }

    /// Channels per frame.
    pub fn dim(&self) -> usize {
        self.dim
    }

    fn xi(&self, traj: &[f64]) -> Result<Vec<f64>> {
        let d = self.dim;
        if traj.is_empty() || !traj.len().is_multiple_of(d) {
            return Err(LearnerError::Input(format!("{} values are not whole {d}-channel frames", traj.len())));
        }
        if traj.iter().any(|v| !v.is_finite()) {
            return Err(LearnerError::Input("non-finite value in a trajectory".into()));
        }
        let mut xi = Vec::with_capacity(traj.len() / d * (d + 1));
        for (l, row) in traj.chunks_exact(d).enumerate() {
            xi.push(l as f64 / self.config.rate);
            xi.extend_from_slice(row);
        }
        Ok(xi)
    }

    fn log_prior(&self, class: usize) -> f64 {
        let m = self.classes.len() as f64;
        match self.config.prior {
            LibraryPrior::None => 0.0,
            LibraryPrior::Uniform => -m.ln(),
            LibraryPrior::Ratio => {
                let f = |c: &LibraryClass| {
                    let r = c.trajectories as f64 / self.total.max(1) as f64;
                    (10.0 * r).atan() / 10f64.atan()
                };
                let sum: f64 = self.classes.iter().map(f).sum();
                (f(&self.classes[class]) / sum).max(1e-300).ln()
            }
        }
    }

    /// Log posterior (up to a constant) of every class for `traj` (or a prefix of one): mean log
    /// density of its frames plus the log prior.
    pub fn scores(&self, traj: &[f64]) -> Result<Vec<f64>> {
        let xi = self.xi(traj)?;
        self.classes.iter().enumerate().map(|(i, c)| Ok(c.gmm.mean_log_density(&xi)? + self.log_prior(i))).collect()
    }

    /// Adds a whole trajectory: joins the MAP class by incremental EM when its score clears the
    /// threshold, founds a new class otherwise.
    pub fn observe(&mut self, traj: &[f64]) -> Result<LibraryAssignment> {
        let xi = self.xi(traj)?;
        let frames = traj.len() / self.dim;
        let scores = self.scores(traj)?;
        let best = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, s)| (i, *s));
        self.total += 1;
        match best {
            Some((i, s)) if s >= self.config.threshold => {
                let c = &mut self.classes[i];
                c.gmm.update(&xi, self.config.update_iterations, self.config.reg)?;
                c.mean_frames = (c.mean_frames * c.trajectories as f64 + frames as f64) / (c.trajectories + 1) as f64;
                c.trajectories += 1;
                Ok(LibraryAssignment { class: i, created: false, score: s })
            }
            _ => {
                let gmm = self.found(traj)?;
                self.classes.push(LibraryClass { gmm, trajectories: 1, mean_frames: frames as f64 });
                Ok(LibraryAssignment {
                    class: self.classes.len() - 1,
                    created: true,
                    score: best.map_or(f64::NEG_INFINITY, |b| b.1),
                })
            }
        }
    }

    /// A new class from one trajectory and `generated` random trajectories around it.
    fn found(&mut self, traj: &[f64]) -> Result<Gmm> {
        let d = self.dim;
        let n = traj.len() / d;
        self.founded += 1;
        let seed = self.config.seed ^ self.founded.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut data = self.xi(traj)?;
        for extra in random_trajectories(traj, d, self.config.generated, self.config.max_dtw, seed)? {
            data.extend(self.xi(&extra)?);
        }
        let k = self.config.components.min(n.max(1));
        Ok(Gmm::fit(&data, d + 1, k, self.config.em_iterations, self.config.reg, seed)?)
    }

    /// Early prediction from the first frames of a trajectory: the MAP class predicts the rest up to
    /// its mean length (or `horizon` frames) by GMR, anchored at the last observed frame by an offset
    /// that fades with `anchor_fade`.
    /// `None` while the library is empty.
    pub fn predict(&self, prefix: &[f64], horizon: Option<usize>) -> Result<Option<LibraryPrediction>> {
        if self.classes.is_empty() {
            return Ok(None);
        }
        let d = self.dim;
        let scores = self.scores(prefix)?;
        let max = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let total: f64 = scores.iter().map(|s| (s - max).exp()).sum();
        let mut ranking: Vec<(usize, f64)> =
            scores.iter().enumerate().map(|(i, s)| (i, (s - max).exp() / total)).collect();
        ranking.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let class = &self.classes[ranking[0].0];
        let n = prefix.len() / d;
        let remaining = horizon.unwrap_or_else(|| (class.mean_frames.round() as usize).saturating_sub(n).max(1));
        let last = &prefix[(n - 1) * d..];
        let mut start = vec![0.0; d];
        class.gmm.regress((n - 1) as f64 / self.config.rate, &mut start);
        let mut predicted = Vec::with_capacity(remaining * d);
        let mut row = vec![0.0; d];
        for f in 0..remaining {
            class.gmm.regress((n - 1 + f) as f64 / self.config.rate, &mut row);
            let w = crate::predict::anchor_weight(f, self.config.rate, self.config.anchor_fade);
            for c in 0..d {
                predicted.push(row[c] + (last[c] - start[c]) * w);
            }
        }
        Ok(Some(LibraryPrediction { ranking, predicted }))
    }
}

/// Random Trajectory Generation (seed 003, Algorithm 1): `count` trajectories near `traj`
/// (row-major, `dim` channels), each channel perturbed by a draw from N(0, (AᵀA)⁻¹) (A: the
/// second-difference matrix, so perturbations are smooth and vanish at the ends) and shrunk by Q
/// until the DTW mean frame distance to `traj` is at most `max_dtw`.
pub fn random_trajectories(traj: &[f64], dim: usize, count: usize, max_dtw: f64, seed: u64) -> Result<Vec<Vec<f64>>> {
    let n = traj.len() / dim;
    if n < 3 || count == 0 {
        return Ok(Vec::new());
    }
    // A: (n + 2) x n second differences of the trajectory padded with zeros at both ends.
    let mut a = DMatrix::<f64>::zeros(n + 2, n);
    for i in 0..n {
        a[(i, i)] = 1.0;
        a[(i + 1, i)] = -2.0;
        a[(i + 2, i)] = 1.0;
    }
    let ata = a.transpose() * &a;
    let r =
        ata.clone().cholesky().ok_or_else(|| LearnerError::Input("RTG: AᵀA not positive definite".into()))?.inverse();
    let l = r.clone().cholesky().ok_or_else(|| LearnerError::Input("RTG: R not positive definite".into()))?.l();
    // Q: R with each column scaled so that its largest element is 1/n.
    let mut q = r.clone();
    for j in 0..n {
        let m = q.column(j).iter().copied().fold(0.0f64, |m, v| m.max(v.abs()));
        if m > 0.0 {
            let s = 1.0 / (n as f64 * m);
            q.column_mut(j).iter_mut().for_each(|v| *v *= s);
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        let z = DMatrix::<f64>::from_fn(n, dim, |_, _| StandardNormal.sample(&mut rng));
        let mut delta = &l * z;
        let mut candidate = vec![0.0; traj.len()];
        for _ in 0..200 {
            for i in 0..n {
                for c in 0..dim {
                    candidate[i * dim + c] = traj[i * dim + c] + delta[(i, c)];
                }
            }
            let dist =
                mneme_eval::dtw(traj, &candidate, dim, None).map_err(|e| LearnerError::Input(e.to_string()))?.mean();
            if dist <= max_dtw {
                break;
            }
            delta = &q * delta;
        }
        out.push(candidate);
    }
    Ok(out)
}

/// The two-layer library of seed 003: a library over `coarse` channels recognises the class, and
/// a library of full-feature classes under each coarse class predicts.
#[derive(Debug, Clone)]
pub struct TwoLayerLibrary {
    coarse: Vec<usize>,
    dim: usize,
    layer1: GmmLibrary,
    layer2: Vec<GmmLibrary>,
    full_config: LibraryConfig,
}

impl TwoLayerLibrary {
    /// A two-layer library: `coarse` channels (indices into `dim`) for layer 1 with `coarse_config`,
    /// all channels for layer 2 with `full_config`.
    pub fn new(
        dim: usize,
        coarse: Vec<usize>,
        coarse_config: LibraryConfig,
        full_config: LibraryConfig,
    ) -> Result<Self> {
        if coarse.is_empty() || coarse.iter().any(|&c| c >= dim) {
            return Err(LearnerError::Config("two-layer library: coarse channels must be valid indices".into()));
        }
        Ok(Self { layer1: GmmLibrary::new(coarse.len(), coarse_config)?, coarse, dim, layer2: Vec::new(), full_config })
    }

    fn coarse_of(&self, traj: &[f64]) -> Vec<f64> {
        traj.chunks_exact(self.dim).flat_map(|row| self.coarse.iter().map(move |&c| row[c])).collect()
    }

    /// The coarse library.
    pub fn coarse_library(&self) -> &GmmLibrary {
        &self.layer1
    }

    /// Adds a whole trajectory to both layers; returns the coarse class.
    pub fn observe(&mut self, traj: &[f64]) -> Result<LibraryAssignment> {
        let a = self.layer1.observe(&self.coarse_of(traj))?;
        if a.created {
            let mut config = self.full_config.clone();
            config.seed ^= a.class as u64 + 1;
            self.layer2.push(GmmLibrary::new(self.dim, config)?);
        }
        self.layer2[a.class].observe(traj)?;
        Ok(a)
    }

    /// Early prediction: layer 1 ranks the coarse classes on the prefix; the best one's layer-2
    /// library predicts. The ranking is layer 1's.
    pub fn predict(&self, prefix: &[f64], horizon: Option<usize>) -> Result<Option<LibraryPrediction>> {
        let Some(coarse) = self.layer1.predict(&self.coarse_of(prefix), Some(1))? else { return Ok(None) };
        let best = coarse.ranking[0].0;
        Ok(self.layer2[best]
            .predict(prefix, horizon)?
            .map(|p| LibraryPrediction { ranking: coarse.ranking, predicted: p.predicted }))
    }
}
