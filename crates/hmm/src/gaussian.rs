//! HMMs with one Gaussian per state, diagonal or full covariance.
//!
//! Emission log-densities are computed for a whole block of frames at once: with `x̃ = x − c` for a
//! centre `c` (the data mean during training, the mean of the state means otherwise, which keeps the
//! expansion free of cancellation), `log N(x; μ, σ²) = κ − ½ Σ_d x̃_d²/σ_d² + Σ_d x̃_d μ̃_d/σ_d²`. For
//! diagonal models that is `Σ_d x̃_d (w₂ x̃_d + w₁) + κ` over data stored with frames in vector lanes,
//! and the M-step statistics `Σ_t γ_t x̃_t²`, `Σ_t γ_t x̃_t` come from the same layout ([`lanes`]); for
//! full covariances the emissions are a triangular product per state and the statistics `Γᵀ x̃` and
//! `x̃ᵀ diag(γ) x̃` (faer, SIMD-dispatched at run time).
//!
//! The M-step is hmmlearn's MAP update (means prior and weight, covariance prior and weight, the
//! same formulas, including the `max(·, 1e-5)` guard on diagonal denominators), so that a model
//! trained here from the same start matches hmmlearn's `GaussianHMM` to rounding; a variance floor is
//! applied after it. Departures from hmmlearn, made so that degenerate data never produces NaN:
//! a state that receives no posterior mass keeps its previous parameters, and a transition row that
//! receives none keeps its previous row (hmmlearn would divide 0 by 0).

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::core::{
    Chain, ForwardState, LogProduct, argmax, emission_factors, forward_backward, forward_log_likelihood, forward_step,
    grow_zeroed, scaled_stride, viterbi, viterbi_blocks_apply, viterbi_dense_blocks, viterbi_dense_pipelined,
};
use crate::data::Sequences;
use crate::error::{HmmError, Result};
use crate::kmeans::kmeans;
use crate::markov::{Topology, check_startprob, check_stochastic, check_transmat, draw, update_chain};
use crate::train::{FitReport, FitScratch, InitStrategy, LatticePool, TrainConfig, forward_backward_all, in_pool};
use rayon::prelude::*;

mod lanes;

/// Clears the upper halves of the vector registers after a faer product.
///
/// faer's AVX-512 matrix kernels return with the upper register state dirty; every SSE instruction
/// executed afterwards (our baseline-x86-64 code, libm's `exp`) then pays a state-transition
/// penalty, which made the forward pass ~30x slower. `vzeroupper` ends that state.
#[inline]
pub(crate) fn clear_upper_simd_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: `vzeroupper` requires only AVX, whose presence was just checked.
            unsafe { zero_upper() }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn zero_upper() {
    std::arch::x86_64::_mm256_zeroupper();
}

const LN_2PI: f64 = 1.837_877_066_409_345_3;
/// Frames per block of the E-step's whole-data products: fixed, so that the sums come out the same
/// whatever the number of threads.
const ROW_BLOCK: usize = 1024;
/// Scoring and decoding compute the emissions of a sequence at least this long on the thread pool.
/// Waking an idle worker costs up to a millisecond on a virtual machine (measured here: a decode
/// of 12000 frames ran 2.8 ms on two threads after a pause, 2.1 ms on one), so only sequences
/// whose emissions take several milliseconds are shared out.
const PARALLEL_ROWS: usize = 32 * ROW_BLOCK;
/// Frames per block when scoring and decoding: the prepared block (D values per frame) stays in
/// the level-2 cache between its writing and the kernel that reads it.
const SCORE_BLOCK: usize = 256;
/// Decoding a sequence at least this long (on a pool of more than one thread) offers the emissions
/// of its back blocks to a second thread while the recursion runs ([`viterbi_dense_pipelined`]);
/// shorter ones are decoded a block at a time on the calling thread alone.
const PIPELINE_ROWS: usize = 4 * SCORE_BLOCK;
/// Training keeps a prepared copy of the whole data up to this size (bytes; the data's size, in
/// whole groups of [`lanes::LANES`] frames for diagonal models), prepared once per fit; larger
/// data is prepared block by block in each iteration (see [`GaussianHmm::with_prepared`]), which
/// needs no memory beyond the data. Reading the copy is faster than preparing every block twice
/// per iteration, at least when the machine is slow: on case A of issue 3 (12 000 x 43 frames,
/// an 8 MB copy) 1.92-2.01 against 2.17-2.20 ms per iteration (best of 20 fits), and no faster in
/// its quicker phase (`benches/README.md`; measured when the diagonal copy held `[x̃², x̃]`, twice
/// the data).
const PREPARED_WHOLE_BYTES: usize = 32 << 20;

// Blocks of training and scoring start on whole groups of the diagonal layout.
const _: () = assert!(ROW_BLOCK.is_multiple_of(lanes::LANES) && SCORE_BLOCK.is_multiple_of(lanes::LANES));

/// [`PREPARED_WHOLE_BYTES`], which tests can override on their thread to run either path.
fn prepared_whole_bytes() -> usize {
    #[cfg(test)]
    if let Some(limit) = tests::PREPARED_WHOLE_OVERRIDE.get() {
        return limit;
    }
    PREPARED_WHOLE_BYTES
}

thread_local! {
    /// Prepared data of one block, per thread, for training and for the parallel emissions of
    /// scoring and decoding (apart from [`FitScratch`], which the caller holds).
    static BLOCK_SCRATCH: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
}
/// Version of the serialised form written by this build.
pub const FORMAT_VERSION: u32 = 1;

/// Covariance structure of each state's Gaussian.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Covariance {
    /// Independent channels: one variance per channel and state.
    Diagonal,
    /// A full D x D covariance per state.
    Full,
}

/// Priors and floors of the Gaussian M-step (hmmlearn's names and defaults for the priors).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GaussianPrior {
    /// Prior mean (hmmlearn `means_prior`), broadcast to every channel.
    pub means_prior: f64,
    /// Weight of the prior mean (hmmlearn `means_weight`); 0 = none.
    pub means_weight: f64,
    /// Covariance prior added to every covariance entry (hmmlearn `covars_prior`).
    pub covars_prior: f64,
    /// Covariance prior weight (hmmlearn `covars_weight`).
    pub covars_weight: f64,
    /// Absolute variance floor applied after each M-step.
    pub min_variance: f64,
    /// Variance floor as a fraction of each channel's variance over the training data.
    pub relative_variance_floor: f64,
}

impl Default for GaussianPrior {
    fn default() -> Self {
        Self {
            means_prior: 0.0,
            means_weight: 0.0,
            covars_prior: 1e-2,
            covars_weight: 1.0,
            min_variance: 1e-9,
            relative_variance_floor: 1e-3,
        }
    }
}

impl GaussianPrior {
    /// Exactly hmmlearn's M-step (its default priors, no extra variance floor).
    pub fn hmmlearn() -> Self {
        Self { min_variance: 0.0, relative_variance_floor: 0.0, ..Self::default() }
    }
}

/// Checks a distribution over `k` states.
fn check_posterior(p: &[f64], k: usize) -> Result<()> {
    if p.len() != k {
        return Err(HmmError::Dimension { what: "state posterior", expected: k, got: p.len() });
    }
    check_stochastic(p, k, "state posterior")
}

/// A hidden Markov model with Gaussian emissions.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "GaussianHmmRepr", into = "GaussianHmmRepr")]
pub struct GaussianHmm {
    n_states: usize,
    dim: usize,
    covariance: Covariance,
    topology: Topology,
    startprob: Vec<f64>,
    transmat: Vec<f64>,
    means: Vec<f64>,
    covars: Vec<f64>,
    /// Emission terms and chain derived from the parameters, built on first use and dropped by
    /// every change, so repeated scoring (the tree scores many segments against each model) does
    /// not recompute K x D logarithms per call.
    cache: std::sync::OnceLock<Derived>,
}

impl PartialEq for GaussianHmm {
    fn eq(&self, o: &Self) -> bool {
        (self.n_states, self.dim, self.covariance, self.topology) == (o.n_states, o.dim, o.covariance, o.topology)
            && self.startprob == o.startprob
            && self.transmat == o.transmat
            && self.means == o.means
            && self.covars == o.covars
    }
}

