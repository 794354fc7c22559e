//! Training configuration and the model-independent half of Baum-Welch: the parallel E-step over
//! sequences and the convergence monitor.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use std::sync::Mutex;

use crate::core::{Chain, Lattice, forward_backward, forward_backward_factors, forward_backward_pair, scaled_stride};
use crate::error::{HmmError, Result};

/// Which parameter groups an operation touches (hmmlearn's `params` / `init_params` letters
/// `s`, `t`, `m`/`e`, `c`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamSet {
    /// Start probabilities (`s`).
    pub start: bool,
    /// Transition matrix (`t`).
    pub trans: bool,
    /// Means, or emission probabilities of a categorical model (`m` / `e`).
    pub means: bool,
    /// Covariances (`c`).
    pub covars: bool,
}

impl ParamSet {
    /// Every group.
    pub const ALL: ParamSet = ParamSet { start: true, trans: true, means: true, covars: true };
    /// No group.
    pub const NONE: ParamSet = ParamSet { start: false, trans: false, means: false, covars: false };

    /// Parses hmmlearn's letters (`"stmc"`, `"ste"`, `""`).
    pub fn from_letters(letters: &str) -> Result<Self> {
        let mut set = Self::NONE;
        for c in letters.chars() {
            match c {
                's' => set.start = true,
                't' => set.trans = true,
                'm' | 'e' => set.means = true,
                'c' => set.covars = true,
                other => return Err(HmmError::InvalidConfig(format!("unknown parameter letter '{other}'"))),
            }
        }
        Ok(set)
    }
}

/// How parameters that are to be initialised get their first values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum InitStrategy {
    /// Uniform time partition for left-to-right models, k-means for ergodic ones.
    Auto,
    /// Each sequence cut into `K` equal parts; state `k` learns from part `k`.
    TimePartition,
    /// k-means++ on all frames (seeded).
    KMeans,
}

/// When Baum-Welch stops.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Tolerance {
    /// Stop when the log-likelihood gain of an iteration is below this (hmmlearn's `tol`).
    Absolute(f64),
    /// Stop when the gain is below this fraction of |log-likelihood|.
    Relative(f64),
}

/// Settings of Baum-Welch training shared by all emission models.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Iteration cap (hmmlearn's `n_iter`).
    pub max_iter: usize,
    /// Convergence threshold.
    pub tolerance: Tolerance,
    /// Parameters updated by the M-step (hmmlearn's `params`).
    pub update: ParamSet,
    /// Parameters initialised before training (hmmlearn's `init_params`); the others start from the
    /// model's current values.
    pub initialize: ParamSet,
    /// How initialised parameters are chosen.
    pub init: InitStrategy,
    /// Dirichlet concentration on start probabilities (1 = no prior), as hmmlearn's `startprob_prior`.
    pub start_prior: f64,
    /// Dirichlet concentration on each transition row (1 = no prior), as hmmlearn's `transmat_prior`.
    pub trans_prior: f64,
    /// Seed of k-means and any random initialisation.
    pub seed: u64,
    /// Run the E-step of different sequences on several threads (results do not depend on it).
    pub parallel: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            max_iter: 30,
            tolerance: Tolerance::Relative(1e-6),
            update: ParamSet::ALL,
            initialize: ParamSet::ALL,
            init: InitStrategy::Auto,
            start_prior: 1.0,
            trans_prior: 1.0,
            seed: 0,
            parallel: true,
        }
    }
}

impl TrainConfig {
    /// hmmlearn's defaults (`n_iter=10, tol=1e-2`, everything initialised and updated).
    pub fn hmmlearn() -> Self {
        Self { max_iter: 10, tolerance: Tolerance::Absolute(1e-2), ..Default::default() }
    }

    pub(crate) fn validate(&self) -> Result<()> {
        if self.max_iter == 0 {
            return Err(HmmError::InvalidConfig("max_iter must be at least 1".into()));
        }
        let tol = match self.tolerance {
            Tolerance::Absolute(t) | Tolerance::Relative(t) => t,
        };
        if tol.is_nan() {
            return Err(HmmError::InvalidConfig("tolerance is NaN".into()));
        }
        if !(self.start_prior.is_finite() && self.trans_prior.is_finite()) {
            return Err(HmmError::InvalidConfig("Dirichlet priors must be finite".into()));
        }
        Ok(())
    }
}