/// What scoring needs, derived from the parameters.
#[derive(Debug, Clone)]
struct Derived {
    center: Vec<f64>,
    terms: Terms,
    chain: Chain,
}

/// The serialised form, with a format version.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct GaussianHmmRepr {
    version: u32,
    n_states: usize,
    dim: usize,
    covariance: Covariance,
    topology: Topology,
    #[serde(with = "crate::packed_f64")]
    startprob: Vec<f64>,
    #[serde(with = "crate::packed_f64")]
    transmat: Vec<f64>,
    #[serde(with = "crate::packed_f64")]
    means: Vec<f64>,
    #[serde(with = "crate::packed_f64")]
    covars: Vec<f64>,
}

impl From<GaussianHmm> for GaussianHmmRepr {
    fn from(m: GaussianHmm) -> Self {
        Self {
            version: FORMAT_VERSION,
            n_states: m.n_states,
            dim: m.dim,
            covariance: m.covariance,
            topology: m.topology,
            startprob: m.startprob,
            transmat: m.transmat,
            means: m.means,
            covars: m.covars,
        }
    }
}

impl TryFrom<GaussianHmmRepr> for GaussianHmm {
    type Error = HmmError;

    fn try_from(r: GaussianHmmRepr) -> Result<Self> {
        if r.version != FORMAT_VERSION {
            return Err(HmmError::UnsupportedVersion { found: r.version, supported: FORMAT_VERSION });
        }
        let mut m = GaussianHmm::new(r.n_states, r.dim, r.covariance, r.topology)?;
        m.set_startprob(&r.startprob)?;
        m.set_transmat(&r.transmat)?;
        m.set_means(&r.means)?;
        m.set_covars(&r.covars)?;
        Ok(m)
    }
}

impl std::fmt::Display for GaussianHmm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "GaussianHmm({} states, {} dims, {:?}, {:?})",
            self.n_states, self.dim, self.covariance, self.topology
        )
    }
}

/// Precomputed per-model emission terms.
#[derive(Debug, Clone)]
enum Terms {
    Diagonal {
        /// Row-major K x 2D: per state −½/σ² (D values), then μ̃/σ² (D values).
        w: Vec<f64>,
        konst: Vec<f64>,
    },
    Full {
        /// Per state, row-major D x D inverse of the lower Cholesky factor.
        linv: Vec<Mat<f64>>,
        konst: Vec<f64>,
    },
}

impl GaussianHmm {
    /// A model with `n_states` states over `dim` channels: chain initialised for the topology
    /// (expected state duration 10 frames), zero means, unit variances.
    pub fn new(n_states: usize, dim: usize, covariance: Covariance, topology: Topology) -> Result<Self> {
        if n_states == 0 || dim == 0 {
            return Err(HmmError::InvalidConfig("an HMM needs at least one state and one dimension".into()));
        }
        let (startprob, transmat) = topology.initial_chain(n_states, 10.0);
        let covars = match covariance {
            Covariance::Diagonal => vec![1.0; n_states * dim],
            Covariance::Full => {
                let mut c = vec![0.0; n_states * dim * dim];
                for k in 0..n_states {
                    for d in 0..dim {
                        c[k * dim * dim + d * dim + d] = 1.0;
                    }
                }
                c
            }
        };
        Ok(Self {
            n_states,
            dim,
            covariance,
            topology,
            startprob,
            transmat,
            means: vec![0.0; n_states * dim],
            covars,
            cache: std::sync::OnceLock::new(),
        })
    }

    /// Number of hidden states.
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// Observation dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Covariance structure.
    pub fn covariance(&self) -> Covariance {
        self.covariance
    }

    /// Transition topology.
    pub fn topology(&self) -> Topology {
        self.topology
    }

    /// Start probabilities (K).
    pub fn startprob(&self) -> &[f64] {
        &self.startprob
    }

    /// Transition matrix, row-major K x K.
    pub fn transmat(&self) -> &[f64] {
        &self.transmat
    }

    /// State means, row-major K x D.
    pub fn means(&self) -> &[f64] {
        &self.means
    }

    /// Covariances: K x D variances (diagonal) or K x D x D matrices (full), row-major.
    pub fn covars(&self) -> &[f64] {
        &self.covars
    }

    /// Sets the start probabilities (must be stochastic and respect the topology).
    pub fn set_startprob(&mut self, p: &[f64]) -> Result<()> {
        check_startprob(p, self.n_states)?;
        self.cache = std::sync::OnceLock::new();
        self.startprob.copy_from_slice(p);
        Ok(())
    }

    /// Sets the transition matrix (row-major K x K, rows stochastic). Zeros it contains stay zero
    /// through training, whatever the topology says.
    pub fn set_transmat(&mut self, a: &[f64]) -> Result<()> {
        check_transmat(a, self.n_states)?;
        self.cache = std::sync::OnceLock::new();
        self.transmat.copy_from_slice(a);
        Ok(())
    }

    /// Sets the means (row-major K x D, finite).
    pub fn set_means(&mut self, m: &[f64]) -> Result<()> {
        if m.len() != self.n_states * self.dim {
            return Err(HmmError::Dimension { what: "means", expected: self.n_states * self.dim, got: m.len() });
        }
        if let Some(i) = m.iter().position(|v| !v.is_finite()) {
            return Err(HmmError::NonFinite { what: "means", index: i });
        }
        self.cache = std::sync::OnceLock::new();
        self.means.copy_from_slice(m);
        Ok(())
    }

    /// Sets the covariances (K x D positive variances, or K symmetric positive-definite D x D).
    pub fn set_covars(&mut self, c: &[f64]) -> Result<()> {
        let (k, d) = (self.n_states, self.dim);
        let expected = match self.covariance {
            Covariance::Diagonal => k * d,
            Covariance::Full => k * d * d,
        };
        if c.len() != expected {
            return Err(HmmError::Dimension { what: "covars", expected, got: c.len() });
        }
        if let Some(i) = c.iter().position(|v| !v.is_finite()) {
            return Err(HmmError::NonFinite { what: "covars", index: i });
        }
        match self.covariance {
            Covariance::Diagonal => {
                if let Some(i) = c.iter().position(|v| *v <= 0.0) {
                    return Err(HmmError::NotPositiveDefinite { state: i / d });
                }
            }
            Covariance::Full => {
                for s in 0..k {
                    let m = &c[s * d * d..(s + 1) * d * d];
                    for i in 0..d {
                        for j in 0..i {
                            if (m[i * d + j] - m[j * d + i]).abs() > 1e-9 * (1.0 + m[i * d + j].abs()) {
                                return Err(HmmError::NotPositiveDefinite { state: s });
                            }
                        }
                    }
                    cholesky_lower(m, d).ok_or(HmmError::NotPositiveDefinite { state: s })?;
                }
            }
        }
        self.cache = std::sync::OnceLock::new();
        self.covars.copy_from_slice(c);
        Ok(())
    }

    fn derived(&self) -> Result<&Derived> {
        if let Some(d) = self.cache.get() {
            return Ok(d);
        }
        let center = self.model_center();
        let terms = self.terms(&center)?;
        let derived = Derived { center, terms, chain: self.chain() };
        Ok(self.cache.get_or_init(|| derived))
    }

    fn chain(&self) -> Chain {
        Chain::new(&self.startprob, &self.transmat)
    }

    fn check_dim(&self, seqs: &Sequences) -> Result<()> {
        if seqs.dim() != self.dim {
            return Err(HmmError::Dimension { what: "observation dimension", expected: self.dim, got: seqs.dim() });
        }
        Ok(())
    }

    /// The centre used for scoring: the mean of the state means.
    fn model_center(&self) -> Vec<f64> {
        let mut c = vec![0.0; self.dim];
        for k in 0..self.n_states {
            for d in 0..self.dim {
                c[d] += self.means[k * self.dim + d];
            }
        }
        c.iter_mut().for_each(|v| *v /= self.n_states as f64);
        c
    }

    fn terms(&self, center: &[f64]) -> Result<Terms> {
        self.terms_reusing(center, None)
    }

    /// [`Self::terms`], reusing the buffers of `previous` (training rebuilds the terms every
    /// iteration).
    fn terms_reusing(&self, center: &[f64], previous: Option<Terms>) -> Result<Terms> {
        let (k, d) = (self.n_states, self.dim);
        match self.covariance {
            Covariance::Diagonal => {
                let (mut w, mut konst) = match previous {
                    Some(Terms::Diagonal { w, konst }) => (w, konst),
                    _ => (Vec::new(), Vec::new()),
                };
                w.resize(2 * d * k, 0.0);
                konst.resize(k, 0.0);
                for s in 0..k {
                    let vars = &self.covars[s * d..(s + 1) * d];
                    let means = &self.means[s * d..(s + 1) * d];
                    let (neg_half_p, mu_p) = w[2 * d * s..2 * d * (s + 1)].split_at_mut(d);
                    // (The divisions in a loop of their own, which vectorises; the sum after it.)
                    for ((((&var, &mean), &center), a), b) in
                        vars.iter().zip(means).zip(center).zip(&mut *neg_half_p).zip(&mut *mu_p)
                    {
                        let p = 1.0 / var;
                        *a = -0.5 * p;
                        *b = (mean - center) * p;
                    }
                    let mut c = -0.5 * d as f64 * LN_2PI;
                    for ((&mean, &center), &b) in means.iter().zip(center).zip(&*mu_p) {
                        c -= 0.5 * (mean - center) * b;
                    }
                    // ln Π var with one logarithm (training rebuilds these terms every iteration).
                    let log_det = match LogProduct::ln_of_product(vars) {
                        Some(v) => v,
                        None => vars.iter().map(|v| v.ln()).sum(),
                    };
                    konst[s] = c - 0.5 * log_det;
                }
                Ok(Terms::Diagonal { w, konst })
            }
            Covariance::Full => {
                let mut linv = Vec::with_capacity(k);
                let mut konst = Vec::with_capacity(k);
                for s in 0..k {
                    let cov = &self.covars[s * d * d..(s + 1) * d * d];
                    let l = cholesky_lower(cov, d).ok_or(HmmError::NotPositiveDefinite { state: s })?;
                    let logdet: f64 = (0..d).map(|i| 2.0 * l[(i, i)].ln()).sum();
                    let mut inv = Mat::<f64>::identity(d, d);
                    faer::linalg::triangular_solve::solve_lower_triangular_in_place(l.as_ref(), inv.as_mut(), Par::Seq);
                    linv.push(inv);
                    konst.push(-0.5 * (d as f64 * LN_2PI + logdet));
                }
                Ok(Terms::Full { linv, konst })
            }
        }
    }

    /// Prepared (centred) data of one sequence for `terms`: `[x̃², x̃]` (diagonal) or `x̃` (full).
    fn prepare(&self, x: &[f64], center: &[f64]) -> Vec<f64> {
        let mut z = Vec::new();
        self.prepare_into(x, center, &mut z);
        z
    }

    /// [`Self::prepare`] into `z` (replacing its contents, reusing its capacity).
    fn prepare_into(&self, x: &[f64], center: &[f64], z: &mut Vec<f64>) {
        self.prepare_all(x, center, z, false);
    }

    /// [`Self::prepare_into`], in blocks of [`ROW_BLOCK`] frames on the thread pool when
    /// `parallel`: the prepared copy of a long sequence is megabytes, whose first touch is then
    /// shared between the threads.
    fn prepare_all(&self, x: &[f64], center: &[f64], z: &mut Vec<f64>, parallel: bool) {
        let d = self.dim;
        let rows = x.len() / d;
        grow_zeroed(z, self.prepared_len(rows));
        let fill = |(x, z): (&[f64], &mut [f64])| self.prepare_rows(x, center, z);
        if parallel && rows > ROW_BLOCK {
            // (Blocks of whole groups: ROW_BLOCK is a multiple of LANES.)
            x.par_chunks(ROW_BLOCK * d).zip(z.par_chunks_mut(ROW_BLOCK * d)).for_each(fill);
        } else {
            fill((x, &mut z[..]));
        }
    }

    /// Runs `f` on the prepared copy of `rows` (at most a [`ROW_BLOCK`] of frames), made in this
    /// thread's block scratch. Training on more than [`PREPARED_WHOLE_BYTES`] of prepared data
    /// prepares each block as it reads it, twice per iteration, instead of holding a prepared copy
    /// of the whole data (for diagonal models twice the data's size): each iteration then reads
    /// the data, not that copy, and a long fit needs no memory beyond its data and its lattices.
    fn with_prepared(&self, rows: &[f64], center: &[f64], f: &mut dyn FnMut(&[f64])) {
        BLOCK_SCRATCH.with(|z| {
            let z = &mut z.borrow_mut();
            self.prepare_into(rows, center, z);
            f(z)
        })
    }

    /// Values of the prepared copy of `rows` frames: D per frame, in whole groups of
    /// [`lanes::LANES`] frames for diagonal models.
    fn prepared_len(&self, rows: usize) -> usize {
        match self.covariance {
            Covariance::Diagonal => lanes::prepared_len(rows, self.dim),
            Covariance::Full => rows * self.dim,
        }
    }

    /// Prepared rows of `x` into `z` (exactly [`Self::prepared_len`] values).
    fn prepare_rows(&self, x: &[f64], center: &[f64], z: &mut [f64]) {
        let d = self.dim;
        match self.covariance {
            Covariance::Diagonal => lanes::prepare(x, center, d, z),
            Covariance::Full => {
                for (row, out) in x.chunks_exact(d).zip(z.chunks_exact_mut(d)) {
                    for (o, (&a, &c)) in out.iter_mut().zip(row.iter().zip(center)) {
                        *o = a - c;
                    }
                }
            }
        }
    }

    /// T x K log emission densities of the prepared data of `rows` frames.
    fn log_emissions_prepared(&self, z: &[f64], rows: usize, terms: &Terms, center: &[f64], out: &mut Vec<f64>) {
        out.clear();
        out.resize(rows * self.n_states, 0.0);
        self.log_emissions_into(z, terms, center, out);
    }

    /// T x K log emission densities of one raw sequence into `out`, prepared [`SCORE_BLOCK`] frames
    /// at a time in `z`: scoring and decoding read the data once, so the whole prepared copy
    /// (twice the data for diagonal models) would only cost memory and, in a fresh process, its
    /// page faults. A sequence of at least [`PARALLEL_ROWS`] frames has its blocks shared out to
    /// the thread pool (each thread with its own block scratch); the values do not depend on it.
    fn log_emissions_blocked(&self, x: &[f64], terms: &Terms, center: &[f64], z: &mut Vec<f64>, out: &mut Vec<f64>) {
        let (d, k) = (self.dim, self.n_states);
        let rows = x.len() / d;
        grow_zeroed(out, rows * k);
        if rows >= PARALLEL_ROWS {
            x.par_chunks(SCORE_BLOCK * d).zip(out.par_chunks_mut(SCORE_BLOCK * k)).for_each(|(rows, dst)| {
                BLOCK_SCRATCH.with(|z| {
                    let z = &mut z.borrow_mut();
                    self.prepare_into(rows, center, z);
                    self.log_emissions_into(z, terms, center, dst);
                })
            });
            return;
        }
        for (rows, dst) in x.chunks(SCORE_BLOCK * d).zip(out.chunks_mut(SCORE_BLOCK * k)) {
            self.prepare_into(rows, center, z);
            self.log_emissions_into(z, terms, center, dst);
        }
    }