/// What a training run did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Total log-likelihood of the data at each iteration, before that iteration's M-step
    /// (hmmlearn's `monitor_.history`).
    pub history: Vec<f64>,
    /// Iterations run.
    pub iterations: usize,
    /// Whether the tolerance was met before the iteration cap.
    pub converged: bool,
}

impl FitReport {
    pub(crate) fn new() -> Self {
        Self { history: Vec::new(), iterations: 0, converged: false }
    }

    /// Records an iteration's log-likelihood; returns whether training should stop.
    pub(crate) fn record(&mut self, ll: f64, config: &TrainConfig) -> bool {
        self.history.push(ll);
        self.iterations += 1;
        if let [.., prev, cur] = self.history[..] {
            let gain = cur - prev;
            let threshold = match config.tolerance {
                Tolerance::Absolute(t) => t,
                Tolerance::Relative(t) => t * prev.abs(),
            };
            if gain < threshold {
                self.converged = true;
                return true;
            }
        }
        self.iterations >= config.max_iter
    }
}

/// Per-sequence result of the E-step.
pub(crate) struct SequenceStats<S> {
    pub log_likelihood: f64,
    pub start: Vec<f64>,
    pub trans: Vec<f64>,
    pub emission: S,
}

/// Sums of an E-step over all sequences.
pub(crate) struct EStep<S> {
    pub log_likelihood: f64,
    pub start: Vec<f64>,
    pub trans: Vec<f64>,
    pub emission: Vec<S>,
}

/// Runs forward-backward on every sequence (in parallel if asked) and sums the chain statistics in
/// sequence order, so the result does not depend on the number of threads.
///
/// `log_emissions(i, out)` fills the T_i x K log emissions of sequence `i`; `accumulate(i, gamma)`
/// returns that sequence's emission statistics from its posteriors.
pub(crate) fn e_step<S, L, A>(
    n_seq: usize,
    chain: &Chain,
    parallel: bool,
    log_emissions: L,
    accumulate: A,
) -> Result<EStep<S>>
where
    S: Send,
    L: Fn(usize, &mut Vec<f64>) + Sync,
    A: Fn(usize, &[f64]) -> S + Sync,
{
    let k = chain.k;
    let one = |i: usize| -> Result<SequenceStats<S>> {
        let mut logb = Vec::new();
        log_emissions(i, &mut logb);
        let mut lattice = Lattice::default();
        let mut gamma = vec![0.0; logb.len()];
        let mut trans = vec![0.0; k * k];
        let ll = forward_backward(chain, &logb, &mut lattice, &mut gamma, Some(&mut trans), false);
        if !ll.is_finite() {
            return Err(HmmError::ZeroProbability { sequence: i });
        }
        let start = gamma[..k].to_vec();
        let emission = accumulate(i, &gamma);
        Ok(SequenceStats { log_likelihood: ll, start, trans, emission })
    };
    let results: Vec<Result<SequenceStats<S>>> = if parallel && n_seq > 1 {
        (0..n_seq).into_par_iter().map(one).collect()
    } else {
        (0..n_seq).map(one).collect()
    };
    let mut out = EStep {
        log_likelihood: 0.0,
        start: vec![0.0; k],
        trans: vec![0.0; k * k],
        emission: Vec::with_capacity(n_seq),
    };
    for r in results {
        let s = r?;
        out.log_likelihood += s.log_likelihood;
        for (a, b) in out.start.iter_mut().zip(&s.start) {
            *a += b;
        }
        for (a, b) in out.trans.iter_mut().zip(&s.trans) {
            *a += b;
        }
        out.emission.push(s.emission);
    }
    Ok(out)
}

/// Forward-backward scratch buffers, one per worker thread, kept across EM iterations so that
/// training does not reallocate (and page-fault) its lattices every iteration.
/// Each thread has two, for sequences run in pairs ([`forward_backward_pair`]).
pub(crate) struct LatticePool(Vec<Mutex<[Lattice; 2]>>);

impl LatticePool {
    pub fn new() -> Self {
        Self((0..rayon::current_num_threads() + 1).map(|_| Mutex::default()).collect())
    }