    /// [`Self::log_emissions_prepared`] into a slice of exactly T x K values (T frames prepared
    /// in `z`).
    fn log_emissions_into(&self, z: &[f64], terms: &Terms, center: &[f64], out: &mut [f64]) {
        let (k, d) = (self.n_states, self.dim);
        match terms {
            Terms::Diagonal { w, konst, .. } => lanes::log_emissions(z, w, konst, k, d, out),
            Terms::Full { linv, konst } => {
                let t = out.len() / k;
                let z = &z[..t * d];
                let mut diff = vec![0.0; t * d];
                let mut y = Mat::<f64>::zeros(t, d);
                for s in 0..k {
                    let mu = &self.means[s * d..(s + 1) * d];
                    for (dr, zr) in diff.chunks_exact_mut(d).zip(z.chunks_exact(d)) {
                        for j in 0..d {
                            dr[j] = zr[j] - (mu[j] - center[j]);
                        }
                    }
                    let dm = MatRef::from_row_major_slice(&diff, t, d);
                    matmul(y.as_mut(), Accum::Replace, dm, linv[s].as_ref().transpose(), 1.0, Par::Seq);
                    clear_upper_simd_state();
                    for r in 0..t {
                        let mut q = 0.0;
                        for j in 0..d {
                            let v = y[(r, j)];
                            q += v * v;
                        }
                        out[r * k + s] = konst[s] - 0.5 * q;
                    }
                }
            }
        }
    }

    /// T x K log emission densities of one raw sequence (row-major T x D).
    pub fn log_emissions(&self, x: &[f64]) -> Result<Vec<f64>> {
        if !x.len().is_multiple_of(self.dim) || x.is_empty() {
            return Err(HmmError::Dimension { what: "frames (multiple of dim)", expected: self.dim, got: x.len() });
        }
        let Derived { center, terms, .. } = self.derived()?;
        let z = self.prepare(x, center);
        let mut out = Vec::new();
        self.log_emissions_prepared(&z, x.len() / self.dim, terms, center, &mut out);
        Ok(out)
    }

    /// Total log-likelihood of the sequences (hmmlearn `score`).
    pub fn score(&self, seqs: &Sequences) -> Result<f64> {
        self.check_dim(seqs)?;
        let Derived { center, terms, chain } = self.derived()?;
        let mut state = ForwardState::new(self.n_states);
        Ok(FitScratch::with(|FitScratch { z, logb, lattice, .. }| {
            let mut total = 0.0;
            for i in 0..seqs.len() {
                self.log_emissions_blocked(seqs.get(i), terms, center, z, logb);
                total += forward_log_likelihood(chain, logb, &mut state, lattice);
            }
            total
        }))
    }

    /// Log-likelihood per frame: [`GaussianHmm::score`] divided by the number of frames.
    pub fn score_per_frame(&self, seqs: &Sequences) -> Result<f64> {
        Ok(self.score(seqs)? / seqs.frames() as f64)
    }

    /// Log-likelihood and posterior state probabilities (T x K, all sequences stacked), as
    /// hmmlearn's `score_samples`.
    pub fn score_samples(&self, seqs: &Sequences) -> Result<(f64, Vec<f64>)> {
        self.check_dim(seqs)?;
        let Derived { center, terms, chain } = self.derived()?;
        let mut post = vec![0.0; seqs.frames() * self.n_states];
        let total = FitScratch::with(|FitScratch { z, logb, lattice, .. }| {
            let mut total = 0.0;
            let mut at = 0;
            for i in 0..seqs.len() {
                self.log_emissions_blocked(seqs.get(i), terms, center, z, logb);
                let gamma = &mut post[at..at + logb.len()];
                total += forward_backward(chain, logb, lattice, gamma, None, false);
                at += logb.len();
            }
            total
        });
        Ok((total, post))
    }

    /// Most probable state path (Viterbi) of every sequence, stacked, and the sum of their joint
    /// log-probabilities (hmmlearn `decode`).
    pub fn decode(&self, seqs: &Sequences) -> Result<(f64, Vec<usize>)> {
        self.check_dim(seqs)?;
        let Derived { center, terms, chain } = self.derived()?;
        let mut path = Vec::new();
        let mut all = Vec::with_capacity(seqs.frames());
        let total = FitScratch::with(|FitScratch { z, logb, lattice, .. }| {
            let mut total = 0.0;
            for i in 0..seqs.len() {
                let x = seqs.get(i);
                let rows = x.len() / self.dim;
                let d = self.dim;
                if viterbi_blocks_apply(chain) && rows >= PIPELINE_ROWS && rayon::current_num_threads() > 1 {
                    // Emissions a block at a time, those of the back made on a second thread of
                    // the pool while this one decodes from the front.
                    let produce = |b: usize, out: &mut [f64]| {
                        let (first, n) = (b * SCORE_BLOCK, out.len() / self.n_states);
                        BLOCK_SCRATCH.with(|z| {
                            let z = &mut z.borrow_mut();
                            self.prepare_into(&x[first * d..(first + n) * d], center, z);
                            self.log_emissions_into(z, terms, center, out);
                        })
                    };
                    total += viterbi_dense_pipelined(chain, rows, SCORE_BLOCK, lattice, &mut path, logb, &produce);
                } else if viterbi_blocks_apply(chain) && rows < PARALLEL_ROWS {
                    // Emissions a block at a time, each decoded while it is in cache.
                    total += viterbi_dense_blocks(chain, rows, SCORE_BLOCK, lattice, &mut path, |start, out| {
                        let n = out.len() / self.n_states;
                        self.prepare_into(&x[start * d..(start + n) * d], center, z);
                        self.log_emissions_into(z, terms, center, out);
                    });
                } else {
                    self.log_emissions_blocked(x, terms, center, z, logb);
                    total += viterbi(chain, logb, &mut path, lattice);
                }
                all.extend_from_slice(&path);
            }
            total
        });
        Ok((total, all))
    }

    /// Joint log-probability of observations and a given state path (one sequence).
    pub fn path_log_probability(&self, x: &[f64], path: &[usize]) -> Result<f64> {
        let logb = self.log_emissions(x)?;
        let k = self.n_states;
        if path.len() * k != logb.len() {
            return Err(HmmError::Dimension { what: "path length", expected: logb.len() / k, got: path.len() });
        }
        let mut lp = self.startprob[path[0]].ln() + logb[path[0]];
        for t in 1..path.len() {
            lp += self.transmat[path[t - 1] * k + path[t]].ln() + logb[t * k + path[t]];
        }
        Ok(lp)
    }

    /// Baum-Welch training on `seqs` (hmmlearn `fit`), starting from the current parameters for every
    /// group that `config.initialize` leaves out.
    pub fn fit(&mut self, seqs: &Sequences, config: &TrainConfig, prior: &GaussianPrior) -> Result<FitReport> {
        self.check_dim(seqs)?;
        config.validate()?;
        let (k, d) = (self.n_states, self.dim);
        // Data statistics: centre (for the expansion) and variance (for the floor).
        let n = seqs.frames() as f64;
        let mut center = vec![0.0; d];
        for row in seqs.all().chunks_exact(d) {
            for j in 0..d {
                center[j] += row[j];
            }
        }
        center.iter_mut().for_each(|c| *c /= n);
        let mut data_var = vec![0.0; d];
        for row in seqs.all().chunks_exact(d) {
            for j in 0..d {
                data_var[j] += (row[j] - center[j]).powi(2);
            }
        }
        data_var.iter_mut().for_each(|v| *v /= n);
        let floor: Vec<f64> =
            data_var.iter().map(|v| (prior.relative_variance_floor * v).max(prior.min_variance)).collect();
        self.initialize(seqs, config, &floor, &data_var)?;
        self.cache = std::sync::OnceLock::new();

        // The E-step works on the whole data at once: emissions and statistics as products over
        // fixed blocks of frames (in parallel, summed in block order, so the result does not
        // depend on the number of threads), forward-backward in parallel over sequences.
        let full = self.covariance == Covariance::Full;
        // (On the pool only when some phase will use it: several sequences or blocks of frames.)
        let pooled = config.parallel && (seqs.len() > 1 || seqs.frames() > ROW_BLOCK);
        // (Read here, on the caller's thread, where tests override it.)
        let whole_limit = prepared_whole_bytes();
        FitScratch::with(|scratch| {
            in_pool(pooled, || {
                let FitScratch { z, logb, gamma, emit, shift, pool, .. } = scratch;
                let n = seqs.frames();
                // The data the products read, a block of ROW_BLOCK frames at a time: the prepared
                // copy of the whole data when it is small (prepared once), otherwise the data itself,
                // each block prepared as it is read (see `with_prepared`).
                // (Both are D values per frame, in blocks of whole groups of lanes.)
                let whole = self.prepared_len(n) * 8 <= whole_limit;
                let x = if whole {
                    self.prepare_all(seqs.all(), &center, z, config.parallel);
                    &z[..]
                } else {
                    seqs.all()
                };
                let st = scaled_stride(&self.chain());
                // (Every value is written before it is read: the emissions and the posteriors of each
                // iteration fill them whole.)
                for (v, len) in [(&mut *logb, n * k), (&mut *gamma, n * k), (&mut *emit, n * st), (&mut *shift, n)] {
                    grow_zeroed(v, len);
                }
                let pool = pool.get_or_insert_with(LatticePool::new);
                let mut report = FitReport::new();
                // Per-iteration buffers, kept across iterations: the emission terms, the statistics
                // of each block of frames and their sum.
                let mut terms = None;
                let mut parts = vec![GaussianStats::default(); n.div_ceil(ROW_BLOCK)];
                let mut acc = GaussianStats::default();
                loop {
                    let chain = self.chain();
                    let previous = terms.take();
                    let terms = terms.insert(self.terms_reusing(&center, previous)?);
                    let prepared = |rows: &[f64], f: &mut dyn FnMut(&[f64])| {
                        if whole { f(rows) } else { self.with_prepared(rows, &center, f) }
                    };
                    // Log emissions, then (unless the chain goes straight to the banded pass)
                    // the scaled pass's emission factors while the block is in cache.
                    type Block<'a> = (((&'a mut [f64], &'a [f64]), &'a mut [f64]), &'a mut [f64]);
                    let factors = !chain.banded_pass();
                    let emissions = |(((out, rows), e), m): Block| {
                        prepared(rows, &mut |z| self.log_emissions_into(z, terms, &center, out));
                        if factors {
                            emission_factors(out, k, st, e, m);
                        }
                    };
                    // (Threads only for more than one block: waking them costs more than a short sequence.)
                    let parallel = config.parallel && n > ROW_BLOCK;
                    if parallel {
                        logb.par_chunks_mut(ROW_BLOCK * k)
                            .zip(x.par_chunks(ROW_BLOCK * d))
                            .zip(emit.par_chunks_mut(ROW_BLOCK * st))
                            .zip(shift.par_chunks_mut(ROW_BLOCK))
                            .for_each(emissions);
                    } else {
                        logb.chunks_mut(ROW_BLOCK * k)
                            .zip(x.chunks(ROW_BLOCK * d))
                            .zip(emit.chunks_mut(ROW_BLOCK * st))
                            .zip(shift.chunks_mut(ROW_BLOCK))
                            .for_each(emissions);
                    }
                    let stats =
                        forward_backward_all(&chain, seqs.bounds(), logb, emit, shift, gamma, config.parallel, pool)?;
                    let block_stats = |((rows, g), out): ((&[f64], &[f64]), &mut GaussianStats)| {
                        prepared(rows, &mut |z| gaussian_stats(z, g, k, d, full, out))
                    };
                    if parallel {
                        x.par_chunks(ROW_BLOCK * d)
                            .zip(gamma.par_chunks(ROW_BLOCK * k))
                            .zip(parts.par_iter_mut())
                            .for_each(block_stats);
                    } else {
                        x.chunks(ROW_BLOCK * d)
                            .zip(gamma.chunks(ROW_BLOCK * k))
                            .zip(parts.iter_mut())
                            .for_each(block_stats);
                    }
                    // Summed in block order (one block: its statistics as they are).
                    let total = if parts.len() == 1 {
                        &parts[0]
                    } else {
                        acc.reset(k, d, full);
                        for s in &parts {
                            acc.add(s);
                        }
                        &acc
                    };
                    update_chain(&mut self.startprob, &mut self.transmat, &stats.start, &stats.trans, config);
                    self.m_step_emissions(total, &center, prior, &floor, config)?;
                    self.cache = std::sync::OnceLock::new();
                    if report.record(stats.log_likelihood, config) {
                        break;
                    }
                }
                Ok(report)
            })
        })
    }

    fn m_step_emissions(
        &mut self,
        acc: &GaussianStats,
        center: &[f64],
        prior: &GaussianPrior,
        floor: &[f64],
        config: &TrainConfig,
    ) -> Result<()> {
        let (k, d) = (self.n_states, self.dim);
        let (w, cw, cp, mp) = (prior.means_weight, prior.covars_weight, prior.covars_prior, prior.means_prior);
        let mut mu_c = vec![0.0; d];
        for s in 0..k {
            let post = acc.post[s];
            if post < 1e-10 {
                continue; // no mass: keep this state's parameters
            }
            let obs = acc.obs(s, d);
            let means = &self.means[s * d..(s + 1) * d];
            if config.update.means {
                for ((m, &o), &c) in mu_c.iter_mut().zip(obs).zip(center) {
                    *m = (w * (mp - c) + o) / (w + post);
                }
            } else {
                for ((m, &mean), &c) in mu_c.iter_mut().zip(means).zip(center) {
                    *m = mean - c;
                }
            }
            if config.update.covars {
                match self.covariance {
                    Covariance::Diagonal => {
                        let obs2 = acc.obs2(s, d);
                        let c_d = ((cw - 1.0).max(0.0) + post).max(1e-5);
                        let vars = &mut self.covars[s * d..(s + 1) * d];
                        let terms = mu_c.iter().zip(obs).zip(obs2).zip(center).zip(floor);
                        for (var, ((((&m, &o), &o2), &c), &f)) in vars.iter_mut().zip(terms) {
                            let md = m - (mp - c);
                            let c_n = w * md * md + o2 - 2.0 * m * o + m * m * post;
                            *var = ((cp + c_n) / c_d).max(f);
                        }
                    }
                    Covariance::Full => {
                        let sxx = &acc.obs_outer[s * d * d..(s + 1) * d * d];
                        let den = (cw - d as f64).max(0.0) + post;
                        let cov = &mut self.covars[s * d * d..(s + 1) * d * d];
                        for i in 0..d {
                            for j in 0..d {
                                let mdi = mu_c[i] - (prior.means_prior - center[i]);
                                let mdj = mu_c[j] - (prior.means_prior - center[j]);
                                let c_n = w * mdi * mdj + sxx[i * d + j] - obs[i] * mu_c[j] - mu_c[i] * obs[j]
                                    + mu_c[i] * mu_c[j] * post;
                                cov[i * d + j] = (cp + c_n) / den;
                            }
                        }
                        make_positive_definite(cov, d, floor).ok_or(HmmError::NotPositiveDefinite { state: s })?;
                    }
                }
            }
            for ((mean, &m), &c) in self.means[s * d..(s + 1) * d].iter_mut().zip(&mu_c).zip(center) {
                *mean = m + c;
            }
        }
        Ok(())
    }

    /// First values of the parameter groups `config.initialize` names.
    fn initialize(&mut self, seqs: &Sequences, config: &TrainConfig, floor: &[f64], data_var: &[f64]) -> Result<()> {
        let init = config.initialize;
        let (k, d) = (self.n_states, self.dim);
        let mean_len = seqs.frames() as f64 / seqs.len() as f64;
        if init.start || init.trans {
            let (s, t) = self.topology.initial_chain(k, (mean_len / k as f64).max(1.0));
            if init.start {
                self.startprob = s;
            }
            if init.trans {
                self.transmat = t;
            }
        }
        if !(init.means || init.covars) {
            return Ok(());
        }
        let strategy = match config.init {
            InitStrategy::Auto if self.topology == Topology::Ergodic => InitStrategy::KMeans,
            InitStrategy::Auto => InitStrategy::TimePartition,
            other => other,
        };
        // Assign every frame to a state.
        let labels: Vec<usize> = match strategy {
            InitStrategy::KMeans => {
                let (_, labels) = kmeans(seqs.all(), d, k, config.seed, 50);
                if self.topology == Topology::Ergodic && (init.start || init.trans) {
                    // Chain from the label sequences, with one pseudo-count per entry.
                    let mut starts = vec![1.0; k];
                    let mut counts = vec![1.0; k * k];
                    let mut at = 0;
                    for i in 0..seqs.len() {
                        let len = seqs.length(i);
                        starts[labels[at]] += 1.0;
                        for t in at + 1..at + len {
                            counts[labels[t - 1] * k + labels[t]] += 1.0;
                        }
                        at += len;
                    }
                    if init.start {
                        let s: f64 = starts.iter().sum();
                        self.startprob = starts.iter().map(|v| v / s).collect();
                    }
                    if init.trans {
                        for i in 0..k {
                            let s: f64 = counts[i * k..(i + 1) * k].iter().sum();
                            for j in 0..k {
                                self.transmat[i * k + j] = counts[i * k + j] / s;
                            }
                        }
                    }
                }
                labels
            }
            _ => {
                let mut labels = Vec::with_capacity(seqs.frames());
                for i in 0..seqs.len() {
                    let len = seqs.length(i);
                    labels.extend((0..len).map(|t| (t * k / len).min(k - 1)));
                }
                labels
            }
        };
        // Per-state moments; a state with no frames takes the frame nearest its share of each sequence.
        let mut count = vec![0.0; k];
        let mut sum = vec![0.0; k * d];
        let mut sum2 = vec![0.0; k * d * if self.covariance == Covariance::Full { d } else { 1 }];
        let frames = seqs.all();
        let add = |s: usize, row: &[f64], count: &mut Vec<f64>, sum: &mut Vec<f64>, sum2: &mut Vec<f64>| {
            count[s] += 1.0;
            for j in 0..d {
                sum[s * d + j] += row[j];
            }
            match self.covariance {
                Covariance::Diagonal => {
                    for j in 0..d {
                        sum2[s * d + j] += row[j] * row[j];
                    }
                }
                Covariance::Full => {
                    for i in 0..d {
                        for j in 0..d {
                            sum2[s * d * d + i * d + j] += row[i] * row[j];
                        }
                    }
                }
            }
        };
        for (t, &s) in labels.iter().enumerate() {
            add(s, &frames[t * d..(t + 1) * d], &mut count, &mut sum, &mut sum2);
        }
        for s in 0..k {
            if count[s] == 0.0 {
                // Sequences shorter than the number of states: borrow the proportionally placed frame.
                let len = seqs.length(0);
                let t = (s * len / k).min(len - 1);
                add(s, &seqs.get(0)[t * d..(t + 1) * d], &mut count, &mut sum, &mut sum2);
            }
        }
        for s in 0..k {
            let n = count[s];
            let mu: Vec<f64> = (0..d).map(|j| sum[s * d + j] / n).collect();
            if init.means {
                self.means[s * d..(s + 1) * d].copy_from_slice(&mu);
            }
            if init.covars {
                // Few frames give poor variances: shrink towards the data variance.
                let shrink = (n / (n + 2.0)).clamp(0.0, 1.0);
                match self.covariance {
                    Covariance::Diagonal => {
                        for j in 0..d {
                            let v = (sum2[s * d + j] / n - mu[j] * mu[j]).max(0.0);
                            self.covars[s * d + j] =
                                (shrink * v + (1.0 - shrink) * data_var[j]).max(floor[j]).max(1e-12);
                        }
                    }
                    Covariance::Full => {
                        let cov = &mut self.covars[s * d * d..(s + 1) * d * d];
                        for i in 0..d {
                            for j in 0..d {
                                let v = sum2[s * d * d + i * d + j] / n - mu[i] * mu[j];
                                cov[i * d + j] = shrink * v + if i == j { (1.0 - shrink) * data_var[i] } else { 0.0 };
                            }
                        }
                        let floors: Vec<f64> = floor.iter().map(|f| f.max(1e-12)).collect();
                        make_positive_definite(cov, d, &floors).ok_or(HmmError::NotPositiveDefinite { state: s })?;
                    }
                }
            }
        }
        Ok(())
    }

    /// Draws `n` frames (row-major n x D) and their states from the model, seeded.
    pub fn sample(&self, n: usize, seed: u64) -> Result<(Vec<f64>, Vec<usize>)> {
        let (k, d) = (self.n_states, self.dim);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let chol: Vec<Option<Mat<f64>>> = match self.covariance {
            Covariance::Diagonal => vec![None; k],
            Covariance::Full => (0..k)
                .map(|s| {
                    cholesky_lower(&self.covars[s * d * d..(s + 1) * d * d], d)
                        .map(Some)
                        .ok_or(HmmError::NotPositiveDefinite { state: s })
                })
                .collect::<Result<_>>()?,
        };
        let mut states = Vec::with_capacity(n);
        let mut obs = Vec::with_capacity(n * d);
        let mut z = vec![0.0; d];
        for t in 0..n {
            let s = if t == 0 {
                draw(&self.startprob, &mut rng)
            } else {
                draw(&self.transmat[states[t - 1] * k..(states[t - 1] + 1) * k], &mut rng)
            };
            states.push(s);
            for v in z.iter_mut() {
                *v = StandardNormal.sample(&mut rng);
            }
            for j in 0..d {
                let noise = match &chol[s] {
                    None => self.covars[s * d + j].sqrt() * z[j],
                    Some(l) => (0..=j).map(|i| l[(j, i)] * z[i]).sum(),
                };
                obs.push(self.means[s * d + j] + noise);
            }
        }
        Ok((obs, states))
    }

    /// Deterministic generation (Inamura et al. 2004): the most probable chain of states from the
    /// most probable start, each held for its expected duration `1/(1 − a_ii)` and emitting its mean,
    /// then smoothed by a Catmull-Rom spline through the state means at the centre of their intervals.
    ///
    /// `length = None` gives the model's natural length; otherwise durations are scaled to `length`
    /// frames. The chain stops at an absorbing state or when it would revisit a state.
    pub fn generate(&self, length: Option<usize>) -> Result<Vec<f64>> {
        self.generate_chain(argmax(&self.startprob), length)
    }

    /// Deterministic continuation (Inamura's generation from the present): the chain of
    /// [`GaussianHmm::generate`] started in the most probable current state of `posterior`, whose
    /// expected (memoryless) duration is the time left in it; `length = None` gives the natural
    /// length of the rest.
    pub fn generate_from(&self, posterior: &[f64], length: Option<usize>) -> Result<Vec<f64>> {
        check_posterior(posterior, self.n_states)?;
        self.generate_chain(argmax(posterior), length)
    }

    /// The chain of states deterministic generation follows from `start`: from each state, its most
    /// probable successor other than itself (the lower index on ties), until an absorbing state or a
    /// state already in the chain.
    pub fn likely_chain(&self, start: usize) -> Vec<usize> {
        let k = self.n_states;
        let mut order = Vec::new();
        let mut visited = vec![false; k];
        let mut s = start.min(k - 1);
        loop {
            visited[s] = true;
            order.push(s);
            let row = &self.transmat[s * k..(s + 1) * k];
            let next =
                (0..k).filter(|&j| j != s && row[j] > 0.0).max_by(|&a, &b| row[a].total_cmp(&row[b]).then(b.cmp(&a)));
            match next {
                Some(j) if !visited[j] => s = j,
                _ => break,
            }
        }
        order
    }

    fn generate_chain(&self, start: usize, length: Option<usize>) -> Result<Vec<f64>> {
        let (k, d) = (self.n_states, self.dim);
        let order = self.likely_chain(start);
        let mut durations: Vec<f64> = order
            .iter()
            .map(|&s| {
                let stay = self.transmat[s * k + s];
                if stay < 1.0 { 1.0 / (1.0 - stay) } else { f64::NAN }
            })
            .collect();
        // Absorbing states last as long as the average transient state (one frame if none is).
        let finite: Vec<f64> = durations.iter().copied().filter(|v| v.is_finite()).collect();
        let typical = if finite.is_empty() { 1.0 } else { finite.iter().sum::<f64>() / finite.len() as f64 };
        for v in durations.iter_mut().filter(|v| !v.is_finite()) {
            *v = typical;
        }
        let natural: f64 = durations.iter().sum();
        let total = match length {
            Some(0) => return Err(HmmError::InvalidConfig("generation length must be at least 1".into())),
            Some(n) => n,
            None => natural.round().max(1.0) as usize,
        };
        let scale = total as f64 / natural;
        let mut centers = Vec::with_capacity(order.len());
        let mut t0 = 0.0;
        for dur in &durations {
            centers.push(t0 + 0.5 * dur * scale);
            t0 += dur * scale;
        }
        let key = |i: usize| &self.means[order[i] * d..(order[i] + 1) * d];
        let m = order.len();
        let mut out = Vec::with_capacity(total * d);
        for f in 0..total {
            let t = f as f64 + 0.5;
            if m == 1 || t <= centers[0] {
                out.extend_from_slice(key(0));
                continue;
            }
            if t >= centers[m - 1] {
                out.extend_from_slice(key(m - 1));
                continue;
            }
            let i = centers.partition_point(|&c| c <= t) - 1;
            let u = (t - centers[i]) / (centers[i + 1] - centers[i]);
            let (p0, p1, p2, p3) = (key(i.saturating_sub(1)), key(i), key(i + 1), key((i + 2).min(m - 1)));
            let (u2, u3) = (u * u, u * u * u);
            for j in 0..d {
                // Catmull-Rom with end tangents clamped by repeating the end key.
                let v = 0.5
                    * (2.0 * p1[j]
                        + (-p0[j] + p2[j]) * u
                        + (2.0 * p0[j] - 5.0 * p1[j] + 4.0 * p2[j] - p3[j]) * u2
                        + (-p0[j] + 3.0 * p1[j] - 3.0 * p2[j] + p3[j]) * u3);
                out.push(v);
            }
        }
        Ok(out)
    }

    /// Expected observations of the next `frames` frames given the current state distribution
    /// `posterior` (e.g. [`ForwardFilter::state_posterior`]): the state distribution is propagated
    /// through the transition matrix, `p_{t+1} = p_t A`, and each frame is `Σ_s p_t(s) μ_s`, the
    /// conditional mean of the observation (row-major, `frames x D`).
    pub fn continuation(&self, posterior: &[f64], frames: usize) -> Result<Vec<f64>> {
        let (k, d) = (self.n_states, self.dim);
        check_posterior(posterior, k)?;
        let mut p = posterior.to_vec();
        let mut next = vec![0.0; k];
        let mut out = Vec::with_capacity(frames * d);
        for _ in 0..frames {
            next.fill(0.0);
            for i in 0..k {
                if p[i] == 0.0 {
                    continue;
                }
                for j in 0..k {
                    next[j] += p[i] * self.transmat[i * k + j];
                }
            }
            std::mem::swap(&mut p, &mut next);
            let at = out.len();
            out.resize(at + d, 0.0);
            for s in 0..k {
                if p[s] > 0.0 {
                    for (o, m) in out[at..].iter_mut().zip(&self.means[s * d..(s + 1) * d]) {
                        *o += p[s] * m;
                    }
                }
            }
        }
        Ok(out)
    }

    /// Expected number of frames until the chain has passed its last state, from the state
    /// distribution `posterior`, for chains that only move forward (left-to-right topologies): each
    /// state lasts its expected duration `1/(1 − a_ii)`, an absorbing state the average duration of
    /// the others (as [`GaussianHmm::generate`] does). `None` for chains that can move backwards.
    pub fn expected_remaining(&self, posterior: &[f64]) -> Result<Option<f64>> {
        let k = self.n_states;
        check_posterior(posterior, k)?;
        for i in 0..k {
            for j in 0..i {
                if self.transmat[i * k + j] > 0.0 {
                    return Ok(None);
                }
            }
        }
        let stays: Vec<f64> = (0..k).map(|i| self.transmat[i * k + i]).collect();
        let transient: Vec<f64> = stays.iter().filter(|&&a| a < 1.0).map(|a| 1.0 / (1.0 - a)).collect();
        let typical = if transient.is_empty() { 1.0 } else { transient.iter().sum::<f64>() / transient.len() as f64 };
        // T_i: expected frames from entering state i to the end, T_i = D_i + Σ_{j>i} P(i→j | leave i) T_j.
        let mut t = vec![0.0; k];
        for i in (0..k).rev() {
            let stay = stays[i];
            if stay >= 1.0 {
                t[i] = typical;
                continue;
            }
            let leave = 1.0 - stay;
            let onward: f64 = (i + 1..k).map(|j| self.transmat[i * k + j] / leave * t[j]).sum();
            t[i] = 1.0 / leave + onward;
        }
        Ok(Some(posterior.iter().zip(&t).map(|(p, ti)| p * ti).sum()))
    }

    /// An incremental forward filter over this model: push frames one at a time and read the
    /// running log-likelihood and state posterior (for on-line and early recognition).
    pub fn filter(&self) -> Result<ForwardFilter> {
        let (k, d) = (self.n_states, self.dim);
        let mut konst = vec![0.0; k];
        let mut prec = Vec::new();
        let mut linv = Vec::new();
        match self.covariance {
            Covariance::Diagonal => {
                prec = self.covars.iter().map(|v| 1.0 / v).collect();
                for s in 0..k {
                    konst[s] = -0.5
                        * (d as f64 * LN_2PI + self.covars[s * d..(s + 1) * d].iter().map(|v| v.ln()).sum::<f64>());
                }
            }
            Covariance::Full => {
                for s in 0..k {
                    let l = cholesky_lower(&self.covars[s * d * d..(s + 1) * d * d], d)
                        .ok_or(HmmError::NotPositiveDefinite { state: s })?;
                    let logdet: f64 = (0..d).map(|i| 2.0 * l[(i, i)].ln()).sum();
                    let mut inv = Mat::<f64>::identity(d, d);
                    faer::linalg::triangular_solve::solve_lower_triangular_in_place(l.as_ref(), inv.as_mut(), Par::Seq);
                    for i in 0..d {
                        for j in 0..d {
                            linv.push(inv[(i, j)]);
                        }
                    }
                    konst[s] = -0.5 * (d as f64 * LN_2PI + logdet);
                }
            }
        }
        Ok(ForwardFilter {
            chain: self.chain(),
            dim: d,
            means: self.means.clone(),
            prec,
            linv,
            konst,
            state: ForwardState::new(k),
            logb: vec![0.0; k],
            diff: vec![0.0; d],
            log_likelihood: 0.0,
            frames: 0,
        })
    }
}