    /// Runs `f` with this thread's lattices (the calling thread, outside the pool, uses the last).
    fn with_both<R>(&self, f: impl FnOnce(&mut [Lattice; 2]) -> R) -> R {
        let last = self.0.len() - 1;
        let i = rayon::current_thread_index().map_or(last, |i| i.min(last));
        // Uncontended unless the pool grew since `new`; a poisoned lock only means another
        // sequence panicked, and the buffers are scratch.
        let mut guard = self.0[i].lock().unwrap_or_else(|e| e.into_inner());
        f(&mut guard)
    }

    /// Runs `f` with this thread's first lattice.
    fn with<R>(&self, f: impl FnOnce(&mut Lattice) -> R) -> R {
        self.with_both(|[l, _]| f(l))
    }
}

impl LatticePool {
    /// Bytes held by the lattices.
    fn heap_bytes(&self) -> usize {
        let bytes = |m: &Mutex<[Lattice; 2]>| {
            m.lock().unwrap_or_else(|e| e.into_inner()).iter().map(Lattice::heap_bytes).sum::<usize>()
        };
        self.0.iter().map(bytes).sum()
    }
}

/// Whole-data buffers of one Gaussian training run (log emissions, posteriors, emission factors
/// and the lattices; scoring and decoding use some of them, and `z` for a block of prepared
/// data), kept per thread
/// between runs so that repeated fits reuse
/// their pages instead of faulting in fresh ones: from Python, where the allocator returns large
/// freed blocks to the system, that cost as much as two EM iterations of a 12 000-frame fit.
/// At most [`KEEP_SCRATCH_BYTES`] is kept.
#[derive(Default)]
pub(crate) struct FitScratch {
    pub z: Vec<f64>,
    pub logb: Vec<f64>,
    pub gamma: Vec<f64>,
    pub emit: Vec<f64>,
    pub shift: Vec<f64>,
    pub pool: Option<LatticePool>,
    /// One lattice for scoring and decoding on this thread.
    pub lattice: Lattice,
}

/// Most bytes of [`FitScratch`] a thread keeps after a fit (a larger one is freed).
pub(crate) const KEEP_SCRATCH_BYTES: usize = 64 << 20;

impl FitScratch {
    fn heap_bytes(&self) -> usize {
        let v = self.z.capacity() + self.logb.capacity() + self.gamma.capacity() + self.emit.capacity();
        (v + self.shift.capacity()) * 8
            + self.pool.as_ref().map_or(0, LatticePool::heap_bytes)
            + self.lattice.heap_bytes()
    }

    /// Runs `f` with this thread's scratch (a fresh one if a fit is already running on it), then
    /// keeps the scratch for the next fit unless it holds more than [`KEEP_SCRATCH_BYTES`].
    pub fn with<R>(f: impl FnOnce(&mut FitScratch) -> R) -> R {
        thread_local! {
            static SCRATCH: std::cell::RefCell<FitScratch> = std::cell::RefCell::default();
        }
        let mut scratch = SCRATCH.with(|c| std::mem::take(&mut *c.borrow_mut()));
        let out = f(&mut scratch);
        if scratch.heap_bytes() <= KEEP_SCRATCH_BYTES {
            SCRATCH.with(|c| *c.borrow_mut() = scratch);
        }
        out
    }
}

/// Runs `f` (a fit's iterations) on a thread of the pool when `parallel` and the caller is not
/// one, so that the parallel phases of every iteration start from a pool thread. From outside the
/// pool each phase would hand its work to the pool and sleep until woken, several times per
/// iteration; on the benchmark VM that cost 5 % of case A's iterations and 15-20 % of case B's
/// first fit (`benches/README.md`). The caller's buffers go along by reference.
pub(crate) fn in_pool<R: Send>(parallel: bool, f: impl FnOnce() -> R + Send) -> R {
    if parallel && rayon::current_thread_index().is_none() { rayon::scope(|_| f()) } else { f() }
}

/// What the transition half of the M-step needs, summed over sequences in order.
pub(crate) struct ChainStats {
    pub log_likelihood: f64,
    pub start: Vec<f64>,
    pub trans: Vec<f64>,
}