/// Incremental forward filter of a [`GaussianHmm`] (no allocation per frame).
#[derive(Debug, Clone)]
pub struct ForwardFilter {
    chain: Chain,
    dim: usize,
    means: Vec<f64>,
    prec: Vec<f64>,
    linv: Vec<f64>,
    konst: Vec<f64>,
    state: ForwardState,
    logb: Vec<f64>,
    diff: Vec<f64>,
    log_likelihood: f64,
    frames: usize,
}

impl ForwardFilter {
    /// Adds one frame; returns the log-likelihood of all frames so far.
    ///
    /// A frame of the wrong size or with NaN/Inf is a typed error and leaves the filter unchanged.
    pub fn push(&mut self, frame: &[f64]) -> Result<f64> {
        let (k, d) = (self.chain.k, self.dim);
        if frame.len() != d {
            return Err(HmmError::Dimension { what: "frame", expected: d, got: frame.len() });
        }
        if let Some(i) = frame.iter().position(|v| !v.is_finite()) {
            return Err(HmmError::NonFinite { what: "frame", index: i });
        }
        for s in 0..k {
            let mu = &self.means[s * d..(s + 1) * d];
            let q = if self.linv.is_empty() {
                let p = &self.prec[s * d..(s + 1) * d];
                (0..d).map(|j| (frame[j] - mu[j]).powi(2) * p[j]).sum::<f64>()
            } else {
                for j in 0..d {
                    self.diff[j] = frame[j] - mu[j];
                }
                let l = &self.linv[s * d * d..(s + 1) * d * d];
                let mut q = 0.0;
                for i in 0..d {
                    let y: f64 = (0..=i).map(|j| l[i * d + j] * self.diff[j]).sum();
                    q += y * y;
                }
                q
            };
            self.logb[s] = self.konst[s] - 0.5 * q;
        }
        let step = forward_step(&self.chain, &mut self.state, &self.logb, self.frames == 0);
        self.log_likelihood += step;
        self.frames += 1;
        Ok(self.log_likelihood)
    }

    /// Log-likelihood of the frames pushed so far (0 before the first).
    pub fn log_likelihood(&self) -> f64 {
        self.log_likelihood
    }

    /// Log-likelihood divided by the number of frames (comparable across prefix lengths).
    pub fn normalized_log_likelihood(&self) -> f64 {
        if self.frames == 0 { 0.0 } else { self.log_likelihood / self.frames as f64 }
    }

    /// Frames pushed so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Posterior of the current state given the frames so far (filtering distribution).
    pub fn state_posterior(&self) -> &[f64] {
        &self.state.alpha
    }

    /// Starts over (no frames).
    pub fn reset(&mut self) {
        self.frames = 0;
        self.log_likelihood = 0.0;
        self.state = ForwardState::new(self.chain.k);
    }
}

/// Sufficient statistics of the emissions: per state the posterior mass and the weighted sums of
/// the prepared data (diagonal: per state Σγx̃² then Σγx̃, 2D values, as [`lanes::stats`] writes
/// them; full: Σγx̃ and Σγx̃x̃ᵀ). Kept between iterations (training refills them in place).
#[derive(Debug, Clone, Default)]
pub(crate) struct GaussianStats {
    full: bool,
    post: Vec<f64>,
    moments: Vec<f64>,
    obs_outer: Vec<f64>,
    /// The diagonal kernel's scratch.
    lanes: lanes::StatsScratch,
}