/// Forward-backward over every sequence of a whole-data emission matrix (`logb`, frames x K, the
/// sequences one after the other as `bounds` says) and its emission factors (`emit`, `shift`: see
/// [`crate::core::emission_factors`]), in parallel over sequences; writes every frame's posteriors
/// to `gamma` and returns the summed likelihood and start/transition counts.
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward_backward_all(
    chain: &Chain,
    bounds: &[(usize, usize)],
    logb: &[f64],
    emit: &mut [f64],
    shift: &mut [f64],
    gamma: &mut [f64],
    parallel: bool,
    pool: &LatticePool,
) -> Result<ChainStats> {
    let k = chain.k;
    let st = scaled_stride(chain);
    let mut parts = Vec::with_capacity(bounds.len());
    let (mut g_rest, mut e_rest, mut s_rest) = (gamma, emit, shift);
    for (i, &(a, b)) in bounds.iter().enumerate() {
        let n = b - a;
        let (g, gt) = g_rest.split_at_mut(n * k);
        let (e, et) = e_rest.split_at_mut(n * st);
        let (s, stail) = s_rest.split_at_mut(n);
        parts.push((i, g, e, s));
        (g_rest, e_rest, s_rest) = (gt, et, stail);
    }
    // Per sequence: log-likelihood, then the first frame's posteriors and the K x K counts.
    type Part<'a> = (usize, &'a mut [f64], &'a mut [f64], &'a mut [f64]);
    let one = |(i, g, e, s): Part| -> Result<(f64, Vec<f64>)> {
        let (a, b) = bounds[i];
        let mut counts = vec![0.0; k + k * k];
        let (start, trans) = counts.split_at_mut(k);
        let ll = pool.with(|lattice| {
            forward_backward_factors(chain, &logb[a * k..b * k], e, s, lattice, g, Some(trans), parallel)
        });
        if !ll.is_finite() {
            return Err(HmmError::ZeroProbability { sequence: i });
        }
        start.copy_from_slice(&g[..k]);
        Ok((ll, counts))
    };
    // Banded chains run their sequences in pairs: two recursions interleaved hide each other's
    // latency (the results are those of one-by-one runs).
    let two = |(p0, p1): (Part, Option<Part>)| -> Vec<Result<(f64, Vec<f64>)>> {
        let Some(p1) = p1 else { return vec![one(p0)] };
        let ((i0, g0, e0, s0), (i1, g1, e1, s1)) = (p0, p1);
        let (mut c0, mut c1) = (vec![0.0; k + k * k], vec![0.0; k + k * k]);
        let lls = pool.with_both(|[l0, l1]| {
            let seq = |i: usize| &logb[bounds[i].0 * k..bounds[i].1 * k];
            forward_backward_pair(
                chain,
                [seq(i0), seq(i1)],
                [l0, l1],
                [&mut *g0, &mut *g1],
                [&mut c0[k..], &mut c1[k..]],
            )
        });
        // (Pairs are formed only for banded chains, which the pair pass always takes.)
        let Some(lls) = lls else { return vec![one((i0, g0, e0, s0)), one((i1, g1, e1, s1))] };
        [(i0, &*g0, c0, lls[0]), (i1, &*g1, c1, lls[1])]
            .into_iter()
            .map(|(i, g, mut counts, ll)| {
                if !ll.is_finite() {
                    return Err(HmmError::ZeroProbability { sequence: i });
                }
                counts[..k].copy_from_slice(&g[..k]);
                Ok((ll, counts))
            })
            .collect()
    };
    let results: Vec<Result<(f64, Vec<f64>)>> = if chain.banded_pass() && bounds.len() > 1 {
        let mut pairs = Vec::with_capacity(parts.len().div_ceil(2));
        let mut it = parts.into_iter();
        while let Some(p0) = it.next() {
            pairs.push((p0, it.next()));
        }
        if parallel {
            pairs.into_par_iter().flat_map_iter(two).collect()
        } else {
            pairs.into_iter().flat_map(two).collect()
        }
    } else if parallel && bounds.len() > 1 {
        parts.into_par_iter().map(one).collect()
    } else {
        parts.into_iter().map(one).collect()
    };
    let mut out = ChainStats { log_likelihood: 0.0, start: vec![0.0; k], trans: vec![0.0; k * k] };
    for r in results {
        let (ll, counts) = r?;
        out.log_likelihood += ll;
        for (x, c) in out.start.iter_mut().chain(out.trans.iter_mut()).zip(&counts) {
            *x += c;
        }
    }
    Ok(out)
}