impl GaussianStats {
    /// Sized for K states of D dimensions, all zero.
    fn reset(&mut self, k: usize, d: usize, full: bool) {
        self.full = full;
        for (v, n) in [(&mut self.post, k), (&mut self.moments, if full { k * d } else { 2 * k * d })] {
            v.clear();
            v.resize(n, 0.0);
        }
        self.obs_outer.clear();
        if full {
            self.obs_outer.resize(k * d * d, 0.0);
        }
    }

    /// Σγx̃ of state s.
    fn obs(&self, s: usize, d: usize) -> &[f64] {
        if self.full { &self.moments[s * d..(s + 1) * d] } else { &self.moments[(2 * s + 1) * d..(2 * s + 2) * d] }
    }

    /// Σγx̃² of state s (diagonal statistics).
    fn obs2(&self, s: usize, d: usize) -> &[f64] {
        &self.moments[2 * s * d..(2 * s + 1) * d]
    }

    fn add(&mut self, o: &GaussianStats) {
        for (a, b) in self.post.iter_mut().zip(&o.post) {
            *a += b;
        }
        for (a, b) in self.moments.iter_mut().zip(&o.moments) {
            *a += b;
        }
        for (a, b) in self.obs_outer.iter_mut().zip(&o.obs_outer) {
            *a += b;
        }
    }
}

/// The statistics of one block of frames (prepared data `z`, posteriors `gamma`) into `s`.
fn gaussian_stats(z: &[f64], gamma: &[f64], k: usize, d: usize, full: bool, s: &mut GaussianStats) {
    let t = gamma.len() / k;
    s.reset(k, d, full);
    for row in gamma.chunks_exact(k) {
        for (p, g) in s.post.iter_mut().zip(row) {
            *p += g;
        }
    }
    if full {
        let g = MatRef::from_row_major_slice(gamma, t, k);
        let x = MatRef::from_row_major_slice(&z[..t * d], t, d);
        matmul(MatMut::from_row_major_slice_mut(&mut s.moments, k, d), Accum::Replace, g.transpose(), x, 1.0, Par::Seq);
        clear_upper_simd_state();
        let mut weighted = vec![0.0; t * d];
        for st in 0..k {
            for r in 0..t {
                let w = gamma[r * k + st];
                for j in 0..d {
                    weighted[r * d + j] = w * z[r * d + j];
                }
            }
            let wm = MatRef::from_row_major_slice(&weighted, t, d);
            let out = MatMut::from_row_major_slice_mut(&mut s.obs_outer[st * d * d..(st + 1) * d * d], d, d);
            matmul(out, Accum::Replace, x.transpose(), wm, 1.0, Par::Seq);
            clear_upper_simd_state();
        }
    } else {
        lanes::stats(z, gamma, k, d, &mut s.lanes, &mut s.moments);
    }
}

/// Lower Cholesky factor of a row-major symmetric matrix, `None` if it is not positive definite.
pub(crate) fn cholesky_lower(a: &[f64], d: usize) -> Option<Mat<f64>> {
    let m = Mat::<f64>::from_fn(d, d, |i, j| a[i * d + j]);
    let llt = m.llt(Side::Lower).ok()?;
    let l = llt.L().to_owned();
    if (0..d).all(|i| l[(i, i)].is_finite() && l[(i, i)] > 0.0) { Some(l) } else { None }
}

/// Symmetrises `cov`, raises its diagonal to `floor`, and adds a growing ridge until it factors.
fn make_positive_definite(cov: &mut [f64], d: usize, floor: &[f64]) -> Option<()> {
    for i in 0..d {
        for j in 0..i {
            let v = 0.5 * (cov[i * d + j] + cov[j * d + i]);
            cov[i * d + j] = v;
            cov[j * d + i] = v;
        }
        cov[i * d + i] = cov[i * d + i].max(floor[i]);
    }
    if cholesky_lower(cov, d).is_some() {
        return Some(());
    }
    let trace: f64 = (0..d).map(|i| cov[i * d + i]).sum::<f64>() / d as f64;
    let mut ridge = (trace * 1e-9).max(1e-12);
    for _ in 0..30 {
        for i in 0..d {
            cov[i * d + i] += ridge;
        }
        if cholesky_lower(cov, d).is_some() {
            return Some(());
        }
        ridge *= 10.0;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::{Tolerance, TrainConfig};

    thread_local! {
        /// Overrides [`PREPARED_WHOLE_BYTES`] on this thread.
        pub(super) static PREPARED_WHOLE_OVERRIDE: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
    }

    #[test]
    fn training_on_blocks_prepared_as_read_equals_training_on_a_prepared_copy() {
        // Two sequences over three blocks of frames, both covariance types, ergodic and
        // left-to-right: the two ways of preparing the data give the same models bit for bit.
        let d = 6;
        let x: Vec<f64> = (0..2600 * d)
            .map(|i| {
                let (t, j) = ((i / d) as f64, (i % d) as f64);
                (t * (0.02 + 0.01 * j)).sin() * (1.0 + j) + ((i * 7919) % 101) as f64 * 0.01
            })
            .collect();
        let seqs = Sequences::new(&x, d, &[1500, 1100]).unwrap();
        for covariance in [Covariance::Diagonal, Covariance::Full] {
            for topology in [Topology::Ergodic, Topology::LeftToRight] {
                let config =
                    TrainConfig { max_iter: 4, tolerance: Tolerance::Absolute(-1.0), ..TrainConfig::default() };
                let fit = |limit: usize| {
                    PREPARED_WHOLE_OVERRIDE.set(Some(limit));
                    let mut m = GaussianHmm::new(4, d, covariance, topology).unwrap();
                    let report = m.fit(&seqs, &config, &GaussianPrior::default()).unwrap();
                    PREPARED_WHOLE_OVERRIDE.set(None);
                    (serde_json::to_string(&m).unwrap(), report.history)
                };
                let (whole, by_block) = (fit(usize::MAX), fit(0));
                assert_eq!(whole, by_block, "{covariance:?} {topology:?}");
            }
        }
    }
}
