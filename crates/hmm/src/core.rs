//! Inference kernels shared by every emission model. They work on a T x K matrix of log emission
//! probabilities, so Gaussian and categorical models use the same code.
//!
//! All results are exact over the whole double range; four paths get there cheaply:
//! * forward-backward of dense chains first runs Rabiner's classic scaled recursion: the emission
//!   factors of the whole sequence in one vectorised pass, then per frame one mixing product
//!   (whole padded rows, summed in registers) and a normalisation, nothing transcendental; forward
//!   and backward independent, interleaved or on two threads. Scaling drops what falls below
//!   1e-290 of a frame's mass; a bound on every value's relative error follows from the drops of
//!   each frame over the smallest mixing sum any reachable state received at the next, and the
//!   result is kept when it is below 1e-20. Ergodic chains refill every state each frame and
//!   pass; left-to-right chains cannot refill a state that fell behind, where a state the data
//!   returns to would be lost for good (the forward and backward passes can each drop the other's
//!   evidence for it). They stop at the first such frame and go, like any failed check, to
//! * the exact pass (for sparse chains: a plain log-space recursion that combines each state's one
//!   or two neighbours with log-add-exp, rarely needing an exponential), in which every state
//!   carries its log forward (and backward) value and the mixing sums use probability space only
//!   as a fast path, redone in log space for a state whose sum may have lost underflowed terms.
//!   States far below the best one (e⁻¹⁰⁰⁰ is common with narrow Gaussians in many dimensions) are
//!   therefore never lost; a plainly scaled recursion would then be wrong by hundreds of nats when
//!   a later frame can only be explained through them;
//! * banded chains (left-to-right, with or without skips) on CPUs with AVX2 skip the scaled
//!   attempt, which they fail on nearly every real sequence, and run an exact pass in
//!   extended-range arithmetic (mantissa and exponent), vectorised across states and free of
//!   transcendental functions per frame ([`crate::banded`]);
//! * forward-only scoring of sparse (left-to-right) chains runs in log space directly, adding each
//!   state's one or two predecessors with log-add-exp, which needs no exponential when the terms are
//!   more than 40 nats apart: the common case when one motion is scored against another's model.
//!
//! Transitions are also stored sparsely (predecessor and successor lists), so left-to-right models
//! cost O(T·K) instead of O(T·K²). A frame no reachable state can emit makes the sequence
//! impossible, reported as a log-likelihood of −∞, never NaN. Viterbi runs in log space.

use crate::banded::{BandScratch, BandedSequence, Diagonals};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

#[cfg(target_arch = "x86_64")]
mod fixed_avx2;

/// Below this a probability-space sum may have lost mass to underflowed terms; redo it in log space.
const SAFE_SUM: f64 = 1e-280;
/// 2^600, the factor of the scaled passes' mixing matrices, and its inverse. A forward value (at
/// least `LOST`, about 2^-963) times a transition probability underflows below 2^-1022 whenever
/// the probability is below 2^-59, which trained models often have; every such product costs a
/// microcode assist of the order of a hundred cycles (half the time of an ergodic pass, measured).
/// Scaled, a product underflows only for probabilities below 2^-659. Scaling by a power of two is
/// exact, so the mixing sums are the unscaled ones times 2^600, bit for bit, and the passes
/// unscale them (exactly) wherever their size matters.
const MIX_SCALE: f64 = f64::from_bits((1023 + 600) << 52);
const MIX_UNSCALE: f64 = f64::from_bits((1023 - 600) << 52);
/// 2^300, the factor of the matrices that mix a carried row (see [`Carry`]), and [`MIX_SCALE`]
/// over it. A row is carried only while its sum is at least 2^300, so its products with these
/// matrices are at least the mixing matrices' products with the normalised row: nothing
/// underflows that would not have, and (at most K · 2^600 · 2^300) nothing overflows.
const CARRY_SCALE: f64 = f64::from_bits((1023 + 300) << 52);
const MIX_OVER_CARRY: f64 = MIX_SCALE / CARRY_SCALE;
/// exp(x) for x below this is treated as 0 in fast paths (e^-700 ≈ 1e-304; also avoids libm's slow
/// underflow path).
const EXP_CUTOFF: f64 = -700.0;

/// Transition matrix with its nonzero pattern, prepared for the recursions. Everything derived
/// from the matrix is computed on first use: training rebuilds the chain every iteration, and
/// each kind of pass needs only its own part (the banded pass only the diagonals).
#[derive(Debug, Clone)]
pub(crate) struct Chain {
    pub k: usize,
    /// Row-major transition matrix, and whether it is dense enough for row-wise vector loops.
    pub trans: Vec<f64>,
    pub dense: bool,
    pub start_prob: Vec<f64>,
    /// Logarithms of the start and transition probabilities (the scaled pass needs none).
    logs: std::sync::OnceLock<ChainLogs>,
    /// Neighbour lists and padded matrices.
    adj: std::sync::OnceLock<ChainAdjacency>,
    /// The chain as a few diagonals, when it is sparse and has at most
    /// [`MAX_DIAGONALS`](crate::banded::MAX_DIAGONALS) of them (left-to-right chains have two,
    /// with skips three), for the banded pass ([`crate::banded`]).
    diagonals: std::sync::OnceLock<Option<Diagonals>>,
}

/// A chain's nonzero pattern as neighbour lists, and its matrix padded for the vector kernels.
#[derive(Debug, Clone)]
pub(crate) struct ChainAdjacency {
    /// Transition matrix and its transpose with rows padded to a multiple of [`BLOCK`] (zeros), for
    /// [`mix_rows`]: the scaled forward pass mixes rows, the backward pass columns. Both are
    /// multiplied by [`MIX_SCALE`].
    pub trans_pad: Vec<f64>,
    pub trans_t_pad: Vec<f64>,
    /// The same two times [`CARRY_SCALE`] instead, for the fixed-width kernels' carried rows
    /// (see [`Carry`]).
    pub trans_carry_pad: Vec<f64>,
    pub trans_t_carry_pad: Vec<f64>,
    /// One padded row: 0 for the K states, +∞ for the padding, which added to a row of the
    /// fixed-width kernels lets its smallest value be taken over whole vectors ([`lane_min`]).
    pub pad_inf: Vec<f64>,
    /// For each state j: (i, a_ij) for every nonzero a_ij.
    pub preds: Vec<Vec<(usize, f64)>>,
    /// For each state i: (j, a_ij) for every nonzero a_ij.
    pub succs: Vec<Vec<(usize, f64)>>,
}

/// Logarithms of a chain's probabilities, for the log-space recursions and Viterbi.
#[derive(Debug, Clone)]
pub(crate) struct ChainLogs {
    pub log_start: Vec<f64>,
    pub log_trans: Vec<f64>,
    /// Transposed: `log_trans_t[j * k + i] = ln a_ij` (Viterbi reads columns).
    pub log_trans_t: Vec<f64>,
}

impl Chain {
    /// The logarithms of the probabilities (computed once, on first use).
    #[inline]
    pub fn logs(&self) -> &ChainLogs {
        self.logs.get_or_init(|| {
            let k = self.k;
            let trans = &self.trans;
            ChainLogs {
                log_start: self.start_prob.iter().map(|p| p.ln()).collect(),
                log_trans: trans.iter().map(|p| p.ln()).collect(),
                log_trans_t: (0..k * k).map(|x| trans[(x % k) * k + x / k].ln()).collect(),
            }
        })
    }

    /// Neighbour lists and padded matrices (computed once, on first use).
    #[inline]
    pub fn adj(&self) -> &ChainAdjacency {
        self.adj.get_or_init(|| {
            let (k, trans) = (self.k, &self.trans);
            let mut preds = vec![Vec::new(); k];
            let mut succs = vec![Vec::new(); k];
            for i in 0..k {
                for j in 0..k {
                    let a = trans[i * k + j];
                    if a > 0.0 {
                        preds[j].push((i, a));
                        succs[i].push((j, a));
                    }
                }
            }
            ChainAdjacency {
                trans_pad: pad_rows(k, |i, j| trans[i * k + j] * MIX_SCALE),
                trans_t_pad: pad_rows(k, |i, j| trans[j * k + i] * MIX_SCALE),
                trans_carry_pad: pad_rows(k, |i, j| trans[i * k + j] * CARRY_SCALE),
                trans_t_carry_pad: pad_rows(k, |i, j| trans[j * k + i] * CARRY_SCALE),
                pad_inf: (0..padded_width(k)).map(|c| if c < k { 0.0 } else { f64::INFINITY }).collect(),
                preds,
                succs,
            }
        })
    }

    /// The chain as diagonals, for sparse chains of at most
    /// [`MAX_DIAGONALS`](crate::banded::MAX_DIAGONALS) of them (computed once, on first use).
    #[inline]
    pub fn diagonals(&self) -> Option<&Diagonals> {
        self.diagonals.get_or_init(|| if self.dense { None } else { Diagonals::new(self.k, &self.trans) }).as_ref()
    }

    /// Whether forward-backward goes straight to the banded pass ([`crate::banded`]) instead of
    /// trying the scaled pass first: sparse chains of a few diagonals on CPUs with AVX2.
    /// Left-to-right chains fail the scaled pass's check on nearly every real sequence (a state
    /// the data left cannot be refilled), and the banded pass costs about what the scaled attempt
    /// does.
    #[inline]
    pub fn banded_pass(&self) -> bool {
        !self.dense && self.diagonals().is_some() && crate::banded::available()
    }

    /// Whether the scaled pass mixes with whole (padded) rows rather than predecessor lists: dense
    /// chains, and small ones of any shape, whose zeros cost less than the lists' indirection.
    #[inline(always)]
    pub fn mix_dense(&self) -> bool {
        self.dense || self.k <= 32
    }

    pub fn new(start: &[f64], trans: &[f64]) -> Self {
        let nonzero = trans.iter().filter(|&&a| a > 0.0).count();
        Self {
            k: start.len(),
            trans: trans.to_vec(),
            dense: 4 * nonzero > start.len() * start.len(),
            start_prob: start.to_vec(),
            logs: std::sync::OnceLock::new(),
            adj: std::sync::OnceLock::new(),
            diagonals: std::sync::OnceLock::new(),
        }
    }
}

/// Column block of [`mix_rows`]: eight doubles, held in registers across the whole sum.
const BLOCK: usize = 8;

/// Row stride of the padded transition matrices: 4, 8, 12, 16, 24 or 32 (the fixed-width kernels'
/// widths) up to 32 states, a multiple of [`BLOCK`] beyond. Narrow padding keeps the scaled pass's
/// arrays (and the memory traffic through them) close to K wide.
#[inline(always)]
fn padded_width(k: usize) -> usize {
    match k {
        0..=4 => 4,
        5..=8 => 8,
        9..=12 => 12,
        13..=16 => 16,
        17..=24 => 24,
        _ => k.div_ceil(BLOCK) * BLOCK,
    }
}

/// K x K matrix `f(i, j)` with each row padded with zeros to [`padded_width`].
fn pad_rows(k: usize, f: impl Fn(usize, usize) -> f64) -> Vec<f64> {
    let stride = padded_width(k);
    let mut m = vec![0.0; k * stride];
    for i in 0..k {
        for j in 0..k {
            m[i * stride + j] = f(i, j);
        }
    }
    m
}

/// `out = Σ_i x_i · m[i, :]` for a row-padded K x K matrix (see [`pad_rows`]). Columns are summed
/// sixteen (then eight) at a time in fixed-size accumulators, even and odd rows apart, so the whole
/// sum stays in vector registers with two independent chains of additions.
#[inline(always)]
fn mix_rows(x: &[f64], m: &[f64], out: &mut [f64]) {
    let k = x.len();
    let stride = padded_width(k);
    let mut jb = 0;
    while jb + 2 * BLOCK <= stride {
        mix_block::<{ 2 * BLOCK }>(x, m, stride, jb, out);
        jb += 2 * BLOCK;
    }
    if jb + BLOCK <= stride {
        mix_block::<BLOCK>(x, m, stride, jb, out);
        jb += BLOCK;
    }
    if jb < stride {
        mix_block::<4>(x, m, stride, jb, out);
    }
}

#[inline(always)]
fn mix_block<const W: usize>(x: &[f64], m: &[f64], stride: usize, jb: usize, out: &mut [f64]) {
    let sums = mix_columns::<W>(x, m, stride, jb);
    let k = x.len();
    out[jb..k.min(jb + W)].copy_from_slice(&sums[..k.min(jb + W) - jb]);
}

/// `Σ_i x_i · m[i, jb..jb + W]` for a row-padded matrix of row stride `stride`: the columns are
/// summed in fixed-size accumulators, rows i mod C apart (C independent chains of additions,
/// since the next frame waits on this sum), so the whole sum stays in registers. C is 4 up to
/// eight columns, 2 up to sixteen and 1 beyond: more accumulators than the sixteen vector
/// registers hold would be spilled to the stack, and every addition would then wait on a store.
#[inline(always)]
fn mix_columns<const W: usize>(x: &[f64], m: &[f64], stride: usize, jb: usize) -> [f64; W] {
    if W <= 8 {
        mix_columns_in::<W, 4>(x, m, stride, jb)
    } else if W <= 16 {
        mix_columns_in::<W, 2>(x, m, stride, jb)
    } else {
        mix_columns_in::<W, 1>(x, m, stride, jb)
    }
}

/// [`mix_columns`] with C chains of accumulators.
#[inline(always)]
fn mix_columns_in<const W: usize, const C: usize>(x: &[f64], m: &[f64], stride: usize, jb: usize) -> [f64; W] {
    let k = x.len();
    let row = |i: usize| -> &[f64; W] { m[i * stride + jb..i * stride + jb + W].try_into().expect("padded row") };
    let mut acc = [[0.0f64; W]; C];
    let mut i = 0;
    while i + C <= k {
        for (l, a) in acc.iter_mut().enumerate() {
            let (x, r) = (x[i + l], row(i + l));
            for c in 0..W {
                a[c] += x * r[c];
            }
        }
        i += C;
    }
    for (l, a) in acc.iter_mut().enumerate().take(k - i) {
        let (x, r) = (x[i + l], row(i + l));
        for c in 0..W {
            a[c] += x * r[c];
        }
    }
    // (Indices are taken mod C so that the arms of the other accumulator counts still compile.)
    let mut sum = [0.0f64; W];
    for c in 0..W {
        sum[c] = match C {
            4 => (acc[0][c] + acc[2 % C][c]) + (acc[1 % C][c] + acc[3 % C][c]),
            2 => acc[0][c] + acc[1 % C][c],
            _ => acc[0][c],
        };
    }
    sum
}

/// `Σ_i x_i · m[i, :]` over all S columns of a matrix padded to S = [`padded_width`] (K ≤ 32):
/// the fixed-width kernel of the scaled recursions, whole rows in registers.
#[inline(always)]
fn mix_fixed<const S: usize>(x: &[f64], m: &[f64]) -> [f64; S] {
    mix_columns::<S>(x, m, S, 0)
}

/// Sum of S values (S a multiple of 4) in four lanes, then pairwise: S/4 + 1 dependent additions
/// instead of S.
#[inline(always)]
fn tree_sum<const S: usize>(v: &[f64; S]) -> f64 {
    let mut lanes = [v[0], v[1], v[2], v[3]];
    for c in (4..S).step_by(4) {
        for l in 0..4 {
            lanes[l] += v[c + l];
        }
    }
    (lanes[0] + lanes[2]) + (lanes[1] + lanes[3])
}

/// The smallest of the K values of a padded row (`pad` from [`ChainAdjacency::pad_inf`]), four
/// lanes at a time: the scalar fold costs an extraction per value, on every frame. Ignores NaN,
/// as the folds it replaces do.
#[inline(always)]
fn lane_min<const S: usize>(v: &[f64; S], pad: &[f64]) -> f64 {
    let mut lanes = [f64::INFINITY; 4];
    for c in (0..S).step_by(4) {
        for l in 0..4 {
            let x = v[c + l] + pad[c + l];
            lanes[l] = if x < lanes[l] { x } else { lanes[l] };
        }
    }
    let (a, b) =
        (if lanes[2] < lanes[0] { lanes[2] } else { lanes[0] }, if lanes[3] < lanes[1] { lanes[3] } else { lanes[1] });
    if b < a { b } else { a }
}

/// The largest of S non-negative values (at least 0), four lanes at a time (see [`lane_min`]).
#[inline(always)]
fn lane_max<const S: usize>(v: &[f64; S]) -> f64 {
    let mut lanes = [0.0f64; 4];
    for c in (0..S).step_by(4) {
        for l in 0..4 {
            lanes[l] = if v[c + l] > lanes[l] { v[c + l] } else { lanes[l] };
        }
    }
    let (a, b) =
        (if lanes[2] > lanes[0] { lanes[2] } else { lanes[0] }, if lanes[3] > lanes[1] { lanes[3] } else { lanes[1] });
    if b > a { b } else { a }
}

/// Mantissa (in [1, 2)) and unbiased exponent of a double, read from its bits: exact for a
/// positive normal x (the exponent is −1023 for zeros and subnormals, 1024 for infinities and NaN).
#[inline(always)]
pub(crate) fn split_bits(x: f64) -> (f64, i64) {
    let bits = x.to_bits();
    (f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | (1023 << 52)), ((bits >> 52) & 0x7ff) as i64 - 1023)
}

/// Running product of positive factors kept as mantissa and binary exponent, so that the sum of
/// their logarithms costs one logarithm in all (at the end) instead of one per factor.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LogProduct {
    mantissa: f64,
    exponent: i64,
}

impl LogProduct {
    pub fn new() -> Self {
        Self { mantissa: 1.0, exponent: 0 }
    }

    /// Multiplies by a positive normal `x`.
    #[inline(always)]
    pub fn mul(&mut self, x: f64) {
        let (m, e) = split_bits(self.mantissa * x);
        self.exponent += e;
        self.mantissa = m;
    }

    /// Σ ln x over `xs` with one logarithm: the exponents are summed as integers and the
    /// mantissas (in [1, 2)) multiplied eight at a time, which cannot overflow. `None` when a value
    /// is not normal (zero, subnormal, infinite or NaN).
    pub fn ln_of_product(xs: &[f64]) -> Option<f64> {
        let mut total = Self::new();
        let mut exponents = 0i64;
        let mut abnormal = false;
        for chunk in xs.chunks(8) {
            let mut m = 1.0;
            for &x in chunk {
                let (mantissa, e) = split_bits(x);
                abnormal |= e == -1023 || e == 1024;
                exponents += e;
                m *= mantissa;
            }
            total.mul(m);
        }
        total.exponent += exponents;
        (!abnormal).then(|| total.ln())
    }

    pub fn ln(self) -> f64 {
        self.exponent as f64 * std::f64::consts::LN_2 + self.mantissa.ln()
    }
}

#[inline]
fn exp_or_zero(x: f64) -> f64 {
    if x > EXP_CUTOFF { x.exp() } else { 0.0 }
}

/// Sizes `v` to `len` values, keeping what it holds (the caller writes every value before reading
/// it). A buffer that must grow is allocated zeroed: fresh pages are zero without being written,
/// so that they are first touched by the pass that fills them (on two threads, where it runs
/// on two) rather than by a serial fill here. A first touch is expensive on a virtual machine
/// (measured here: 8 MB in 10 ms).
pub(crate) fn grow_zeroed(v: &mut Vec<f64>, len: usize) {
    if v.capacity() < len {
        *v = vec![0.0; len];
    } else {
        v.resize(len, 0.0);
    }
}

/// Scaled pass: a reachable state whose normalised forward value falls below this is dropped and
/// marked lost.
const LOST: f64 = 1e-290;
/// Scaled pass: a sum fed by a lost state must exceed this, so that what was dropped (below LOST)
/// is at most 1e-20 of it; otherwise the exact pass runs.
const LOST_MARGIN: f64 = 1e-270;

/// Probabilities below this are held as exact logarithms instead (see [`ForwardState`]).
const DEEP: f64 = 1e-300;

/// Filtering state of one frame: the normalised forward probabilities, with the exact logarithm
/// kept for states too far below the others to be represented (probability below [`DEEP`]).
#[derive(Debug, Clone)]
pub(crate) struct ForwardState {
    /// Normalised forward probabilities; 0 for deep states.
    pub alpha: Vec<f64>,
    /// Deep states' exact log forward value as `ln(deep_sum) + deep_part`, so the logarithm is only
    /// taken if the slow path asks for it (−∞ for impossible states); unused where `alpha > 0`.
    deep_sum: Vec<f64>,
    deep_part: Vec<f64>,
    sums: Vec<f64>,
    slow: Vec<f64>,
    fast: Vec<bool>,
    prev_log: Vec<f64>,
}

impl ForwardState {
    pub fn new(k: usize) -> Self {
        Self {
            alpha: vec![0.0; k],
            deep_sum: vec![0.0; k],
            deep_part: vec![0.0; k],
            sums: vec![0.0; k],
            slow: vec![0.0; k],
            fast: vec![false; k],
            prev_log: vec![0.0; k],
        }
    }

    /// Log of the normalised forward value of state `i`.
    #[inline]
    pub fn log_alpha(&self, i: usize) -> f64 {
        if self.alpha[i] > 0.0 { self.alpha[i].ln() } else { self.deep_sum[i].ln() + self.deep_part[i] }
    }
}

/// One forward step. `first` uses the start probabilities; otherwise `state` holds the previous
/// frame and is advanced. Returns the frame's log normaliser ln P(o_t | o_<t) (−∞ if impossible).
///
/// Fast path: a state whose mixing sum `s_j = Σ_i α_i a_ij` is safely representable costs one
/// exponential, `s_j · exp(log b_j − shift)`, with the shift the largest emission among such states
/// (or the largest exact value of a slow state); everything dropped by underflow is below e⁻⁵⁰ of the
/// largest term. Slow states (the sum may have lost underflowed predecessors) are computed exactly in
/// log space from the predecessors' logarithms.
#[inline]
pub(crate) fn forward_step(chain: &Chain, state: &mut ForwardState, logb: &[f64], first: bool) -> f64 {
    let k = chain.k;
    let logs = chain.logs();
    let mut shift = f64::NEG_INFINITY;
    let mut any_slow = first;
    if chain.dense && !first {
        // Mixing sums Σ_i α_i A[i, :] with the padded matrix, 2^600 times too large (see
        // MIX_SCALE): products of small forward values and transition probabilities stay clear of
        // subnormal numbers, whose arithmetic is many times slower.
        mix_rows(&state.alpha, &chain.adj().trans_pad, &mut state.sums);
    }
    for j in 0..k {
        if first {
            state.fast[j] = false;
            state.slow[j] = logs.log_start[j] + logb[j];
            shift = shift.max(state.slow[j]);
            continue;
        }
        let s = if chain.dense {
            // (A sum too small for the fast path is redone exactly below.)
            let m = state.sums[j];
            if m > SAFE_SUM * MIX_SCALE { m * MIX_UNSCALE } else { 0.0 }
        } else {
            chain.adj().preds[j].iter().map(|&(i, a)| state.alpha[i] * a).sum()
        };
        state.sums[j] = s;
        state.fast[j] = s > SAFE_SUM;
        if state.fast[j] {
            shift = shift.max(logb[j]);
        } else {
            any_slow = true;
        }
    }
    if any_slow && !first {
        // Exact log-sum-exp for the slow states, from the previous frame's logarithms (computed once).
        for i in 0..k {
            state.prev_log[i] = state.log_alpha(i);
        }
        for j in 0..k {
            if state.fast[j] {
                continue;
            }
            let mut m = f64::NEG_INFINITY;
            for &(i, _) in &chain.adj().preds[j] {
                m = m.max(state.prev_log[i] + logs.log_trans[i * k + j]);
            }
            let lp = if m == f64::NEG_INFINITY {
                m
            } else {
                let mut t = 0.0;
                for &(i, _) in &chain.adj().preds[j] {
                    t += (state.prev_log[i] + logs.log_trans[i * k + j] - m).exp();
                }
                m + t.ln()
            };
            state.slow[j] = lp + logb[j];
            shift = shift.max(state.slow[j]);
        }
    }
    if shift == f64::NEG_INFINITY || shift.is_nan() {
        state.alpha.fill(0.0);
        state.deep_sum.fill(0.0);
        return f64::NEG_INFINITY;
    }
    let mut sum = 0.0;
    for j in 0..k {
        let e = if state.fast[j] {
            state.sums[j] * exp_or_zero(logb[j] - shift)
        } else {
            exp_or_zero(state.slow[j] - shift)
        };
        state.alpha[j] = e;
        sum += e;
    }
    let log_norm = shift + sum.ln();
    let inv = 1.0 / sum;
    for j in 0..k {
        let a = state.alpha[j] * inv;
        if a < DEEP {
            if state.fast[j] {
                state.deep_sum[j] = state.sums[j];
                state.deep_part[j] = logb[j] - log_norm;
            } else {
                state.deep_sum[j] = 1.0;
                state.deep_part[j] = state.slow[j] - log_norm;
            }
            state.alpha[j] = 0.0;
        } else {
            state.alpha[j] = a;
        }
    }
    log_norm
}

/// Forward pass only: log-likelihood of a sequence (T x K log emissions). Dense chains try the
/// scaled pass first and fall back to the exact one exactly when [`forward_backward`] would; sparse
/// chains use a plain log-space recursion.
pub(crate) fn forward_log_likelihood(
    chain: &Chain,
    logb: &[f64],
    state: &mut ForwardState,
    lattice: &mut Lattice,
) -> f64 {
    if !chain.dense {
        // Sparse (left-to-right) chains scored on other motions lose states routinely: the scaled
        // attempt would mostly be wasted, and the log-space sum over two predecessors is cheap.
        return log_forward_sparse(chain, logb, &mut lattice.log_alpha);
    }
    if let Some(ll) = scaled_log_likelihood(chain, logb, &mut lattice.scaled) {
        return ll;
    }
    forward_log_likelihood_exact(chain, logb, state)
}

/// Plain log-space forward for sparse chains: fills `la` (T x K, unnormalised log forward values)
/// and returns the log-likelihood. Each state adds its few predecessors with [`log_add`], which needs
/// no exponential when the terms are more than 40 nats apart (the smaller one is then below double
/// precision): the common case when a motion is scored against another's model.
fn log_forward_sparse(chain: &Chain, logb: &[f64], la: &mut Vec<f64>) -> f64 {
    let k = chain.k;
    let logs = chain.logs();
    let t_len = logb.len() / k;
    la.resize(t_len * k, 0.0);
    for j in 0..k {
        la[j] = logs.log_start[j] + logb[j];
    }
    for t in 1..t_len {
        for j in 0..k {
            let mut acc = f64::NEG_INFINITY;
            for &(i, _) in &chain.adj().preds[j] {
                acc = log_add(acc, la[(t - 1) * k + i] + logs.log_trans[i * k + j]);
            }
            la[t * k + j] = acc + logb[t * k + j];
        }
    }
    let last = &la[(t_len - 1) * k..];
    let m = last.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    if m == f64::NEG_INFINITY || m.is_nan() {
        return f64::NEG_INFINITY;
    }
    m + last.iter().map(|v| (v - m).exp()).sum::<f64>().ln()
}

/// Exact forward pass (see the module docs).
fn forward_log_likelihood_exact(chain: &Chain, logb: &[f64], state: &mut ForwardState) -> f64 {
    let k = chain.k;
    let mut ll = 0.0;
    for (t, row) in logb.chunks_exact(k).enumerate() {
        ll += forward_step(chain, state, row, t == 0);
        if ll == f64::NEG_INFINITY {
            return ll;
        }
    }
    ll
}

/// Scratch buffers for forward-backward over one sequence.
#[derive(Debug, Default)]
pub(crate) struct Lattice {
    log_alpha: Vec<f64>,
    log_beta: Vec<f64>,
    log_norm: Vec<f64>,
    /// Backward weights of frame t+1 seen from frame t: log w (T x K), exp(log w − max) and the max.
    log_w: Vec<f64>,
    w: Vec<f64>,
    w_max: Vec<f64>,
    /// The scaled pass's own buffers.
    scaled: ScaledLattice,
    /// The banded pass's lattices, and the transitions of [`log_posteriors`].
    band: BandScratch,
    edges: Vec<(usize, usize)>,
    /// Viterbi back-pointers (T x K) of [`viterbi_dense_blocks`].
    back: Vec<u8>,
}

impl Lattice {
    /// Bytes held by the buffers (their capacities), for the cap on scratch kept between fits.
    pub(crate) fn heap_bytes(&self) -> usize {
        let f = |v: &Vec<f64>| v.capacity() * 8;
        let ScaledLattice { emit, shift, fwd, beta, beta_norm, w } = &self.scaled;
        let ForwardBuffers { alpha, drop_bound, patches, patch_emit, pred, local, lost, reach } = fwd;
        [&self.log_alpha, &self.log_beta, &self.log_norm, &self.log_w, &self.w, &self.w_max]
            .into_iter()
            .chain([emit, shift, beta, beta_norm, w, alpha, drop_bound, patch_emit, pred, local])
            .map(f)
            .sum::<usize>()
            + patches.capacity() * 16
            + lost.capacity()
            + reach.capacity()
            + self.band.heap_bytes()
            + self.edges.capacity() * 16
            + self.back.capacity()
    }
}

/// Full forward-backward: returns the log-likelihood, writes posteriors to `gamma` (T x K) and, if
/// given, adds expected transition counts Σ_t ξ_t(i, j) to `xi_sum` (K x K).
///
/// Runs the classic scaled recursion first and keeps its result when what scaling dropped provably
/// does not matter (see [`ScaledForward`]); otherwise the sequence is redone exactly. `split` lets a
/// long sequence run its forward and backward recursions on two threads.
pub(crate) fn forward_backward(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
    split: bool,
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present (checked just above).
        return unsafe { forward_backward_avx2(chain, logb, lattice, gamma, xi_sum, split) };
    }
    forward_backward_any(chain, logb, lattice, gamma, xi_sum, split)
}

/// [`forward_backward`] (with transition counts) of two sequences of a banded chain at once, their
/// recursions interleaved ([`crate::banded::forward_backward`]); the results are those of two
/// separate calls. `None` when the chain does not go to the banded pass ([`Chain::banded_pass`]): the caller
/// then runs the sequences one by one.
pub(crate) fn forward_backward_pair(
    chain: &Chain,
    logb: [&[f64]; 2],
    lattices: [&mut Lattice; 2],
    gamma: [&mut [f64]; 2],
    xi_sum: [&mut [f64]; 2],
) -> Option<[f64; 2]> {
    #[cfg(target_arch = "x86_64")]
    if chain.banded_pass() {
        let diag = chain.diagonals()?;
        let [l0, l1] = lattices;
        let [g0, g1] = gamma;
        let [x0, x1] = xi_sum;
        return crate::banded::forward_backward(
            &chain.start_prob,
            diag,
            [
                BandedSequence { logb: logb[0], gamma: g0, xi_sum: Some(x0), scratch: &mut l0.band },
                BandedSequence { logb: logb[1], gamma: g1, xi_sum: Some(x1), scratch: &mut l1.band },
            ],
        );
    }
    let _ = (chain, logb, lattices, gamma, xi_sum);
    None
}

/// [`forward_backward_any`] compiled for AVX2: the scaled pass's loops (mixing sums, exponentials,
/// normalisation) run four lanes wide instead of the baseline's two.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn forward_backward_avx2(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
    split: bool,
) -> f64 {
    forward_backward_any(chain, logb, lattice, gamma, xi_sum, split)
}

#[inline(always)]
fn forward_backward_any(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
    split: bool,
) -> f64 {
    let k = chain.k;
    if chain.banded_pass() {
        return forward_backward_log_sparse(chain, logb, lattice, gamma, xi_sum, true);
    }
    let (st, t_len) = (scaled_stride(chain), logb.len() / k);
    let (mut emit, mut shift) = (std::mem::take(&mut lattice.scaled.emit), std::mem::take(&mut lattice.scaled.shift));
    emit.resize(t_len * st, 0.0);
    shift.resize(t_len, 0.0);
    emission_factors(logb, k, st, &mut emit, &mut shift);
    let ll = forward_backward_factors_any(chain, logb, &mut emit, &mut shift, lattice, gamma, xi_sum, split);
    lattice.scaled.emit = emit;
    lattice.scaled.shift = shift;
    ll
}

/// [`forward_backward`] given the emission factors of the scaled pass ([`emission_factors`] with
/// [`scaled_stride`]; computed by the caller, e.g. in parallel over a whole data set). The
/// factors of frames the forward pass redid are overwritten.
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward_backward_factors(
    chain: &Chain,
    logb: &[f64],
    emit: &mut [f64],
    shift: &mut [f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
    split: bool,
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn avx2(
            chain: &Chain,
            logb: &[f64],
            emit: &mut [f64],
            shift: &mut [f64],
            lattice: &mut Lattice,
            gamma: &mut [f64],
            xi_sum: Option<&mut [f64]>,
            split: bool,
        ) -> f64 {
            forward_backward_factors_any(chain, logb, emit, shift, lattice, gamma, xi_sum, split)
        }
        // SAFETY: AVX2 is present (checked just above).
        return unsafe { avx2(chain, logb, emit, shift, lattice, gamma, xi_sum, split) };
    }
    forward_backward_factors_any(chain, logb, emit, shift, lattice, gamma, xi_sum, split)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn forward_backward_factors_any(
    chain: &Chain,
    logb: &[f64],
    emit: &mut [f64],
    shift: &mut [f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
    split: bool,
) -> f64 {
    let k = chain.k;
    if chain.banded_pass() {
        return forward_backward_log_sparse(chain, logb, lattice, gamma, xi_sum, true);
    }
    let mut xi_local = xi_sum.as_ref().map(|_| vec![0.0; k * k]);
    match forward_backward_scaled(chain, logb, emit, shift, &mut lattice.scaled, gamma, xi_local.as_deref_mut(), split)
    {
        Some(ll) => {
            if let (Some(dst), Some(src)) = (xi_sum, xi_local) {
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += s;
                }
            }
            ll
        }
        None if chain.dense => forward_backward_exact(chain, logb, lattice, gamma, xi_sum),
        None => forward_backward_log_sparse(chain, logb, lattice, gamma, xi_sum, true),
    }
}

/// log(e^a + e^b), skipping the exponential when the terms are more than 40 nats apart.
#[inline]
fn log_add(a: f64, b: f64) -> f64 {
    let (hi, lo) = if a > b { (a, b) } else { (b, a) };
    if hi - lo > 40.0 || lo == f64::NEG_INFINITY { hi } else { hi + (lo - hi).exp().ln_1p() }
}

/// Exact forward-backward for sparse chains (the fallback of the scaled pass there). Chains of a
/// few diagonals (left-to-right, with or without skips) run [`crate::banded`] where the CPU has
/// AVX2; others run a plain log-space recursion that combines each state's neighbours with
/// [`log_add`]. Posteriors and transition counts take one exponential each, all in
/// one vectorised pass. `banded: false` forces the per-state recursion (the reference in tests).
fn forward_backward_log_sparse(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
    banded: bool,
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2_fma(
            chain: &Chain,
            logb: &[f64],
            lattice: &mut Lattice,
            gamma: &mut [f64],
            xi_sum: Option<&mut [f64]>,
            banded: bool,
        ) -> f64 {
            forward_backward_log_sparse_any::<true>(chain, logb, lattice, gamma, xi_sum, banded)
        }
        // SAFETY: AVX2 and FMA are present (checked just above).
        return unsafe { avx2_fma(chain, logb, lattice, gamma, xi_sum, banded) };
    }
    forward_backward_log_sparse_any::<false>(chain, logb, lattice, gamma, xi_sum, banded)
}

/// [`forward_backward_log_sparse`]; `FMA` as in [`emission_factors_any`].
#[inline(always)]
fn forward_backward_log_sparse_any<const FMA: bool>(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
    banded: bool,
) -> f64 {
    let k = chain.k;
    let t_len = logb.len() / k;
    if let Some(diag) = chain.diagonals()
        && banded
        && crate::banded::available()
    {
        let seq = BandedSequence { logb, gamma, xi_sum, scratch: &mut lattice.band };
        let [ll] = crate::banded::forward_backward(&chain.start_prob, diag, [seq]).expect("AVX2 and FMA are present");
        return ll;
    }
    let ll = log_forward_sparse(chain, logb, &mut lattice.log_alpha);
    if ll == f64::NEG_INFINITY {
        return ll;
    }
    let logs = chain.logs();
    let (la, lb) = (&lattice.log_alpha, &mut lattice.log_beta);
    debug_assert_eq!(la.len(), t_len * k);
    lb.resize(t_len * k, 0.0);
    lb[(t_len - 1) * k..].fill(0.0);
    for t in (0..t_len - 1).rev() {
        for i in 0..k {
            let mut acc = f64::NEG_INFINITY;
            for &(j, _) in &chain.adj().succs[i] {
                acc = log_add(acc, logs.log_trans[i * k + j] + logb[(t + 1) * k + j] + lb[(t + 1) * k + j]);
            }
            lb[t * k + i] = acc;
        }
    }
    log_posteriors::<FMA>(chain, logb, lattice, ll, gamma, xi_sum);
    ll
}

/// Posteriors (and, if asked, expected transition counts) from the log forward and backward values
/// in `lattice`: as logarithms first, then all exponentials in one vectorised pass
/// ([`exp_kernel`]).
#[inline(always)]
fn log_posteriors<const FMA: bool>(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    ll: f64,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
) {
    let k = chain.k;
    let logs = chain.logs();
    let t_len = logb.len() / k;
    let (la, lb) = (&lattice.log_alpha, &lattice.log_beta);
    for ((g, &a), &b) in gamma.iter_mut().zip(la.iter()).zip(lb.iter()) {
        *g = a + b - ll;
    }
    for g in gamma.iter_mut() {
        *g = exp_kernel::<FMA>(*g);
    }
    for row in gamma.chunks_exact_mut(k) {
        let s: f64 = row.iter().sum();
        if s > 0.0 {
            for g in row.iter_mut() {
                *g /= s;
            }
        }
    }
    if let Some(xi) = xi_sum
        && t_len > 1
    {
        let edges = &mut lattice.edges;
        edges.clear();
        edges.extend((0..k).flat_map(|i| chain.adj().succs[i].iter().map(move |&(j, _)| (i, j))));
        let n = edges.len();
        let terms = &mut lattice.w;
        terms.clear();
        terms.resize((t_len - 1) * n, 0.0);
        for (t, row) in terms.chunks_exact_mut(n).enumerate() {
            for (x, &(i, j)) in row.iter_mut().zip(edges.iter()) {
                // No cut-off on the forward term alone: with densities (log b > 0) the backward
                // term can make up for a forward term far below e^-700.
                *x = la[t * k + i] - ll + logs.log_trans[i * k + j] + logb[(t + 1) * k + j] + lb[(t + 1) * k + j];
            }
        }
        for x in terms.iter_mut() {
            *x = exp_kernel::<FMA>(*x);
        }
        // Summed frame by frame for each transition, in frame order.
        for (e, &(i, j)) in edges.iter().enumerate() {
            xi[i * k + j] += terms.iter().skip(e).step_by(n).sum::<f64>();
        }
    }
}

/// Forward-backward keeps the scaled result only if the bound on every value's relative error from
/// what scaling dropped is at most this (see [`ScaledForward`]).
const DROPPED_TOLERANCE: f64 = 1e-20;
/// The most one product that underflows can lose: the smallest normal double.
const UNDERFLOW: f64 = 2.3e-308;
/// e^-700 (rounded up): emission factors below this, relative to the frame's shift, are cut to 0.
const EXP_CUTOFF_LINEAR: f64 = 1e-304;
/// Sequences at least this long run their forward and backward recursions on two threads when the
/// caller allows it.
const SPLIT_FRAMES: usize = 2048;

/// Scratch of the scaled pass (see [`forward_backward_scaled`]), kept apart from the exact passes'.
/// Its T x K arrays have rows of `stride` values: the padded width S for the fixed-width kernels
/// (padding zero), so that every row loads and stores as whole vectors; K otherwise.
#[derive(Debug, Default)]
pub(crate) struct ScaledLattice {
    /// Emission factors e_t(j) = exp(log b_t(j) − shift_t), and the shifts.
    emit: Vec<f64>,
    shift: Vec<f64>,
    /// The forward pass's buffers.
    fwd: ForwardBuffers,
    /// Backward values normalised to sum 1 per frame, their normalisers, and one row of
    /// w_t = e_{t+1} ⊙ β_{t+1} for the general kernel. (w is not kept per frame: the last step
    /// remakes it from the factors and β, which is cheaper than writing and reading it back.)
    beta: Vec<f64>,
    beta_norm: Vec<f64>,
    w: Vec<f64>,
}

/// Buffers of [`ScaledForward`].
#[derive(Debug, Default)]
struct ForwardBuffers {
    /// Normalised forward values, and a bound on the mass each frame dropped.
    alpha: Vec<f64>,
    drop_bound: Vec<f64>,
    /// Frames the forward pass redid relative to the best fed state: frame and shift, K factors.
    patches: Vec<(usize, f64)>,
    patch_emit: Vec<f64>,
    pred: Vec<f64>,
    local: Vec<f64>,
    lost: Vec<bool>,
    reach: Vec<bool>,
}

/// Structural reachability, frame by frame: the states that may hold mass by frame t (the union
/// over frames so far, a superset that stops changing after at most K frames).
struct Reach {
    states: Vec<bool>,
    saturated: bool,
    all: bool,
}

impl Reach {
    fn start(chain: &Chain, states: &mut Vec<bool>) -> Self {
        let mut v = std::mem::take(states);
        v.clear();
        v.extend(chain.start_prob.iter().map(|&p| p > 0.0));
        let all = v.iter().all(|&r| r);
        Self { states: v, saturated: all, all }
    }

    /// Moves on to the next frame.
    #[inline(always)]
    fn step(&mut self, chain: &Chain) {
        if self.saturated {
            return;
        }
        self.saturated = true;
        for i in 0..chain.k {
            if self.states[i] {
                for &(j, _) in &chain.adj().succs[i] {
                    if !self.states[j] {
                        self.states[j] = true;
                        self.saturated = false;
                    }
                }
            }
        }
        self.all = self.states.iter().all(|&r| r);
    }
}

/// The smallest of `values` over the states that may hold mass (+∞ if none).
#[inline(always)]
fn min_reachable(values: &[f64], reach: &Reach) -> f64 {
    if reach.all {
        values.iter().fold(f64::INFINITY, |m, &v| if v < m { v } else { m })
    } else {
        values.iter().zip(&reach.states).fold(f64::INFINITY, |m, (&v, &ok)| if ok && v < m { v } else { m })
    }
}

/// Emission factors of a block of frames (log emissions `logb`, rows of K): e_t(j) =
/// exp(log b_t(j) − shift_t) with shift_t the frame's largest log emission, in rows of `stride`
/// values (padding zero), exponentials vectorised ([`exp_kernel`]). A frame whose fed states all
/// fall too far below its best state is redone by the forward pass (see [`ScaledForward`]).
pub(crate) fn emission_factors(logb: &[f64], k: usize, stride: usize, emit: &mut [f64], shift: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2_fma(logb: &[f64], k: usize, stride: usize, emit: &mut [f64], shift: &mut [f64]) {
            emission_factors_any::<true>(logb, k, stride, emit, shift)
        }
        // SAFETY: AVX2 and FMA are present (checked just above).
        return unsafe { avx2_fma(logb, k, stride, emit, shift) };
    }
    emission_factors_any::<false>(logb, k, stride, emit, shift)
}

/// [`emission_factors`]; `FMA` (fused multiply-adds in the exponential) only where the caller is
/// compiled for FMA, since elsewhere `mul_add` is a library call.
#[inline(always)]
fn emission_factors_any<const FMA: bool>(logb: &[f64], k: usize, stride: usize, emit: &mut [f64], shift: &mut [f64]) {
    for ((row, e_row), m_out) in logb.chunks_exact(k).zip(emit.chunks_exact_mut(stride)).zip(shift.iter_mut()) {
        let m = row.iter().fold(f64::NEG_INFINITY, |m, &v| if v > m { v } else { m });
        *m_out = m;
        let (e, pad) = e_row.split_at_mut(k);
        for (e, &v) in e.iter_mut().zip(row) {
            *e = v - m;
        }
        pad.fill(f64::NEG_INFINITY);
    }
    // One pass over the whole block (padding becomes 0): no short loops per row.
    for x in emit[..shift.len() * stride].iter_mut() {
        *x = exp_kernel::<FMA>(*x);
    }
}

/// A lattice's values as one recursion writes them, readable by the other thread once final (see
/// [`split_passes`]): a slice of cells, so that no `&mut` covers values another thread reads. The
/// recursion that owns the rows is their only writer; another thread reads only rows published as
/// final by [`SharedCombine`], which the owner never writes again in that pass.
#[derive(Clone, Copy)]
struct Rows<'a>(&'a [std::cell::UnsafeCell<f64>]);

// SAFETY: shared between the two threads of one pass under the protocol above (each value is
// written by one thread, and read by the other only after a release-acquire publication that
// follows its last write).
unsafe impl Sync for Rows<'_> {}
unsafe impl Send for Rows<'_> {}

impl<'a> Rows<'a> {
    fn new(values: &'a mut [f64]) -> Self {
        // SAFETY: `UnsafeCell<f64>` has the layout of `f64`; the exclusive borrow is given up for
        // the cells' lifetime.
        Self(unsafe { &*(values as *mut [f64] as *const [std::cell::UnsafeCell<f64>]) })
    }

    /// Values `range`, read.
    ///
    /// # Safety
    /// Nobody writes them while the slice lives.
    #[inline(always)]
    unsafe fn get(&self, range: std::ops::Range<usize>) -> &'a [f64] {
        let cells = &self.0[range];
        // SAFETY: as the caller promises; same layout.
        unsafe { &*(cells as *const [std::cell::UnsafeCell<f64>] as *const [f64]) }
    }

    /// Sets value `i`.
    ///
    /// # Safety
    /// Nobody else reads or writes it meanwhile.
    #[inline(always)]
    unsafe fn set(&self, i: usize, value: f64) {
        // SAFETY: as the caller promises.
        unsafe { *self.0[i].get() = value }
    }

    /// Values `range`, written.
    ///
    /// # Safety
    /// Nobody else reads or writes them while the slice lives.
    #[inline(always)]
    #[allow(clippy::mut_from_ref)]
    unsafe fn get_mut(&self, range: std::ops::Range<usize>) -> &'a mut [f64] {
        let cells = &self.0[range];
        // SAFETY: as the caller promises; same layout.
        unsafe { std::slice::from_raw_parts_mut(std::cell::UnsafeCell::raw_get(cells.as_ptr()), cells.len()) }
    }
}

/// A fixed-width recursion's last row before normalisation, kept for the next frame. Mixing it
/// and then scaling by `factor` (its normaliser's inverse times [`MIX_OVER_CARRY`]) gives the
/// mixing sums of the stored normalised row up to rounding, but the normaliser's sum and division
/// then run beside the next frame's mixing instead of before it: the chain of dependent
/// operations from one frame to the next loses them. Carried only when the normalisation flushed
/// nothing (then the stored row is the carried one times the inverse) and the sum was at least
/// [`CARRY_SCALE`] (see there); otherwise the next frame mixes the stored row. The AVX2 kernels
/// ([`fixed_avx2`]) do the same operations in the same order, so results agree bit for bit.
struct Carry<const S: usize> {
    row: [f64; S],
    factor: f64,
    valid: bool,
}

impl<const S: usize> Carry<S> {
    fn none() -> Self {
        Self { row: [0.0; S], factor: 0.0, valid: false }
    }

    /// Keeps `row` (with normaliser `sum` and its inverse `inv`) for the next frame, unless the
    /// normalisation `flushed` a value.
    #[inline(always)]
    fn keep(&mut self, row: [f64; S], sum: f64, inv: f64, flushed: bool) {
        self.row = row;
        self.factor = inv * MIX_OVER_CARRY;
        self.valid = carried(sum, flushed);
    }
}

/// Whether a row normalised by `sum` is carried to the next frame (see [`Carry`]).
#[inline(always)]
fn carried(sum: f64, flushed: bool) -> bool {
    sum >= CARRY_SCALE && !flushed
}

/// The scaled forward recursion, one frame per [`ScaledForward::step`]: normalised forward values,
/// the log-likelihood as shifts plus the log of the product of frame normalisers.
///
/// Scaling drops mass: forward values below [`LOST`] (flushed to keep clear of subnormals),
/// emission factors below e^-700 and products that underflow. `drop_bound[t]` bounds what frame t
/// dropped, relative to its normalised mass (K times the largest single drop: LOST, e^-700 or an
/// underflowed product, over the frame normaliser).
/// * `strict` (forward-only scoring): a state that may have been fed by dropped mass must keep more
///   than [`LOST_MARGIN`], so that the drop is negligible beside it; otherwise the pass fails.
/// * otherwise (forward-backward) a bound, by induction over frames: if every reachable state's
///   mixing sum at frame t is within a factor 1 + `C[t]` of the exact one, the states kept at t are
///   within 1 + `C[t]` of exact, and each state dropped at t holds at most (1 + `C[t]`)·`drop_bound[t]`/K.
///   So at frame t+1 what the drops took from any state's mixing sum is at most `drop_bound[t]`,
///   and relative to the smallest mixing sum any reachable state got there (`fed_min`):
///   `C[t+1] = C[t] + (drop_bound[t] + K·UNDERFLOW) / fed_min`. The share of the posteriors that
///   went through a dropped state is bounded the same way (it is what that state passes on), at
///   the last frame by `drop_bound[T-1]`. Ergodic chains refill every state each frame and keep
///   C tiny; a left-to-right chain cannot refill a state that fell behind (its mixing sum is 0)
///   and fails at once. The backward pass is bounded the same way (see [`ScaledBackward`]); the
///   sum must stay below [`DROPPED_TOLERANCE`] for [`forward_backward_scaled`] to keep its result.
///
/// A frame whose fed states all fall too far below the best reachable state is redone relative to
/// the best fed state; its factors are recorded as a patch (the backward pass may already have
/// used the old ones).
struct ScaledForward<'a> {
    chain: &'a Chain,
    logb: &'a [f64],
    emit: &'a [f64],
    stride: usize,
    strict: bool,
    alpha: Rows<'a>,
    shift: &'a mut [f64],
    drop_bound: &'a mut [f64],
    patches: &'a mut Vec<(usize, f64)>,
    patch_emit: &'a mut Vec<f64>,
    pred: &'a mut [f64],
    local: &'a mut [f64],
    lost: &'a mut [bool],
    reach: Reach,
    shifts: f64,
    product: LogProduct,
    /// Bound on every forward value's relative error from what scaling dropped (see above).
    error: f64,
}

impl<'a> ScaledForward<'a> {
    /// A pass over `logb` (T x K) with its emission factors in rows of `stride`, sizing `buffers`.
    fn new(
        chain: &'a Chain,
        logb: &'a [f64],
        emit: &'a [f64],
        shift: &'a mut [f64],
        stride: usize,
        strict: bool,
        buffers: &'a mut ForwardBuffers,
    ) -> Self {
        let (k, t_len) = (chain.k, logb.len() / chain.k);
        let ForwardBuffers { alpha, drop_bound, patches, patch_emit, pred, local, lost, reach } = buffers;
        // No clearing: every row the pass reads is written first (padding included).
        grow_zeroed(alpha, t_len * stride);
        grow_zeroed(drop_bound, t_len);
        pred.resize(k, 0.0);
        local.resize(k, 0.0);
        lost.clear();
        lost.resize(k, false);
        patches.clear();
        patch_emit.clear();
        Self {
            chain,
            logb,
            emit,
            stride,
            strict,
            alpha: Rows::new(&mut alpha[..t_len * stride]),
            shift,
            drop_bound,
            patches,
            patch_emit,
            pred,
            local,
            lost,
            reach: Reach::start(chain, reach),
            shifts: 0.0,
            product: LogProduct::new(),
            error: 0.0,
        }
    }

    /// Frame t (frames in order from 0); false when the pass must give up.
    #[inline(always)]
    fn step(&mut self, t: usize) -> bool {
        let chain = self.chain;
        let (k, st) = (chain.k, self.stride);
        // The mixing sums (`pred`) are kept times MIX_SCALE, as the padded matrices give them.
        if t == 0 {
            for (p, &s) in self.pred.iter_mut().zip(&chain.start_prob) {
                *p = s * MIX_SCALE;
            }
        } else {
            self.reach.step(chain);
            // SAFETY (here and below): this pass is the only writer of its rows, and no other
            // thread reads a row before it is published (see `Rows`).
            let prev = unsafe { self.alpha.get((t - 1) * st..(t - 1) * st + k) };
            if chain.mix_dense() {
                mix_rows(prev, &chain.adj().trans_pad, self.pred);
            } else {
                for j in 0..k {
                    self.pred[j] = chain.adj().preds[j].iter().map(|&(i, a)| prev[i] * a).sum::<f64>() * MIX_SCALE;
                }
            }
            if self.strict {
                let any_lost = self.lost.iter().any(|&l| l);
                for j in 0..k {
                    if self.pred[j] > LOST_MARGIN * MIX_SCALE || (self.pred[j] > 0.0 && !any_lost) {
                        continue;
                    }
                    // Small or zero: was mass lost on the way in (dropped, or products underflowed)?
                    let lost_in = chain.adj().preds[j].iter().any(|&(i, _)| self.lost[i]);
                    let fed = chain.adj().preds[j].iter().any(|&(i, _)| prev[i] > 0.0);
                    if lost_in || (self.pred[j] == 0.0 && fed) {
                        return false;
                    }
                }
            }
        }
        let mut e_row = &self.emit[t * st..t * st + k];
        let mut scaled_sum: f64 = e_row.iter().zip(self.pred.iter()).map(|(e, p)| e * p).sum();
        let mut sum = scaled_sum * MIX_UNSCALE;
        if sum.is_nan() || sum <= SAFE_SUM {
            // The fed states are far below the best reachable one: redo the frame relative to the
            // best fed state (and give up if an emission factor would overflow).
            let row = &self.logb[t * k..(t + 1) * k];
            let fed_max = row
                .iter()
                .zip(self.pred.iter())
                .fold(f64::NEG_INFINITY, |m, (&v, &p)| if p > 0.0 && v > m { v } else { m });
            if fed_max == f64::NEG_INFINITY {
                return false;
            }
            for ((e, &v), &ok) in self.local.iter_mut().zip(row).zip(&self.reach.states) {
                *e = if ok { exp_or_zero(v - fed_max) } else { 0.0 };
            }
            scaled_sum = self.local.iter().zip(self.pred.iter()).map(|(e, p)| e * p).sum();
            sum = scaled_sum * MIX_UNSCALE;
            if !(sum > SAFE_SUM && self.local.iter().all(|e| (e / sum).is_finite())) {
                return false;
            }
            self.shift[t] = fed_max;
            self.patches.push((t, fed_max));
            self.patch_emit.extend_from_slice(self.local);
            e_row = self.local;
        }
        let inv = 1.0 / scaled_sum;
        // (The padding is zeroed for the posteriors' fixed-width kernel.)
        unsafe { self.alpha.get_mut(t * st + k..(t + 1) * st) }.fill(0.0);
        let a_row = unsafe { self.alpha.get_mut(t * st..t * st + k) };
        for ((a, &e), &p) in a_row.iter_mut().zip(e_row).zip(self.pred.iter()) {
            let v = e * p * inv;
            *a = if v < LOST { 0.0 } else { v };
        }
        if self.strict {
            for j in 0..k {
                self.lost[j] = a_row[j] == 0.0 && self.pred[j] > 0.0;
            }
        }
        let fed_min = min_reachable(&self.pred[..k], &self.reach) * MIX_UNSCALE;
        self.finish(t, sum, fed_min)
    }

    /// [`Self::step`] for chains mixed with whole rows padded to S = stride (K ≤ 32, not strict):
    /// whole-row vectors, a pairwise normaliser, no copies, the previous row carried in `carry`
    /// when it can be; a frame that needs the slow path goes through [`Self::step`].
    #[inline(always)]
    fn step_fixed<const S: usize>(&mut self, t: usize, carry: &mut Carry<S>) -> bool {
        let chain = self.chain;
        let k = chain.k;
        // Mixing sums times MIX_SCALE (see `step`).
        let pred: [f64; S] = if t == 0 {
            let mut p = [0.0f64; S];
            for (c, v) in p.iter_mut().enumerate().take(k) {
                *v = chain.start_prob[c] * MIX_SCALE;
            }
            p
        } else if carry.valid {
            let mut p = mix_fixed::<S>(&carry.row[..k], &chain.adj().trans_carry_pad);
            for v in p.iter_mut() {
                *v *= carry.factor;
            }
            p
        } else {
            // SAFETY: as in `step`.
            mix_fixed::<S>(unsafe { self.alpha.get((t - 1) * S..(t - 1) * S + k) }, &chain.adj().trans_pad)
        };
        let e: &[f64; S] = self.emit[t * S..(t + 1) * S].try_into().expect("padded row");
        let mut prod = [0.0f64; S];
        for c in 0..S {
            prod[c] = e[c] * pred[c];
        }
        let scaled_sum = tree_sum(&prod);
        let sum = scaled_sum * MIX_UNSCALE;
        if sum.is_nan() || sum <= SAFE_SUM {
            carry.valid = false;
            return self.step(t);
        }
        if t > 0 {
            self.reach.step(chain);
        }
        let fed =
            if self.reach.all { lane_min(&pred, &chain.adj().pad_inf) } else { min_reachable(&pred[..k], &self.reach) };
        let fed_min = fed * MIX_UNSCALE;
        let inv = 1.0 / scaled_sum;
        // SAFETY: as in `step`.
        let a_row: &mut [f64; S] = unsafe { self.alpha.get_mut(t * S..(t + 1) * S) }.try_into().expect("padded row");
        let mut flushed = false;
        for c in 0..S {
            let v = prod[c] * inv;
            let lost = v < LOST;
            a_row[c] = if lost { 0.0 } else { v };
            flushed |= lost && v != 0.0;
        }
        carry.keep(prod, scaled_sum, inv, flushed);
        self.finish(t, sum, fed_min)
    }

    /// Bookkeeping of frame t, whose normaliser was `sum` and whose smallest mixing sum over the
    /// states that may hold mass was `fed_min`: what the previous frame dropped (and products
    /// that underflowed) is at most this frame's error bound times every state's share.
    /// False (give up) once the bound exceeds [`DROPPED_TOLERANCE`] outside `strict` mode, which
    /// does not use it: a chain that cannot refill a dropped state (left-to-right, once a state
    /// falls behind) stops at the first such frame instead of finishing a pass that will be redone.
    #[inline(always)]
    fn finish(&mut self, t: usize, sum: f64, fed_min: f64) -> bool {
        let k = self.chain.k as f64;
        if t > 0 {
            self.error += (self.drop_bound[t - 1] + k * UNDERFLOW) / fed_min;
        }
        self.drop_bound[t] = k * LOST.max(EXP_CUTOFF_LINEAR / sum);
        self.shifts += self.shift[t];
        self.product.mul(sum);
        self.strict || self.error <= DROPPED_TOLERANCE
    }

    fn log_likelihood(&self) -> f64 {
        self.shifts + self.product.ln()
    }

    /// The error bound including the last frame's drops (weighed by its uniform backward values).
    fn error_bound(&self) -> f64 {
        self.error + self.drop_bound.last().copied().unwrap_or(0.0)
    }
}

/// The backward recursion, one frame per [`ScaledBackward::step`] (frames in reverse order), each
/// frame normalised on its own (to sum 1), so that it needs nothing from the forward pass.
/// Values below [`LOST`] are flushed. As for the forward pass (see [`ScaledForward`]): what the
/// flushing of frame t+1 took from any state's sum at frame t is at most K·LOST·max_j e_{t+1}(j)
/// (emission factors cut below e^-700 are covered by it), so the relative error grows by that over
/// the smallest sum of frame t (`error`).
struct ScaledBackward<'a> {
    chain: &'a Chain,
    emit: &'a [f64],
    stride: usize,
    beta: Rows<'a>,
    beta_norm: Rows<'a>,
    /// One row of w_t = e_{t+1} ⊙ β_{t+1} (the general kernel's scratch).
    w: &'a mut [f64],
    /// Bound on every backward value's relative error from the flushing (see above).
    error: f64,
}

impl ScaledBackward<'_> {
    #[inline(always)]
    fn step(&mut self, t: usize, t_len: usize) {
        let chain = self.chain;
        let (k, st) = (chain.k, self.stride);
        // SAFETY (here and below): this pass is the only writer of its rows, and no other thread
        // reads a row before it is published (see `Rows`).
        if t + 1 == t_len {
            let (row, pad) = unsafe { self.beta.get_mut(t * st..(t + 1) * st) }.split_at_mut(k);
            row.fill(1.0 / k as f64);
            pad.fill(0.0);
            unsafe { self.beta_norm.set(t, 1.0) };
            return;
        }
        let next = unsafe { self.beta.get((t + 1) * st..(t + 1) * st + k) };
        let e = &self.emit[(t + 1) * st..(t + 1) * st + k];
        let w = &mut self.w[..k];
        for ((w, &e), &b) in w.iter_mut().zip(e).zip(next) {
            *w = e * b;
        }
        let e_max = e.iter().fold(0.0f64, |m, &v| m.max(v));
        unsafe { self.beta.get_mut(t * st + k..(t + 1) * st) }.fill(0.0);
        let b_t = unsafe { self.beta.get_mut(t * st..t * st + k) };
        // The sums times MIX_SCALE, as the padded matrix gives them (see `ScaledForward::step`).
        if chain.mix_dense() {
            // β_t = Σ_j w_j A[:, j].
            mix_rows(w, &chain.adj().trans_t_pad, b_t);
        } else {
            for i in 0..k {
                b_t[i] = chain.adj().succs[i].iter().map(|&(j, a)| a * w[j]).sum::<f64>() * MIX_SCALE;
            }
        }
        let u_min = b_t.iter().fold(f64::INFINITY, |m, &v| if v < m { v } else { m }) * MIX_UNSCALE;
        self.error += k as f64 * LOST * e_max / u_min;
        let norm: f64 = b_t.iter().sum();
        // A frame no state can continue from: leave it at zero (the posteriors' check fails).
        let inv = if norm > 0.0 { 1.0 / norm } else { 0.0 };
        for b in b_t.iter_mut() {
            let v = *b * inv;
            *b = if v < LOST { 0.0 } else { v };
        }
        unsafe { self.beta_norm.set(t, norm * MIX_UNSCALE) };
    }

    /// [`Self::step`] with whole rows padded to S = stride (see [`ScaledForward::step_fixed`]).
    #[inline(always)]
    fn step_fixed<const S: usize>(&mut self, t: usize, t_len: usize, carry: &mut Carry<S>) {
        if t + 1 == t_len {
            carry.valid = false;
            return self.step(t, t_len);
        }
        let k = self.chain.k;
        let e: &[f64; S] = self.emit[(t + 1) * S..(t + 2) * S].try_into().expect("padded row");
        let mut w = [0.0f64; S];
        // (Sums times MIX_SCALE, see `step`.)
        let u = if carry.valid {
            for c in 0..S {
                w[c] = e[c] * carry.row[c];
            }
            let mut u = mix_fixed::<S>(&w[..k], &self.chain.adj().trans_t_carry_pad);
            for v in u.iter_mut() {
                *v *= carry.factor;
            }
            u
        } else {
            // SAFETY (here and below): as in `step`.
            let next: &[f64; S] = unsafe { self.beta.get((t + 1) * S..(t + 2) * S) }.try_into().expect("padded row");
            for c in 0..S {
                w[c] = e[c] * next[c];
            }
            mix_fixed::<S>(&w[..k], &self.chain.adj().trans_t_pad)
        };
        let e_max = lane_max(e);
        let u_min = lane_min(&u, &self.chain.adj().pad_inf) * MIX_UNSCALE;
        self.error += k as f64 * LOST * e_max / u_min;
        let norm = tree_sum(&u);
        let inv = if norm > 0.0 { 1.0 / norm } else { 0.0 };
        let b_row: &mut [f64; S] = unsafe { self.beta.get_mut(t * S..(t + 1) * S) }.try_into().expect("padded row");
        let mut flushed = false;
        for c in 0..S {
            let x = u[c] * inv;
            let lost = x < LOST;
            b_row[c] = if lost { 0.0 } else { x };
            flushed |= lost && x != 0.0;
        }
        carry.keep(u, norm, inv, flushed);
        unsafe { self.beta_norm.set(t, norm * MIX_UNSCALE) };
    }
}

/// Frame t of the forward recursion with the kernel for padded width S (0: the general one),
/// on AVX2 when `AVX`.
///
/// # Safety
/// `AVX` only on CPUs with AVX2.
#[inline(always)]
unsafe fn forward_frame<const S: usize, const AVX: bool>(
    fwd: &mut ScaledForward,
    t: usize,
    carry: &mut Carry<S>,
) -> bool {
    if S == 0 {
        return fwd.step(t);
    }
    #[cfg(target_arch = "x86_64")]
    if AVX {
        // SAFETY: the caller's guarantee.
        return unsafe { fixed_avx2::forward_step::<S>(fwd, t, carry) };
    }
    fwd.step_fixed::<S>(t, carry)
}

/// Frame t of the backward recursion (see [`forward_frame`]).
///
/// # Safety
/// `AVX` only on CPUs with AVX2.
#[inline(always)]
unsafe fn backward_frame<const S: usize, const AVX: bool>(
    bwd: &mut ScaledBackward,
    t: usize,
    t_len: usize,
    carry: &mut Carry<S>,
) {
    if S == 0 {
        return bwd.step(t, t_len);
    }
    #[cfg(target_arch = "x86_64")]
    if AVX {
        // SAFETY: the caller's guarantee.
        return unsafe { fixed_avx2::backward_step::<S>(bwd, t, t_len, carry) };
    }
    bwd.step_fixed::<S>(t, t_len, carry)
}

/// The forward recursion over all frames with the kernel for padded width S (0: the general
/// one), publishing its finished rows to `share` block by block; false when it gave up.
///
/// # Safety
/// `AVX` only on CPUs with AVX2.
#[inline(always)]
unsafe fn forward_pass<const S: usize, const AVX: bool>(
    fwd: &mut ScaledForward,
    t_len: usize,
    share: &SharedCombine<'_, '_>,
) -> bool {
    let mut carry = Carry::<S>::none();
    for t in 0..t_len {
        // SAFETY: the caller's guarantee.
        let ok = unsafe { forward_frame::<S, AVX>(fwd, t, &mut carry) };
        if !ok {
            share.forward_failed.store(true, Ordering::Release);
            return false;
        }
        if (t + 1) % COMBINE_FRAMES == 0 {
            share.forward_done.store(t + 1, Ordering::Release);
        }
    }
    share.forward_done.store(t_len, Ordering::Release);
    true
}

/// The backward recursion over all frames (see [`forward_pass`]).
///
/// # Safety
/// `AVX` only on CPUs with AVX2.
#[inline(always)]
unsafe fn backward_pass<const S: usize, const AVX: bool>(
    bwd: &mut ScaledBackward,
    t_len: usize,
    share: &SharedCombine<'_, '_>,
) {
    share.backward_started.store(true, Ordering::Release);
    let mut carry = Carry::<S>::none();
    for t in (0..t_len).rev() {
        // SAFETY: the caller's guarantee.
        unsafe { backward_frame::<S, AVX>(bwd, t, t_len, &mut carry) };
        if t % COMBINE_FRAMES == 0 {
            share.backward_from.store(t, Ordering::Release);
        }
    }
}

/// What a mutex holds, also when a thread panicked while holding it (the values are then
/// discarded by the panic anyway).
fn into_inner<T>(m: Mutex<T>) -> T {
    m.into_inner().unwrap_or_else(|e| e.into_inner())
}

/// [`into_inner`] for a lock held a moment.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The posteriors' step shared between the two threads of [`split_passes`], in blocks of
/// [`COMBINE_FRAMES`] as when it follows the recursions: whichever recursion finishes first
/// starts on the blocks of frames whose rows are both final (the first blocks once
/// the backward pass is done, the last ones once the forward pass is), then the other joins in;
/// what neither took is done after the recursions. Every block is made by the same code from the
/// same rows whoever takes it, so the results do not depend on it.
struct SharedCombine<'a, 'g> {
    chain: &'a Chain,
    st: usize,
    t_len: usize,
    want_xi: bool,
    emit: &'a [f64],
    alpha: Rows<'a>,
    beta: Rows<'a>,
    beta_norm: Rows<'a>,
    /// The forward rows of frames [0, this) are final.
    forward_done: AtomicUsize,
    forward_failed: AtomicBool,
    /// The backward rows of frames [this, T) are final.
    backward_from: AtomicUsize,
    backward_started: AtomicBool,
    /// Blocks nobody has taken yet: [front, back).
    untaken: Mutex<(usize, usize)>,
    gamma: Mutex<Vec<Option<&'g mut [f64]>>>,
    /// Per block, once made: its transition counts (`None`: a frame without posterior mass).
    parts: Mutex<Vec<Option<Option<Vec<f64>>>>>,
}

impl SharedCombine<'_, '_> {
    /// Makes blocks from the front (the backward pass is done, the forward one is published as it
    /// goes) or from the back (the other way round) until none is left; stops early if the rows
    /// it would wait for never come (the forward pass gave up).
    fn help(&self, from_front: bool) {
        loop {
            let b = {
                let mut untaken = lock(&self.untaken);
                if untaken.0 >= untaken.1 {
                    return;
                }
                if from_front {
                    untaken.0 += 1;
                    untaken.0 - 1
                } else {
                    untaken.1 -= 1;
                    untaken.1
                }
            };
            let t0 = b * COMBINE_FRAMES;
            let t1 = (t0 + COMBINE_FRAMES).min(self.t_len);
            if from_front {
                while self.forward_done.load(Ordering::Acquire) < t1 {
                    if self.forward_failed.load(Ordering::Acquire) {
                        return;
                    }
                    std::hint::spin_loop();
                }
            } else {
                while self.backward_from.load(Ordering::Acquire) > t0 {
                    std::hint::spin_loop();
                }
            }
            let gamma = lock(&self.gamma)[b].take().expect("a block taken once");
            let part = self.make(t0, t1, gamma);
            lock(&self.parts)[b] = Some(part);
        }
    }

    /// The posteriors of frames [t0, t1) into `gamma`, their transition counts returned.
    fn make(&self, t0: usize, t1: usize, gamma: &mut [f64]) -> Option<Vec<f64>> {
        let st = self.st;
        let beta_end = (t1 + 1).min(self.t_len);
        // SAFETY: the forward rows [t0, t1) and the backward rows [t0, beta_end) with their
        // normalisers are final (published before this block was started on, or written by this
        // thread), and neither pass writes them again.
        let (alpha, beta, beta_norm) = unsafe {
            (self.alpha.get(t0 * st..t1 * st), self.beta.get(t0 * st..beta_end * st), self.beta_norm.get(t0..t1))
        };
        let rows = PassRows {
            chain: self.chain,
            st,
            t_len: self.t_len,
            base: t0,
            alpha,
            beta,
            emit: &self.emit[t0 * st..beta_end * st],
            beta_norm,
        };
        combine_block_dispatch(&rows, t0, gamma, self.want_xi)
    }
}

/// Both recursions interleaved in one loop: forward frame i with backward frame T-1-i, two
/// independent chains of dependent operations in flight. No closures here: they would not be
/// compiled for the caller's target features.
///
/// # Safety
/// `AVX` only on CPUs with AVX2.
#[inline(always)]
unsafe fn fused_passes<const S: usize, const AVX: bool>(
    fwd: &mut ScaledForward,
    bwd: &mut ScaledBackward,
    t_len: usize,
) -> bool {
    let (mut fwd_carry, mut bwd_carry) = (Carry::<S>::none(), Carry::<S>::none());
    for i in 0..t_len {
        // SAFETY (both): the caller's guarantee.
        if !unsafe { forward_frame::<S, AVX>(fwd, i, &mut fwd_carry) } {
            return false;
        }
        unsafe { backward_frame::<S, AVX>(bwd, t_len - 1 - i, t_len, &mut bwd_carry) };
    }
    true
}

#[cfg(test)]
thread_local! {
    /// Set by tests on their thread: the recursions it starts use the portable kernels, to be
    /// compared with the AVX2 ones.
    static PORTABLE_KERNELS: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether the recursions run on AVX2: the CPU has it (and, in tests, the calling thread did not
/// ask for the portable kernels).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn avx2_recursions() -> bool {
    #[cfg(test)]
    if PORTABLE_KERNELS.with(|p| p.get()) {
        return false;
    }
    std::arch::is_x86_feature_detected!("avx2")
}

/// [`fused_passes`] with the AVX2 kernels when the CPU has AVX2.
#[inline(always)]
fn fused_passes_dispatch<const S: usize>(fwd: &mut ScaledForward, bwd: &mut ScaledBackward, t_len: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    if avx2_recursions() {
        #[target_feature(enable = "avx2")]
        unsafe fn fused_avx2<const S: usize>(fwd: &mut ScaledForward, bwd: &mut ScaledBackward, t_len: usize) -> bool {
            // SAFETY: AVX2 is present (this function's callers check).
            unsafe { fused_passes::<S, true>(fwd, bwd, t_len) }
        }
        // SAFETY: AVX2 is present (checked just above).
        return unsafe { fused_avx2::<S>(fwd, bwd, t_len) };
    }
    // SAFETY: the portable kernels.
    unsafe { fused_passes::<S, false>(fwd, bwd, t_len) }
}

/// [`forward_pass`] and [`backward_pass`] on two threads, each compiled for AVX2 when present;
/// each thread then helps with the posteriors (see [`SharedCombine`]). The forward thread helps
/// only if the backward pass has started (on the other thread, then): otherwise the backward pass
/// runs after it on this thread, and waiting for it would never end.
fn split_passes<const S: usize>(
    fwd: &mut ScaledForward,
    bwd: &mut ScaledBackward,
    t_len: usize,
    share: &SharedCombine<'_, '_>,
) -> bool {
    let forward_then_help = |ok: bool| {
        if ok && share.backward_started.load(Ordering::Acquire) {
            share.help(false);
        }
        ok
    };
    #[cfg(target_arch = "x86_64")]
    if avx2_recursions() {
        #[target_feature(enable = "avx2")]
        unsafe fn forward_avx2<const S: usize>(
            fwd: &mut ScaledForward,
            t_len: usize,
            share: &SharedCombine<'_, '_>,
        ) -> bool {
            // SAFETY: AVX2 is present (the caller checks).
            unsafe { forward_pass::<S, true>(fwd, t_len, share) }
        }
        #[target_feature(enable = "avx2")]
        unsafe fn backward_avx2<const S: usize>(bwd: &mut ScaledBackward, t_len: usize, share: &SharedCombine<'_, '_>) {
            // SAFETY: AVX2 is present (the caller checks).
            unsafe { backward_pass::<S, true>(bwd, t_len, share) }
        }
        // SAFETY: AVX2 is present (checked just above).
        let (ok, ()) = rayon::join(
            || forward_then_help(unsafe { forward_avx2::<S>(fwd, t_len, share) }),
            || {
                unsafe { backward_avx2::<S>(bwd, t_len, share) };
                share.help(true)
            },
        );
        return ok;
    }
    // SAFETY (both): the portable kernels.
    let (ok, ()) = rayon::join(
        || forward_then_help(unsafe { forward_pass::<S, false>(fwd, t_len, share) }),
        || {
            unsafe { backward_pass::<S, false>(bwd, t_len, share) };
            share.help(true)
        },
    );
    ok
}

/// Runs both recursions: on two threads for a long sequence when `split` allows, interleaved in one
/// loop otherwise. False when the forward pass gave up.
#[inline(always)]
fn run_recursions<const S: usize>(
    fwd: &mut ScaledForward,
    bwd: &mut ScaledBackward,
    t_len: usize,
    share: Option<&SharedCombine<'_, '_>>,
) -> bool {
    match share {
        Some(share) => split_passes::<S>(fwd, bwd, t_len, share),
        None => fused_passes_dispatch::<S>(fwd, bwd, t_len),
    }
}

/// Row stride of the scaled lattice for a chain: the padded width for the fixed-width kernels, K
/// for the general ones.
#[inline(always)]
pub(crate) fn scaled_stride(chain: &Chain) -> usize {
    if chain.mix_dense() && chain.k <= 32 { padded_width(chain.k) } else { chain.k }
}

/// Rabiner's scaled forward-backward in probability space, or `None` when what scaling dropped
/// might matter (see [`ScaledForward`]). The forward and backward recursions are independent
/// (each frame normalised on its own); they run interleaved in one loop, which keeps two chains of
/// dependent operations in flight, or on two threads when `split` allows it for a long sequence.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn forward_backward_scaled(
    chain: &Chain,
    logb: &[f64],
    emit: &mut [f64],
    shift: &mut [f64],
    lattice: &mut ScaledLattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
    split: bool,
) -> Option<f64> {
    let k = chain.k;
    let t_len = logb.len() / k;
    let st = scaled_stride(chain);
    let ScaledLattice { fwd: buffers, beta, beta_norm, w, .. } = lattice;
    grow_zeroed(beta, t_len * st);
    grow_zeroed(beta_norm, t_len);
    grow_zeroed(w, st);
    let want_xi = xi_sum.is_some();
    let n_blocks = t_len.div_ceil(COMBINE_FRAMES);
    let mut fwd = ScaledForward::new(chain, logb, emit, shift, st, false, buffers);
    let (beta_rows, norm_rows) = (Rows::new(&mut beta[..t_len * st]), Rows::new(&mut beta_norm[..t_len]));
    let mut bwd = ScaledBackward { chain, emit, stride: st, beta: beta_rows, beta_norm: norm_rows, w, error: 0.0 };
    // On two threads, the posteriors start as soon as one recursion is done (see `SharedCombine`).
    let share = (split && t_len >= SPLIT_FRAMES).then(|| SharedCombine {
        chain,
        st,
        t_len,
        want_xi,
        emit: fwd.emit,
        alpha: fwd.alpha,
        beta: beta_rows,
        beta_norm: norm_rows,
        forward_done: AtomicUsize::new(0),
        forward_failed: AtomicBool::new(false),
        backward_from: AtomicUsize::new(t_len),
        backward_started: AtomicBool::new(false),
        untaken: Mutex::new((0, n_blocks)),
        gamma: Mutex::new(gamma.chunks_mut(COMBINE_FRAMES * k).map(Some).collect()),
        parts: Mutex::new(vec![None; n_blocks]),
    });
    let ok = match if chain.mix_dense() && k <= 32 { st } else { 0 } {
        4 => run_recursions::<4>(&mut fwd, &mut bwd, t_len, share.as_ref()),
        8 => run_recursions::<8>(&mut fwd, &mut bwd, t_len, share.as_ref()),
        12 => run_recursions::<12>(&mut fwd, &mut bwd, t_len, share.as_ref()),
        16 => run_recursions::<16>(&mut fwd, &mut bwd, t_len, share.as_ref()),
        24 => run_recursions::<24>(&mut fwd, &mut bwd, t_len, share.as_ref()),
        32 => run_recursions::<32>(&mut fwd, &mut bwd, t_len, share.as_ref()),
        _ => run_recursions::<0>(&mut fwd, &mut bwd, t_len, share.as_ref()),
    };
    if !ok {
        return None;
    }
    let shared = share.map(|share| (into_inner(share.gamma), into_inner(share.parts)));
    let ll = fwd.log_likelihood();
    let fwd_error = fwd.error_bound();
    let mut bwd_error = bwd.error;
    let ForwardBuffers { alpha, patches, patch_emit, .. } = buffers;
    // (Blocks made during the recursions used the factors before any patch: made again below.)
    let shared = if patches.is_empty() { shared } else { None };
    if !patches.is_empty() {
        // Frames the forward pass redid: the backward pass must see the same factors.
        for (p, &(t, _)) in patches.iter().enumerate() {
            emit[t * st..t * st + k].copy_from_slice(&patch_emit[p * k..(p + 1) * k]);
        }
        let (beta, beta_norm) = (Rows::new(&mut beta[..t_len * st]), Rows::new(&mut beta_norm[..t_len]));
        let mut bwd = ScaledBackward { chain, emit, stride: st, beta, beta_norm, w, error: 0.0 };
        for t in (0..t_len).rev() {
            bwd.step(t, t_len);
        }
        bwd_error = bwd.error;
    }
    // The first frame's flushed backward values, weighed by its posterior mass.
    let s0: f64 = alpha[..k].iter().zip(&beta[..k]).map(|(a, b)| a * b).sum();
    let error = fwd_error + bwd_error + k as f64 * LOST / s0;
    if error.is_nan() || error > DROPPED_TOLERANCE {
        return None;
    }
    // Posteriors and transition counts, in fixed blocks of
    // frames (in parallel when allowed; summed in block order either way, so the result does not
    // depend on it).
    let rows = PassRows { chain, st, t_len, base: 0, alpha, beta, emit, beta_norm };
    let parts: Vec<Option<Vec<f64>>> = if let Some((left, mut made)) = shared {
        // The blocks neither thread took during the recursions.
        let left: Vec<(usize, &mut [f64])> =
            left.into_iter().enumerate().filter_map(|(b, g)| g.map(|g| (b, g))).collect();
        let rest: Vec<(usize, Option<Vec<f64>>)> = left
            .into_par_iter()
            .map(|(b, g)| (b, combine_block_dispatch(&rows, b * COMBINE_FRAMES, g, want_xi)))
            .collect();
        for (b, part) in rest {
            made[b] = Some(part);
        }
        made.into_iter().map(|part| part.expect("every block made")).collect()
    } else if split && t_len >= SPLIT_FRAMES {
        // (On two threads after a patch: every block again.)
        gamma
            .par_chunks_mut(COMBINE_FRAMES * k)
            .enumerate()
            .map(|(b, g)| {
                let t0 = b * COMBINE_FRAMES;
                combine_block_dispatch(&rows, t0, g, want_xi)
            })
            .collect()
    } else {
        // A plain loop (a closure would not be compiled for the caller's target features).
        let mut parts = Vec::with_capacity(t_len.div_ceil(COMBINE_FRAMES));
        for (b, g) in gamma.chunks_mut(COMBINE_FRAMES * k).enumerate() {
            let t0 = b * COMBINE_FRAMES;
            parts.push(combine_block(&rows, t0, g, want_xi));
        }
        parts
    };
    let mut xi_total = vec![0.0; if want_xi { k * k } else { 0 }];
    for part in parts {
        for (a, b) in xi_total.iter_mut().zip(&part?) {
            *a += b;
        }
    }
    if let Some(xi) = xi_sum {
        for (x, t) in xi.iter_mut().zip(&xi_total) {
            *x += t;
        }
    }
    Some(ll)
}

/// Frames per block of the scaled pass's last step (posteriors and transition counts).
const COMBINE_FRAMES: usize = 1024;

/// What the scaled pass's last step reads: the chain, the rows' stride, the frame count, the
/// forward and backward rows, the emission factors and the backward normalisers, each from frame
/// `base` on (0 for the whole lattice).
#[derive(Clone, Copy)]
struct PassRows<'a> {
    chain: &'a Chain,
    st: usize,
    t_len: usize,
    base: usize,
    alpha: &'a [f64],
    beta: &'a [f64],
    emit: &'a [f64],
    beta_norm: &'a [f64],
}

/// [`combine_block`] compiled for AVX2 when present (for the worker threads).
fn combine_block_dispatch(rows: &PassRows, t0: usize, gamma: &mut [f64], want_xi: bool) -> Option<Vec<f64>> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2(rows: &PassRows, t0: usize, gamma: &mut [f64], want_xi: bool) -> Option<Vec<f64>> {
            combine_block(rows, t0, gamma, want_xi)
        }
        // SAFETY: AVX2 is present (checked just above).
        return unsafe { avx2(rows, t0, gamma, want_xi) };
    }
    combine_block(rows, t0, gamma, want_xi)
}

/// Posteriors of the frames from `t0` (as many as `gamma` holds) and their transition counts
/// Σ_t ξ_t(i, j) (K x K, if `want_xi`); `None` when a frame has no posterior mass.
#[inline(always)]
fn combine_block(rows: &PassRows, t0: usize, gamma: &mut [f64], want_xi: bool) -> Option<Vec<f64>> {
    let &PassRows { chain, st, t_len, base, alpha, beta, emit, beta_norm } = rows;
    match st {
        4 => return combine_block_fixed::<4>(rows, t0, gamma, want_xi),
        8 => return combine_block_fixed::<8>(rows, t0, gamma, want_xi),
        12 => return combine_block_fixed::<12>(rows, t0, gamma, want_xi),
        16 => return combine_block_fixed::<16>(rows, t0, gamma, want_xi),
        24 => return combine_block_fixed::<24>(rows, t0, gamma, want_xi),
        32 => return combine_block_fixed::<32>(rows, t0, gamma, want_xi),
        _ => {}
    }
    let k = chain.k;
    let n = gamma.len() / k;
    // Frames of this block that have a successor, and their forward values scaled for ξ.
    let n_xi = n.min(t_len - 1 - t0.min(t_len - 1));
    let mut alpha_xi = vec![0.0; if want_xi { n_xi * st } else { 0 }];
    for (i, g_t) in gamma.chunks_exact_mut(k).enumerate() {
        let t = t0 + i;
        let r = t - base;
        let (a_t, b_t) = (&alpha[r * st..r * st + k], &beta[r * st..r * st + k]);
        let mut s = 0.0;
        for ((g, &a), &b) in g_t.iter_mut().zip(a_t).zip(b_t) {
            *g = a * b;
            s += *g;
        }
        if !(s > SAFE_SUM && s.is_finite()) {
            return None;
        }
        let inv = 1.0 / s;
        for g in g_t.iter_mut() {
            *g *= inv;
        }
        if want_xi && i < n_xi {
            // Σ_ij α_t(i) a_ij w_t(j) = Σ_i α_t(i) β_t(i) · norm_t.
            let scale = inv / beta_norm[r];
            for (x, &a) in alpha_xi[i * st..i * st + k].iter_mut().zip(a_t) {
                *x = a * scale;
            }
        }
    }
    let mut xi = vec![0.0; if want_xi { k * k } else { 0 }];
    if want_xi && n_xi > 0 {
        // w_t = e_{t+1} ⊙ β_{t+1}, as the backward pass made it.
        let mut w = vec![0.0; n_xi * st];
        for (i, w_t) in w.chunks_exact_mut(st).enumerate() {
            let u = (t0 + i + 1 - base) * st;
            for ((w, &e), &b) in w_t[..k].iter_mut().zip(&emit[u..u + k]).zip(&beta[u..u + k]) {
                *w = e * b;
            }
        }
        xi_products(chain, st, n_xi, &alpha_xi, &w, &mut xi);
    }
    Some(xi)
}

/// Σ_t ξ_t(i, j) = a_ij Σ_t α'_t(i) w_t(j) over `n_xi` frames whose scaled forward values α'
/// and backward weights w are rows of `st` values, into `xi` (K x K).
fn xi_products(chain: &Chain, st: usize, n_xi: usize, alpha_xi: &[f64], w: &[f64], xi: &mut [f64]) {
    let k = chain.k;
    if chain.mix_dense() {
        // One K x K product over the block's frames.
        let a = MatRef::from_row_major_slice_with_stride(alpha_xi, n_xi, k, st);
        let wm = MatRef::from_row_major_slice_with_stride(w, n_xi, k, st);
        matmul(MatMut::from_row_major_slice_mut(xi, k, k), Accum::Replace, a.transpose(), wm, 1.0, Par::Seq);
        crate::gaussian::clear_upper_simd_state();
        for (x, &a) in xi.iter_mut().zip(&chain.trans) {
            *x *= a;
        }
    } else {
        for i in 0..n_xi {
            let a_t = &alpha_xi[i * st..i * st + k];
            let w_t = &w[i * st..i * st + k];
            for s in 0..k {
                let ai = a_t[s];
                if ai == 0.0 {
                    continue;
                }
                for &(j, a) in &chain.adj().succs[s] {
                    xi[s * k + j] += ai * a * w_t[j];
                }
            }
        }
    }
}

/// [`combine_block`] for rows of the fixed-width kernels (stride S, padding zero): each frame's
/// products and sum over whole vectors, and the rows of ξ's factors made whole and appended
/// (no zeroing of scratch, no per-state loops). Posterior rows are stored S wide where the
/// block has room (the overlap is the next frame's row, written after), K wide at its end.
#[inline(always)]
fn combine_block_fixed<const S: usize>(
    rows: &PassRows,
    t0: usize,
    gamma: &mut [f64],
    want_xi: bool,
) -> Option<Vec<f64>> {
    let &PassRows { chain, t_len, base, alpha, beta, emit, beta_norm, .. } = rows;
    let k = chain.k;
    let n = gamma.len() / k;
    let n_xi = n.min(t_len - 1 - t0.min(t_len - 1));
    let row = |m: &[f64], t: usize| -> [f64; S] { m[t * S..(t + 1) * S].try_into().expect("padded row") };
    let mut alpha_xi = Vec::with_capacity(if want_xi { n_xi * S } else { 0 });
    for i in 0..n {
        let r = t0 + i - base;
        let (a_t, b_t) = (row(alpha, r), row(beta, r));
        let mut g = [0.0f64; S];
        for c in 0..S {
            g[c] = a_t[c] * b_t[c];
        }
        let s = tree_sum(&g);
        if !(s > SAFE_SUM && s.is_finite()) {
            return None;
        }
        let inv = 1.0 / s;
        for v in g.iter_mut() {
            *v *= inv;
        }
        if i * k + S <= gamma.len() {
            gamma[i * k..i * k + S].copy_from_slice(&g);
        } else {
            gamma[i * k..(i + 1) * k].copy_from_slice(&g[..k]);
        }
        if want_xi && i < n_xi {
            // Σ_ij α_t(i) a_ij w_t(j) = Σ_i α_t(i) β_t(i) · norm_t.
            let scale = inv / beta_norm[r];
            let mut x = [0.0f64; S];
            for c in 0..S {
                x[c] = a_t[c] * scale;
            }
            alpha_xi.extend_from_slice(&x);
        }
    }
    let mut xi = vec![0.0; if want_xi { k * k } else { 0 }];
    if want_xi && n_xi > 0 {
        // w_t = e_{t+1} ⊙ β_{t+1}, as the backward pass made it.
        let mut w = Vec::with_capacity(n_xi * S);
        for i in 0..n_xi {
            let (e, b) = (row(emit, t0 + i + 1 - base), row(beta, t0 + i + 1 - base));
            let mut w_t = [0.0f64; S];
            for c in 0..S {
                w_t[c] = e[c] * b[c];
            }
            w.extend_from_slice(&w_t);
        }
        xi_products(chain, S, n_xi, &alpha_xi, &w, &mut xi);
    }
    Some(xi)
}

/// The scaled forward pass alone, in `strict` mode (forward-only scoring, see [`ScaledForward`]):
/// the log-likelihood, or `None` when a drop may matter.
fn scaled_log_likelihood(chain: &Chain, logb: &[f64], lattice: &mut ScaledLattice) -> Option<f64> {
    let k = chain.k;
    let t_len = logb.len() / k;
    let ScaledLattice { emit, shift, fwd: buffers, .. } = lattice;
    emit.resize(t_len * k, 0.0);
    shift.resize(t_len, 0.0);
    emission_factors(logb, k, k, emit, shift);
    let mut fwd = ScaledForward::new(chain, logb, emit, shift, k, true, buffers);
    (0..t_len).all(|t| fwd.step(t)).then(|| fwd.log_likelihood())
}

/// e^x of every value of `v` in place (0 below −700), vectorised ([`exp_kernel`]): in AVX2 with fused
/// multiply-adds where the processor has them, else in the portable form. Within 2 ulp of
/// `f64::exp`, and several times faster over a slice than one `exp` call per value.
pub fn exp_in_place(v: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        #[target_feature(enable = "avx2,fma")]
        fn avx2_fma(v: &mut [f64]) {
            for x in v.iter_mut() {
                *x = exp_kernel::<true>(*x);
            }
        }
        // SAFETY: AVX2 and FMA are present (checked just above).
        return unsafe { avx2_fma(v) };
    }
    exp_in_place_portable(v);
}

/// [`exp_in_place`] without fused multiply-adds, on any processor.
fn exp_in_place_portable(v: &mut [f64]) {
    for x in v.iter_mut() {
        *x = exp_kernel::<false>(*x);
    }
}

/// Taylor coefficients 1/n! of e^r up to r^13: on |r| ≤ ln 2 / 2 the truncation is below half an ulp
/// (the exponential kernels here and in [`crate::banded`]).
pub(crate) const EXP_TAYLOR: [f64; 14] = [
    1.0,
    1.0,
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
    1.0 / 40320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
    1.0 / 6_227_020_800.0,
];

/// e^x, or 0 below [`EXP_CUTOFF`], written so that the compiler vectorises a loop of it
/// (branch-free: Cody-Waite reduction by ln 2, degree-13 Taylor polynomial on |r| ≤ ln 2 / 2,
/// exponent assembled from the rounding constant's bits). Within 2 ulp of `f64::exp`. `FMA`
/// evaluates the reduction and the polynomial with fused multiply-adds (see
/// [`emission_factors_any`]).
#[inline(always)]
fn exp_kernel<const FMA: bool>(x: f64) -> f64 {
    // fdlibm's split of ln 2: the high part has 32 trailing zero bits, so n · LN2_HI is exact.
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    const SHIFTER: f64 = 6_755_399_441_055_744.0; // 1.5 · 2^52: adding it rounds to an integer
    const C: [f64; 14] = EXP_TAYLOR;
    let madd = |a: f64, b: f64, c: f64| if FMA { a.mul_add(b, c) } else { a * b + c };
    let xc = x.clamp(-708.0, 709.0);
    let kf = madd(xc, std::f64::consts::LOG2_E, SHIFTER);
    let n = kf - SHIFTER;
    let r = madd(-n, LN2_LO, madd(-n, LN2_HI, xc));
    // Estrin's scheme: four dependent steps instead of Horner's thirteen, so that the loop is
    // bound by the multiply-adds' throughput rather than by one chain's latency.
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let q: [f64; 7] = std::array::from_fn(|i| madd(C[2 * i + 1], r, C[2 * i]));
    let s0 = madd(q[1], r2, q[0]);
    let s1 = madd(q[3], r2, q[2]);
    let s2 = madd(q[5], r2, q[4]);
    let u0 = madd(s1, r4, s0);
    let u1 = madd(q[6], r4, s2);
    let p = madd(u1, r8, u0);
    let e = (kf.to_bits() as i64 - SHIFTER.to_bits() as i64 + 1023) << 52;
    let y = p * f64::from_bits(e as u64);
    if x > EXP_CUTOFF { y } else { 0.0 }
}

/// ln x, written so that the compiler vectorises a loop of it (branch-free): fdlibm's reduction
/// x = 2^k (1 + f) with √2/2 < 1 + f ≤ √2 and its polynomial in s = f / (2 + f), the exponent read
/// from the bits (subnormals scaled by 2^54 first). Within 1 ulp of `f64::ln`; 0 gives −∞, +∞
/// gives +∞, negative numbers and NaN give NaN.
#[inline(always)]
fn ln_kernel(x: f64) -> f64 {
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    // fdlibm's Lg1..Lg7 (e_log.c), as bits.
    const LG: [f64; 7] = [
        f64::from_bits(0x3fe5_5555_5555_5593),
        f64::from_bits(0x3fd9_9999_9997_fa04),
        f64::from_bits(0x3fd2_4924_9422_9359),
        f64::from_bits(0x3fcc_71c5_1d8e_78af),
        f64::from_bits(0x3fc7_4664_96cb_03de),
        f64::from_bits(0x3fc3_9a09_d078_c69f),
        f64::from_bits(0x3fc2_f112_df3e_5244),
    ];
    const TWO54: f64 = 18_014_398_509_481_984.0;
    let tiny = x < f64::MIN_POSITIVE;
    let xs = if tiny { x * TWO54 } else { x };
    let bits = xs.to_bits();
    let mut k = ((bits >> 52) & 0x7ff) as i64 - 1023 - if tiny { 54 } else { 0 };
    let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    let high = m > std::f64::consts::SQRT_2;
    let m = if high { 0.5 * m } else { m };
    k += high as i64;
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    let w = z * z;
    let t1 = w * (LG[1] + w * (LG[3] + w * LG[5]));
    let t2 = z * (LG[0] + w * (LG[2] + w * (LG[4] + w * LG[6])));
    let r = t2 + t1;
    let hfsq = 0.5 * f * f;
    let kf = k as f64;
    let y = kf * LN2_HI - ((hfsq - (s * (hfsq + r) + kf * LN2_LO)) - f);
    let special = if x == 0.0 {
        f64::NEG_INFINITY
    } else if x == f64::INFINITY {
        x
    } else {
        f64::NAN
    };
    if x > 0.0 && x < f64::INFINITY { y } else { special }
}

/// Exact forward-backward over the whole double range (see the module docs): the fallback of the
/// scaled pass on dense chains. Values are kept as logarithms where a common scale would lose them;
/// the exponentials and logarithms of whole rows (and, for the posteriors and transition counts,
/// of the whole lattice) go through the vectorised kernels [`exp_kernel`] and [`ln_kernel`].
fn forward_backward_exact(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2_fma(
            chain: &Chain,
            logb: &[f64],
            lattice: &mut Lattice,
            gamma: &mut [f64],
            xi_sum: Option<&mut [f64]>,
        ) -> f64 {
            forward_backward_exact_any::<true>(chain, logb, lattice, gamma, xi_sum)
        }
        // SAFETY: AVX2 and FMA are present (checked just above).
        return unsafe { avx2_fma(chain, logb, lattice, gamma, xi_sum) };
    }
    forward_backward_exact_any::<false>(chain, logb, lattice, gamma, xi_sum)
}

/// [`forward_backward_exact`]; `FMA` as in [`emission_factors_any`].
#[inline(always)]
fn forward_backward_exact_any<const FMA: bool>(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
) -> f64 {
    let k = chain.k;
    let logs = chain.logs();
    let t_len = logb.len() / k;
    for v in [&mut lattice.log_alpha, &mut lattice.log_beta, &mut lattice.log_w, &mut lattice.w] {
        grow_zeroed(v, t_len * k);
    }
    grow_zeroed(&mut lattice.log_norm, t_len);
    grow_zeroed(&mut lattice.w_max, t_len);
    let Lattice { log_alpha: la, log_beta: lb, log_norm: ln, log_w: lw_all, w: w_all, w_max, .. } = lattice;
    // Forward: the normalised values go to `w_all` (0 for deep states, whose exact logarithms go
    // straight to `la`), then `la` takes the logarithms of the others, all in one pass.
    let mut state = ForwardState::new(k);
    let mut ll = 0.0;
    for t in 0..t_len {
        let c = forward_step(chain, &mut state, &logb[t * k..(t + 1) * k], t == 0);
        ln[t] = c;
        ll += c;
        if ll == f64::NEG_INFINITY {
            return ll;
        }
        let (a_row, la_row) = (&mut w_all[t * k..(t + 1) * k], &mut la[t * k..(t + 1) * k]);
        a_row.copy_from_slice(&state.alpha);
        for i in 0..k {
            if state.alpha[i] == 0.0 {
                la_row[i] = state.log_alpha(i);
            }
        }
    }
    for (l, &a) in la.iter_mut().zip(w_all.iter()) {
        let v = ln_kernel(a);
        *l = if a > 0.0 { v } else { *l };
    }
    // Backward in the same normalisation: log w_j = log b_{t+1}(j) − log c_{t+1} + log β_{t+1}(j),
    // log β_t(i) = log Σ_j a_ij w_j. The weights are kept for the ξ sums below. Dense chains mix
    // with the padded transposed matrix, whose sums are 2^600 times too large (see MIX_SCALE):
    // products of weights and small transition probabilities do not underflow there.
    let mut sums = vec![0.0; k];
    lb[(t_len - 1) * k..].fill(0.0);
    for t in (0..t_len - 1).rev() {
        let (done, next) = lb.split_at_mut((t + 1) * k);
        let (lb_t, lb_next) = (&mut done[t * k..], &next[..k]);
        let lw = &mut lw_all[t * k..(t + 1) * k];
        let w = &mut w_all[t * k..(t + 1) * k];
        let row = &logb[(t + 1) * k..(t + 2) * k];
        let c_next = ln[t + 1];
        let mut mw = f64::NEG_INFINITY;
        for ((l, &b), &beta) in lw.iter_mut().zip(row).zip(lb_next) {
            *l = b - c_next + beta;
            mw = mw.max(*l);
        }
        for (x, &l) in w.iter_mut().zip(lw.iter()) {
            *x = exp_kernel::<FMA>(l - mw);
        }
        w_max[t] = mw;
        let unscale = if chain.mix_dense() {
            mix_rows(w, &chain.adj().trans_t_pad, &mut sums);
            MIX_UNSCALE
        } else {
            for (i, s) in sums.iter_mut().enumerate() {
                *s = chain.adj().succs[i].iter().map(|&(j, a)| a * w[j]).sum::<f64>();
            }
            1.0
        };
        let mut any_slow = false;
        for (l, s) in lb_t.iter_mut().zip(sums.iter_mut()) {
            *s *= unscale;
            let v = mw + ln_kernel(*s);
            any_slow |= *s <= SAFE_SUM;
            *l = v;
        }
        if any_slow {
            for i in 0..k {
                if sums[i] > SAFE_SUM {
                    continue;
                }
                let mut m = f64::NEG_INFINITY;
                for &(j, _) in &chain.adj().succs[i] {
                    m = m.max(logs.log_trans[i * k + j] + lw[j]);
                }
                lb_t[i] = if m == f64::NEG_INFINITY {
                    m
                } else {
                    let mut acc = 0.0;
                    for &(j, _) in &chain.adj().succs[i] {
                        acc += (logs.log_trans[i * k + j] + lw[j] - m).exp();
                    }
                    m + acc.ln()
                };
            }
        }
    }
    // Posteriors, normalised per frame as hmmlearn does.
    for ((row, a), b) in gamma.chunks_exact_mut(k).zip(la.chunks_exact(k)).zip(lb.chunks_exact(k)) {
        let mut m = f64::NEG_INFINITY;
        for ((g, &x), &y) in row.iter_mut().zip(a).zip(b) {
            *g = x + y;
            m = m.max(*g);
        }
        for g in row.iter_mut() {
            *g -= m;
        }
    }
    for g in gamma.iter_mut() {
        *g = exp_kernel::<FMA>(*g);
    }
    for row in gamma.chunks_exact_mut(k) {
        let s: f64 = row.iter().sum();
        for g in row.iter_mut() {
            *g /= s;
        }
    }
    if let Some(xi) = xi_sum
        && t_len > 1
    {
        // ξ_t(i, j) = exp(la_i − ma) a_ij w_j e^f with f = ma + mw: the first factors of all frames
        // at once (into `lb`, no longer needed), then the sums. These use the padded matrix, 2^600
        // times too large (see MIX_SCALE), and are unscaled once at the end, so that small terms
        // stay clear of subnormal numbers; no term overflows while e^f ≤ e^184 (2^600 = e^416).
        // A frame with a larger f takes logarithms instead.
        let a_exp = lb;
        let scale = ln;
        let mut local = vec![0.0; k * k];
        let st = padded_width(k);
        let trans_pad = &chain.adj().trans_pad;
        for t in 0..t_len - 1 {
            let (a, l) = (&mut a_exp[t * k..(t + 1) * k], &la[t * k..(t + 1) * k]);
            let ma = l.iter().fold(f64::NEG_INFINITY, |m, &x| m.max(x));
            for (e, &x) in a.iter_mut().zip(l) {
                *e = x - ma;
            }
            scale[t] = ma + w_max[t];
        }
        for e in a_exp[..(t_len - 1) * k].iter_mut() {
            *e = exp_kernel::<FMA>(*e);
        }
        for t in 0..t_len - 1 {
            let f = scale[t];
            let (a, w) = (&a_exp[t * k..(t + 1) * k], &w_all[t * k..(t + 1) * k]);
            if f <= 184.0 {
                // Any product lost to underflow is below 1e-308 of ξ's frame total.
                let sc = f.exp();
                for (i, &ai) in a.iter().enumerate() {
                    if ai == 0.0 {
                        continue;
                    }
                    let ai = ai * sc;
                    let row = &mut local[i * k..(i + 1) * k];
                    for ((x, &aij), &wj) in row.iter_mut().zip(&trans_pad[i * st..i * st + k]).zip(w) {
                        *x += ai * aij * wj;
                    }
                }
            } else {
                let lw = &lw_all[t * k..(t + 1) * k];
                for i in 0..k {
                    for &(j, _) in &chain.adj().succs[i] {
                        local[i * k + j] += exp_or_zero(la[t * k + i] + logs.log_trans[i * k + j] + lw[j]) * MIX_SCALE;
                    }
                }
            }
        }
        for (x, l) in xi.iter_mut().zip(&local) {
            *x += l * MIX_UNSCALE;
        }
    }
    ll
}

/// Viterbi path and its joint log-probability (log space, ties broken towards the lower state index
/// as hmmlearn does). Returns −∞ and an arbitrary path when the sequence is impossible. Dense
/// chains of up to 256 states run [`viterbi_dense`].
/// `lattice` lends its buffers to the dense kernel.
pub(crate) fn viterbi(chain: &Chain, logb: &[f64], path: &mut Vec<usize>, lattice: &mut Lattice) -> f64 {
    if viterbi_blocks_apply(chain) {
        viterbi_dense(chain, logb, path, lattice)
    } else {
        viterbi_scalar(chain, logb, path)
    }
}

/// [`viterbi`] state by state, backtracking by recomputing each frame's best predecessor (sparse
/// chains; the reference of [`viterbi_dense`] in tests).
fn viterbi_scalar(chain: &Chain, logb: &[f64], path: &mut Vec<usize>) -> f64 {
    let k = chain.k;
    let logs = chain.logs();
    let t_len = logb.len() / k;
    let mut delta = vec![0.0; t_len * k];
    for j in 0..k {
        delta[j] = logs.log_start[j] + logb[j];
    }
    for t in 1..t_len {
        let (done, next) = delta.split_at_mut(t * k);
        let prev = &done[(t - 1) * k..];
        for j in 0..k {
            let mut best = f64::NEG_INFINITY;
            if chain.dense {
                for (&p, &l) in prev.iter().zip(&logs.log_trans_t[j * k..(j + 1) * k]) {
                    let v = p + l;
                    if v > best {
                        best = v;
                    }
                }
            } else {
                for &(i, _) in &chain.adj().preds[j] {
                    let v = prev[i] + logs.log_trans[i * k + j];
                    if v > best {
                        best = v;
                    }
                }
            }
            next[j] = best + logb[t * k + j];
        }
    }
    let last = &delta[(t_len - 1) * k..];
    let mut state = argmax(last);
    let score = last[state];
    path.clear();
    path.resize(t_len, 0);
    path[t_len - 1] = state;
    for t in (0..t_len - 1).rev() {
        let row = &delta[t * k..(t + 1) * k];
        let mut best = f64::NEG_INFINITY;
        let mut arg = 0;
        for (i, &d) in row.iter().enumerate() {
            let v = d + logs.log_trans[i * k + state];
            if v > best {
                best = v;
                arg = i;
            }
        }
        state = arg;
        path[t] = state;
    }
    score
}

/// Viterbi for dense chains, four states at a time: each frame takes, for every state j at
/// once, the best of δ_{t−1}(i) + ln a_ij over i in increasing order (a strictly larger value
/// replaces the best, so ties go to the lower i, as the backtracking of hmmlearn chooses) and
/// records the winning i; the path then follows these back-pointers. The comparisons are the
/// ones a backtracking pass would make, so the path is the same. Needs [`viterbi_blocks_apply`].
fn viterbi_dense(chain: &Chain, logb: &[f64], path: &mut Vec<usize>, lattice: &mut Lattice) -> f64 {
    let k = chain.k;
    let t_len = logb.len() / k;
    viterbi_dense_blocks(chain, t_len, t_len.max(1), lattice, path, |start, out| {
        out.copy_from_slice(&logb[start * k..start * k + out.len()]);
    })
}

/// Whether [`viterbi_dense_blocks`] takes this chain: dense, with back-pointers that fit a byte.
pub(crate) fn viterbi_blocks_apply(chain: &Chain) -> bool {
    chain.dense && chain.k <= 256
}

/// [`viterbi_dense`] over a sequence of `t_len` frames whose log emissions are asked for `block`
/// frames at a time: `fill(start, out)` writes the rows of frames `start..` into `out` (as many
/// rows as it holds), and the recursion runs over them while they are in cache. Only two rows
/// of δ and one byte per state and frame (the back-pointers) are kept, so decoding a long
/// sequence holds neither its whole emission lattice nor a δ lattice. Needs
/// [`viterbi_blocks_apply`].
pub(crate) fn viterbi_dense_blocks(
    chain: &Chain,
    t_len: usize,
    block: usize,
    lattice: &mut Lattice,
    path: &mut Vec<usize>,
    fill: impl FnMut(usize, &mut [f64]),
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        fn avx2(
            chain: &Chain,
            t_len: usize,
            block: usize,
            lattice: &mut Lattice,
            path: &mut Vec<usize>,
            fill: impl FnMut(usize, &mut [f64]),
        ) -> f64 {
            viterbi_dense_any::<true>(chain, t_len, block, lattice, path, fill)
        }
        // SAFETY: AVX2 is present (checked just above).
        return unsafe { avx2(chain, t_len, block, lattice, path, fill) };
    }
    viterbi_dense_any::<false>(chain, t_len, block, lattice, path, fill)
}

/// The recursion of [`viterbi_dense_blocks`], four states at a time; `AVX2` (only inlined into a
/// function compiled for it, on a machine that has it) takes chains of up to 16 states through
/// [`viterbi_frame_avx2`].
#[inline(always)]
fn viterbi_dense_any<const AVX2: bool>(
    chain: &Chain,
    t_len: usize,
    block: usize,
    lattice: &mut Lattice,
    path: &mut Vec<usize>,
    mut fill: impl FnMut(usize, &mut [f64]),
) -> f64 {
    debug_assert!(viterbi_blocks_apply(chain) && block > 0);
    let k = chain.k;
    let Lattice { log_alpha: rows, log_beta: emissions, w: lt, back, .. } = lattice;
    emissions.resize(block.min(t_len) * k, 0.0);
    let mut state = ViterbiDense::new(chain, t_len, rows, lt, back);
    let mut start = 0;
    while start < t_len {
        let n = block.min(t_len - start);
        let logb = &mut emissions[..n * k];
        fill(start, logb);
        state.frames::<AVX2>(start, logb);
        start += n;
    }
    state.finish(path)
}

/// The state of [`viterbi_dense_any`] between blocks of frames: ln a_ij in rows padded with −∞
/// (padding states are never chosen), δ of the previous and the current frame, and the
/// back-pointers (every entry of frames 1.. is written before it is read).
struct ViterbiDense<'a> {
    chain: &'a Chain,
    w: usize,
    lt: &'a [f64],
    prev: &'a mut [f64],
    next: &'a mut [f64],
    back: &'a mut [u8],
}

impl<'a> ViterbiDense<'a> {
    fn new(
        chain: &'a Chain,
        t_len: usize,
        rows: &'a mut Vec<f64>,
        lt: &'a mut Vec<f64>,
        back: &'a mut Vec<u8>,
    ) -> Self {
        let k = chain.k;
        let logs = chain.logs();
        let w = k.div_ceil(4) * 4;
        lt.clear();
        lt.resize(k * w, f64::NEG_INFINITY);
        for i in 0..k {
            lt[i * w..i * w + k].copy_from_slice(&logs.log_trans[i * k..(i + 1) * k]);
        }
        rows.clear();
        rows.resize(2 * w, f64::NEG_INFINITY);
        back.resize(t_len * k, 0);
        let (prev, next) = rows.split_at_mut(w);
        Self { chain, w, lt, prev, next, back }
    }

    /// Frames `start..` (as many as `logb` holds rows of K log emissions), in order.
    #[inline(always)]
    fn frames<const AVX2: bool>(&mut self, start: usize, logb: &[f64]) {
        let (k, w) = (self.chain.k, self.w);
        let logs = self.chain.logs();
        let lt = self.lt;
        for (r, e) in logb.chunks_exact(k).enumerate() {
            let t = start + r;
            if t == 0 {
                for (j, d) in self.prev[..k].iter_mut().enumerate() {
                    *d = logs.log_start[j] + e[j];
                }
                continue;
            }
            let bp = &mut self.back[t * k..(t + 1) * k];
            let (prev, next) = (&*self.prev, &mut *self.next);
            #[cfg(target_arch = "x86_64")]
            let vectorised = AVX2 && w <= 16;
            #[cfg(not(target_arch = "x86_64"))]
            let vectorised = false;
            if vectorised {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: AVX2 is present (`AVX2` is only set under the check); `lt` holds k rows
                // of w values and `next` w values.
                unsafe {
                    match w / 4 {
                        1 => viterbi_frame_avx2::<1>(&prev[..k], lt, next, bp),
                        2 => viterbi_frame_avx2::<2>(&prev[..k], lt, next, bp),
                        3 => viterbi_frame_avx2::<3>(&prev[..k], lt, next, bp),
                        _ => viterbi_frame_avx2::<4>(&prev[..k], lt, next, bp),
                    }
                }
            } else {
                for (b, out) in next.chunks_exact_mut(4).enumerate() {
                    let (best, from) = viterbi_lanes(&prev[..k], lt, w, 4 * b);
                    out.copy_from_slice(&best);
                    for (l, &f) in from.iter().enumerate().take(k.saturating_sub(4 * b)) {
                        bp[4 * b + l] = f as u8;
                    }
                }
            }
            for (d, &x) in next[..k].iter_mut().zip(e) {
                *d += x;
            }
            std::mem::swap(&mut self.prev, &mut self.next);
        }
    }

    /// The path (following the back-pointers from the best last state) and its score; an empty
    /// path and 0 for an empty sequence.
    fn finish(self, path: &mut Vec<usize>) -> f64 {
        let k = self.chain.k;
        let t_len = self.back.len() / k;
        path.clear();
        if t_len == 0 {
            return 0.0;
        }
        let last = &self.prev[..k];
        let mut state = argmax(last);
        let score = last[state];
        path.resize(t_len, 0);
        path[t_len - 1] = state;
        for t in (1..t_len).rev() {
            state = self.back[t * k + state] as usize;
            path[t - 1] = state;
        }
        score
    }
}

/// [`viterbi_dense_blocks`] with a second thread of the pool making the log emissions of blocks
/// from the back of the sequence while this one decodes from the front: `produce(b, out)` writes
/// the rows of block b (frames `b·block..`, as many as `out` holds) and may run on either thread.
/// The calling thread makes each block it reaches that the helper has not finished (in the
/// lattice's block buffer, as [`viterbi_dense_blocks`] does) and uses the helper's blocks (kept in
/// `tail`, resized here) once they are ready. It never waits for the helper: a helper that has not
/// started when the decoding is done is called off ([`HelperSession`]), and one that is running is
/// waited for only until it finishes the block in hand. So a pool whose threads are asleep (a
/// Python session between calls) or busy costs nothing but the offer. Same values, path and score
/// as [`viterbi_dense_blocks`] with the same blocks.
pub(crate) fn viterbi_dense_pipelined(
    chain: &Chain,
    t_len: usize,
    block: usize,
    lattice: &mut Lattice,
    path: &mut Vec<usize>,
    tail: &mut Vec<f64>,
    produce: &(dyn Fn(usize, &mut [f64]) + Sync),
) -> f64 {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicBool, Ordering};
    debug_assert!(viterbi_blocks_apply(chain) && block > 0);
    let k = chain.k;
    let n_blocks = t_len.div_ceil(block);
    grow_zeroed(tail, t_len * k);
    let work = TailWork {
        blocks: tail[..t_len * k].chunks_mut(block * k).map(Mutex::new).collect(),
        ready: (0..n_blocks).map(|_| AtomicBool::new(false)).collect(),
        unclaimed: Mutex::new((0, n_blocks)),
        produce,
    };
    let Lattice { log_alpha: rows, log_beta: scratch, w: lt, back, .. } = lattice;
    scratch.resize(block.min(t_len) * k, 0.0);
    let mut state = ViterbiDense::new(chain, t_len, rows, lt, back);
    let session = HelperSession::offer(&work);
    for b in 0..n_blocks {
        let start = b * block;
        let n = block.min(t_len - start) * k;
        let mine = {
            let mut u = work.unclaimed.lock().unwrap_or_else(|e| e.into_inner());
            let mine = u.0 == b && b < u.1;
            if mine {
                u.0 += 1;
            }
            mine
        };
        // The helper's block, if it is done (its maker holds the lock until then).
        if !mine
            && work.ready[b].load(Ordering::Acquire)
            && let Ok(rows) = work.blocks[b].try_lock()
        {
            decode_block(&mut state, start, &rows);
            continue;
        }
        produce(b, &mut scratch[..n]);
        decode_block(&mut state, start, &scratch[..n]);
    }
    drop(session);
    state.finish(path)
}

/// What the helper of [`viterbi_dense_pipelined`] shares with the decoding thread: the blocks it
/// makes (each behind a lock held while it is made), which are done, and the blocks nobody has
/// claimed yet, `front..back` (the decoder takes from the front, the helper from the back).
struct TailWork<'a> {
    blocks: Vec<std::sync::Mutex<&'a mut [f64]>>,
    ready: Vec<std::sync::atomic::AtomicBool>,
    unclaimed: std::sync::Mutex<(usize, usize)>,
    produce: &'a (dyn Fn(usize, &mut [f64]) + Sync),
}

impl TailWork<'_> {
    /// Makes blocks from the back until none is left unclaimed.
    fn help(&self) {
        loop {
            let b = {
                let mut u = self.unclaimed.lock().unwrap_or_else(|e| e.into_inner());
                if u.0 >= u.1 {
                    return;
                }
                u.1 -= 1;
                u.1
            };
            let mut rows = self.blocks[b].lock().unwrap_or_else(|e| e.into_inner());
            (self.produce)(b, &mut rows);
            drop(rows);
            self.ready[b].store(true, std::sync::atomic::Ordering::Release);
        }
    }
}

/// The offer of [`TailWork::help`] to the thread pool, as a task that the decoding thread can
/// call off. A scoped join would make the caller wait until a pool thread had taken the task,
/// and waking one costs up to milliseconds on a virtual machine, more than the whole decoding
/// (measured: from Python, whose calls leave the pool asleep, a join made decoding slower than on
/// one thread). The task holds only a pointer to the work: it registers under the lock while the
/// session is open, and dropping the session closes it and waits for a registered task to leave.
struct HelperSession {
    shared: std::sync::Arc<HelperState>,
}

/// Whether the session is open and how many tasks are inside it.
#[derive(Default)]
struct HelperState {
    inside: std::sync::Mutex<(bool, usize)>,
    left: std::sync::Condvar,
}

/// A pointer to the [`TailWork`] of a session, sent to the pool's task.
struct WorkPointer(*const ());

// SAFETY: the pointee (`TailWork`) is `Sync`, and the task dereferences the pointer only while the
// session is open and it is registered (see `HelperSession::offer`).
unsafe impl Send for WorkPointer {}

impl HelperSession {
    fn offer(work: &TailWork) -> Self {
        let shared = std::sync::Arc::new(HelperState::default());
        shared.inside.lock().unwrap_or_else(|e| e.into_inner()).0 = true;
        let task_state = shared.clone();
        let pointer = WorkPointer(work as *const TailWork as *const ());
        rayon::spawn(move || {
            let pointer = pointer;
            {
                let mut inside = task_state.inside.lock().unwrap_or_else(|e| e.into_inner());
                if !inside.0 {
                    return;
                }
                inside.1 += 1;
            }
            // SAFETY: the session was open when this task registered, and its owner neither
            // returns from `viterbi_dense_pipelined` nor unwinds past it (dropping the session
            // waits) until the task has left, so the work it points to is alive. A panic inside
            // is caught here: the blocks it did not finish are made by the decoding thread.
            let work = unsafe { &*(pointer.0 as *const TailWork) };
            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work.help()));
            let mut inside = task_state.inside.lock().unwrap_or_else(|e| e.into_inner());
            inside.1 -= 1;
            task_state.left.notify_all();
        });
        Self { shared }
    }
}

impl Drop for HelperSession {
    /// Closes the session (a task that has not started will not touch the work) and waits for a
    /// task inside to leave.
    fn drop(&mut self) {
        let mut inside = self.shared.inside.lock().unwrap_or_else(|e| e.into_inner());
        inside.0 = false;
        while inside.1 > 0 {
            inside = self.shared.left.wait(inside).unwrap_or_else(|e| e.into_inner());
        }
    }
}

/// [`ViterbiDense::frames`], compiled for AVX2 when present.
fn decode_block(state: &mut ViterbiDense, start: usize, logb: &[f64]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        fn avx2(state: &mut ViterbiDense, start: usize, logb: &[f64]) {
            state.frames::<true>(start, logb)
        }
        // SAFETY: AVX2 is present (checked just above).
        return unsafe { avx2(state, start, logb) };
    }
    state.frames::<false>(start, logb)
}

/// One frame of [`viterbi_dense_any`] for chains of `4·NB` padded states in AVX2 intrinsics:
/// every state's best predecessor at once, so that the `NB` lane groups' comparison chains run
/// side by side (the compiler's own vectorisation of such lane loops turned the comparisons of
/// some groups back into branches).
///
/// # Safety
/// AVX2 present; `lt.len() >= prev.len() * 4·NB`, `next.len() >= 4·NB`, `bp.len() >= prev.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn viterbi_frame_avx2<const NB: usize>(prev: &[f64], lt: &[f64], next: &mut [f64], bp: &mut [u8]) {
    use std::arch::x86_64::*;
    let (k, w) = (prev.len(), 4 * NB);
    debug_assert!(lt.len() >= k * w && next.len() >= w && bp.len() >= k);
    let mut best = [_mm256_set1_pd(f64::NEG_INFINITY); NB];
    let mut from = [_mm256_setzero_pd(); NB];
    for (i, &p) in prev.iter().enumerate() {
        let (pv, iv) = (_mm256_set1_pd(p), _mm256_set1_pd(i as f64));
        for b in 0..NB {
            // SAFETY: row i of lt has w = 4·NB values (the caller's bound).
            let v = _mm256_add_pd(pv, unsafe { _mm256_loadu_pd(lt.as_ptr().add(i * w + 4 * b)) });
            // Strictly greater (false for NaN): ties keep the lower i.
            let better = _mm256_cmp_pd::<_CMP_GT_OQ>(v, best[b]);
            best[b] = _mm256_blendv_pd(best[b], v, better);
            from[b] = _mm256_blendv_pd(from[b], iv, better);
        }
    }
    for b in 0..NB {
        let mut f = [0.0f64; 4];
        // SAFETY: next holds w values (the caller's bound); f holds four.
        unsafe {
            _mm256_storeu_pd(next.as_mut_ptr().add(4 * b), best[b]);
            _mm256_storeu_pd(f.as_mut_ptr(), from[b]);
        }
        for (l, &i) in f.iter().enumerate().take(k.saturating_sub(4 * b)) {
            bp[4 * b + l] = i as u8;
        }
    }
}

/// For the four states from `first` on (rows of `lt` are `w` wide): the best δ_{t−1}(i) + ln a_ij
/// over i in increasing order (a strictly larger value replaces the best: ties go to the lower
/// i) and the winning i, held as a double so that the choice stays a vector blend.
#[inline(always)]
fn viterbi_lanes(prev: &[f64], lt: &[f64], w: usize, first: usize) -> ([f64; 4], [f64; 4]) {
    let mut best = [f64::NEG_INFINITY; 4];
    let mut from = [0.0f64; 4];
    for (i, &p) in prev.iter().enumerate() {
        let row = &lt[i * w + first..i * w + first + 4];
        for l in 0..4 {
            let v = p + row[l];
            let better = v > best[l];
            best[l] = if better { v } else { best[l] };
            from[l] = if better { i as f64 } else { from[l] };
        }
    }
    (best, from)
}

/// Index of the first maximum (0 for an all −∞ or empty slice).
pub(crate) fn argmax(v: &[f64]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    //! The scaled pass against the exact ones on lattices built to stress it: peaked emissions
    //! (thousands of nats between states), and data that returns to states dropped long before.

    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn log_of_product_is_the_sum_of_logarithms_over_the_double_range() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for n in [1, 7, 8, 9, 36, 43, 100] {
            for _ in 0..200 {
                let xs: Vec<f64> = (0..n).map(|_| rng.random_range(-1000.0..1000.0f64).exp2()).collect();
                let want: f64 = xs.iter().map(|x| x.ln()).sum();
                let got = LogProduct::ln_of_product(&xs).unwrap();
                let scale: f64 = xs.iter().map(|x| x.ln().abs()).sum::<f64>().max(1.0);
                assert!((got - want).abs() <= 1e-14 * scale, "n {n}: {got} vs {want}");
            }
        }
        assert_eq!(LogProduct::ln_of_product(&[]), Some(0.0));
        assert_eq!(LogProduct::ln_of_product(&[1.0, 2.0, 0.5]), Some(0.0));
        for bad in [0.0, 1e-310, f64::INFINITY, f64::NAN] {
            assert_eq!(LogProduct::ln_of_product(&[1.0, bad, 3.0]), None);
        }
    }

    fn exact(chain: &Chain, logb: &[f64]) -> (f64, Vec<f64>, Vec<f64>) {
        let k = chain.k;
        let mut lattice = Lattice::default();
        let mut gamma = vec![0.0; logb.len()];
        let mut xi = vec![0.0; k * k];
        let ll = if chain.dense {
            forward_backward_exact(chain, logb, &mut lattice, &mut gamma, Some(&mut xi))
        } else {
            forward_backward_log_sparse(chain, logb, &mut lattice, &mut gamma, Some(&mut xi), false)
        };
        (ll, gamma, xi)
    }

    fn scaled(chain: &Chain, logb: &[f64]) -> Option<(f64, Vec<f64>, Vec<f64>)> {
        scaled_in(chain, logb, &mut Lattice::default())
    }

    /// [`scaled`] on a given lattice (which may hold an earlier pass).
    fn scaled_in(chain: &Chain, logb: &[f64], lattice: &mut Lattice) -> Option<(f64, Vec<f64>, Vec<f64>)> {
        scaled_split(chain, logb, lattice, false)
    }

    /// [`scaled_in`], on two threads when `split` (and the sequence long enough).
    fn scaled_split(
        chain: &Chain,
        logb: &[f64],
        lattice: &mut Lattice,
        split: bool,
    ) -> Option<(f64, Vec<f64>, Vec<f64>)> {
        let k = chain.k;
        let mut gamma = vec![0.0; logb.len()];
        let mut xi = vec![0.0; k * k];
        let (st, t_len) = (scaled_stride(chain), logb.len() / k);
        let (mut emit, mut shift) = (vec![0.0; t_len * st], vec![0.0; t_len]);
        emission_factors(logb, k, st, &mut emit, &mut shift);
        forward_backward_scaled(
            chain,
            logb,
            &mut emit,
            &mut shift,
            &mut lattice.scaled,
            &mut gamma,
            Some(&mut xi),
            split,
        )
        .map(|ll| (ll, gamma, xi))
    }

    fn chain(k: usize, left_to_right: bool, rng: &mut ChaCha8Rng) -> Chain {
        let mut trans = vec![0.0; k * k];
        for i in 0..k {
            if left_to_right {
                let stay: f64 = if i + 1 < k { rng.random_range(0.5..0.95) } else { 1.0 };
                trans[i * k + i] = stay;
                if i + 1 < k {
                    trans[i * k + i + 1] = 1.0 - stay;
                }
            } else {
                let row: Vec<f64> =
                    (0..k).map(|j| if i == j { 20.0 } else { rng.random_range(0.0..1.0f64).powi(8) }).collect();
                let s: f64 = row.iter().sum();
                for j in 0..k {
                    trans[i * k + j] = row[j] / s;
                }
            }
        }
        let mut start = vec![0.0; k];
        if left_to_right {
            start[0] = 1.0;
        } else {
            start.iter_mut().for_each(|p| *p = 1.0 / k as f64);
        }
        Chain::new(&start, &trans)
    }

    /// Log emissions of a walk through the states (each frame favours the current state by
    /// `spread` nats per unit of distance), with jumps back to earlier states.
    fn walk(k: usize, t_len: usize, spread: f64, rng: &mut ChaCha8Rng) -> Vec<f64> {
        let mut state = 0usize;
        let mut logb = vec![0.0; t_len * k];
        for t in 0..t_len {
            if rng.random_bool(0.08) {
                state = if rng.random_bool(0.2) { rng.random_range(0..k) } else { (state + 1).min(k - 1) };
            }
            for j in 0..k {
                let d = (j as f64 - state as f64).abs();
                logb[t * k + j] = 40.0 - spread * d * d + rng.random_range(-5.0..5.0);
            }
        }
        logb
    }

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol * (1.0 + y.abs()))
    }

    #[test]
    fn vectorised_exponential_is_within_two_ulp() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut xs: Vec<f64> = (0..20_000).map(|_| rng.random_range(-700.0..709.0)).collect();
        xs.extend((0..20_000).map(|_| rng.random_range(-2.0..2.0)));
        xs.extend([0.0, -0.0, 1.0, -1.0, 709.0, -699.999, 1e-300, -1e-300]);
        for path in [exp_in_place as fn(&mut [f64]), exp_in_place_portable] {
            let mut ys = xs.clone();
            path(&mut ys);
            for (&x, &y) in xs.iter().zip(&ys) {
                let want = x.exp();
                let ulp = (want.to_bits() as i64 - y.to_bits() as i64).abs();
                assert!(ulp <= 2, "exp({x}) = {y}, libm {want}: {ulp} ulp");
            }
            let mut cut = vec![-700.5, -1e4, f64::NEG_INFINITY];
            path(&mut cut);
            assert_eq!(cut, vec![0.0; 3]);
        }
        // The path the scaled pass uses (with fused multiply-adds where the CPU has them):
        // factors relative to each row's largest value, one value per row here.
        let mut e = vec![0.0; xs.len()];
        let mut shift = vec![0.0; xs.len()];
        let rows: Vec<f64> = xs.iter().flat_map(|&x| [0.0, x]).collect();
        let mut e2 = vec![0.0; 2 * xs.len()];
        emission_factors(&rows, 2, 2, &mut e2, &mut shift);
        for (i, &x) in xs.iter().enumerate() {
            e[i] = if x > 0.0 { e2[2 * i] } else { e2[2 * i + 1] };
            let want = (-x.abs()).exp();
            let ulp = (want.to_bits() as i64 - e[i].to_bits() as i64).abs();
            assert!(ulp <= 2 || want < 1e-300, "factor for {x}: {} vs {want} ({ulp} ulp)", e[i]);
        }
    }

    #[test]
    fn vectorised_logarithm_is_within_one_ulp() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut xs: Vec<f64> = (0..20_000).map(|_| rng.random_range(-1074.0..1024.0f64).exp2()).collect();
        xs.extend((0..20_000).map(|_| rng.random_range(0.5..2.0)));
        xs.extend([1.0, std::f64::consts::SQRT_2, f64::MIN_POSITIVE, 5e-324, f64::MAX, 1.0 - 1e-16, 1.0 + 2e-16]);
        for &x in &xs {
            let (got, want) = (ln_kernel(x), x.ln());
            let ulp = (want.to_bits() as i64 - got.to_bits() as i64).abs();
            assert!(ulp <= 1 || (got - want).abs() <= 1e-300, "ln({x:e}) = {got}, libm {want}: {ulp} ulp");
        }
        assert_eq!(ln_kernel(0.0), f64::NEG_INFINITY);
        assert_eq!(ln_kernel(f64::INFINITY), f64::INFINITY);
        assert!(ln_kernel(-1.0).is_nan() && ln_kernel(f64::NAN).is_nan());
    }

    #[test]
    fn exact_pass_equals_the_per_state_log_recursion() {
        // Dense chains (transitions down to 1e-300 in some), peaked emissions and impossible
        // frames: the exact pass against the plain log-space recursion over the same chain.
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let mut checked = 0;
        for case in 0..160 {
            let k = [2, 3, 5, 8, 10, 13, 20, 40][case % 8];
            let mut c = chain(k, false, &mut rng);
            if case % 4 == 1 {
                let mut trans: Vec<f64> = (0..k * k).map(|_| 10f64.powf(-rng.random_range(0.0..300.0))).collect();
                for row in trans.chunks_exact_mut(k) {
                    let s: f64 = row.iter().sum();
                    row.iter_mut().for_each(|v| *v /= s);
                }
                c = Chain::new(&vec![1.0 / k as f64; k], &trans);
            }
            assert!(c.dense);
            let t_len = [1, 2, 40, 300][case % 4];
            let mut logb = walk(k, t_len, [1.0, 30.0, 300.0, 3000.0][(case / 8) % 4], &mut rng);
            if case % 7 == 3 {
                for t in 0..t_len {
                    logb[t * k + (t * 3) % k] = f64::NEG_INFINITY;
                }
            }
            let (ll, g, xi) = exact(&c, &logb);
            let mut gamma_ref = vec![0.0; logb.len()];
            let mut xi_ref = vec![0.0; k * k];
            let ll_ref = forward_backward_log_sparse(
                &c,
                &logb,
                &mut Lattice::default(),
                &mut gamma_ref,
                Some(&mut xi_ref),
                false,
            );
            if ll_ref == f64::NEG_INFINITY {
                assert_eq!(ll, ll_ref, "case {case}");
                continue;
            }
            assert!((ll - ll_ref).abs() <= 1e-12 * (1.0 + ll_ref.abs()), "case {case}: {ll} vs {ll_ref}");
            assert!(close(&g, &gamma_ref, 1e-10), "case {case}: posteriors");
            let tol = 1e-10 + 2e-14 * ll_ref.abs();
            assert!(close(&xi, &xi_ref, tol), "case {case}: transition counts");
            checked += 1;
        }
        assert!(checked > 100, "{checked} cases compared");
    }

    #[test]
    fn banded_log_pass_equals_the_per_state_recursion() {
        // Left-to-right chains with and without skips (and one with a backward link: three
        // diagonals either side of the main one), peaked and impossible emissions, data that
        // returns to states it left.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut checked = 0;
        let mut shared = Lattice::default();
        for case in 0..240 {
            let k = [1, 2, 3, 5, 8, 10, 13, 20][case % 8];
            let shape = (case / 8) % 3;
            let mut trans = vec![0.0; k * k];
            for i in 0..k {
                let allowed: Vec<usize> = match shape {
                    0 => (i..(i + 2).min(k)).collect(),
                    1 => (i..(i + 3).min(k)).collect(),
                    _ => (i.saturating_sub(1)..(i + 2).min(k)).collect(),
                };
                let row: Vec<f64> =
                    allowed.iter().map(|&j| if j == i { 5.0 } else { rng.random_range(0.1..1.0) }).collect();
                let sum: f64 = row.iter().sum();
                for (&j, &v) in allowed.iter().zip(&row) {
                    trans[i * k + j] = v / sum;
                }
            }
            let mut start = vec![0.0; k];
            start[0] = 1.0;
            let c = Chain::new(&start, &trans);
            assert!(c.dense || c.diagonals().is_some() || k <= 2, "k {k} shape {shape}");
            let t_len = [1, 2, 7, 60, 300][case % 5];
            let spread = [1.0, 30.0, 300.0, 3000.0][(case / 24) % 4];
            let mut logb = walk(k, t_len, spread, &mut rng);
            if case % 7 == 3 {
                // Frames some states cannot emit.
                for t in 0..t_len {
                    logb[t * k + (t * 3) % k] = f64::NEG_INFINITY;
                }
            }
            let run = |banded: bool, lattice: &mut Lattice| {
                let mut gamma = vec![0.0; logb.len()];
                let mut xi = vec![0.0; k * k];
                let ll = forward_backward_log_sparse(&c, &logb, lattice, &mut gamma, Some(&mut xi), banded);
                (ll, gamma, xi)
            };
            let (ll_ref, g_ref, xi_ref) = run(false, &mut Lattice::default());
            let (ll, g, xi) = run(true, &mut Lattice::default());
            // A lattice that served every earlier case (other sizes, margins and lengths) gives
            // the same bits as a fresh one.
            let reused = run(true, &mut shared);
            assert!(
                reused.0.to_bits() == ll.to_bits() && reused.1 == g && reused.2 == xi,
                "case {case}: reused lattice"
            );
            if ll_ref == f64::NEG_INFINITY {
                assert_eq!(ll, ll_ref, "case {case}");
                continue;
            }
            assert!((ll - ll_ref).abs() <= 1e-12 * (1.0 + ll_ref.abs()), "case {case}: {ll} vs {ll_ref}");
            assert!(close(&g, &g_ref, 1e-10), "case {case}: posteriors");
            // Counts are not renormalised: they carry the rounding of log values as large as the
            // log-likelihood (2e5 here, 3e-11 per ulp), summed differently by the two recursions.
            let tol = 1e-10 + 2e-14 * ll_ref.abs();
            assert!(close(&xi, &xi_ref, tol), "case {case}: transition counts");
            assert!(g.iter().chain(&xi).all(|v| v.is_finite()));
            checked += 1;
        }
        assert!(checked > 150, "{checked} cases compared");
    }

    #[test]
    fn vectorised_viterbi_follows_the_same_path() {
        // Dense chains of 2-20 states (past 16 the frames take the lane kernel instead of the
        // AVX2 one); emissions rounded to whole nats in some cases so that
        // ties are common (the lower state must win, as in the reference), impossible frames in
        // others.
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("a pool of one thread");
        for case in 0..120 {
            let k = [2, 3, 4, 5, 8, 10, 13, 20][case % 8];
            let c = chain(k, false, &mut rng);
            assert!(c.dense);
            let t_len = [1, 2, 50, 400][case % 4];
            let mut logb = walk(k, t_len, [0.5, 30.0, 3000.0][case % 3], &mut rng);
            if case % 5 == 1 {
                logb.iter_mut().for_each(|v| *v = v.round());
            }
            if case % 7 == 2 {
                for t in 0..t_len {
                    logb[t * k + (t * 5) % k] = f64::NEG_INFINITY;
                }
            }
            let (mut p_ref, mut p) = (Vec::new(), Vec::new());
            let s_ref = viterbi_scalar(&c, &logb, &mut p_ref);
            let s = viterbi_dense(&c, &logb, &mut p, &mut Lattice::default());
            assert_eq!(p, p_ref, "case {case}");
            assert!(s == s_ref || (s - s_ref).abs() <= 1e-12 * s_ref.abs(), "case {case}: {s} vs {s_ref}");
            // Fed in blocks that do not divide the sequence, reusing a lattice: the same.
            let mut lattice = Lattice::default();
            for block in [1, 7, 64] {
                let mut pb = Vec::new();
                let sb = viterbi_dense_blocks(&c, t_len, block, &mut lattice, &mut pb, |start, out| {
                    out.copy_from_slice(&logb[start * k..start * k + out.len()]);
                });
                assert_eq!((sb.to_bits(), &pb), (s.to_bits(), &p), "case {case}, blocks of {block}");
                // With the emissions made on the pool (from outside it, from a worker, and on a
                // pool of one thread): the same, bit for bit.
                let produce = |b: usize, out: &mut [f64]| {
                    out.copy_from_slice(&logb[b * block * k..b * block * k + out.len()]);
                };
                let mut tail = Vec::new();
                let mut run = || {
                    let mut pp = Vec::new();
                    let sp = viterbi_dense_pipelined(&c, t_len, block, &mut lattice, &mut pp, &mut tail, &produce);
                    (sp.to_bits(), pp)
                };
                assert_eq!(run(), (s.to_bits(), p.clone()), "case {case}, pipelined blocks of {block}");
                assert_eq!(rayon::scope(|_| run()), (s.to_bits(), p.clone()), "case {case}, from a worker");
                assert_eq!(one_thread.install(&mut run), (s.to_bits(), p.clone()), "case {case}, one thread");
            }
        }
        // An empty sequence, on a lattice that held a longer one: an empty path scoring 0.
        let c = chain(4, false, &mut rng);
        let mut lattice = Lattice::default();
        let mut path = Vec::new();
        viterbi_dense_blocks(&c, 50, 7, &mut lattice, &mut path, |_, out| out.fill(-1.0));
        assert_eq!(path.len(), 50);
        let score = viterbi_dense_blocks(&c, 0, 7, &mut lattice, &mut path, |_, _| unreachable!("no frames"));
        assert_eq!((score, path.len()), (0.0, 0));
        path.push(3);
        let no_frames = |_: usize, _: &mut [f64]| unreachable!("no frames");
        let score = viterbi_dense_pipelined(&c, 0, 7, &mut lattice, &mut path, &mut Vec::new(), &no_frames);
        assert_eq!((score, path.len()), (0.0, 0));
        // More states than a byte-sized back-pointer holds: `viterbi` takes them state by state.
        let c = chain(300, false, &mut rng);
        let logb: Vec<f64> = (0..40 * 300)
            .map(|i| {
                let (t, j) = ((i / 300) as f64, (i % 300) as f64);
                -(j - (250.0 + (t * 7.0) % 50.0)).powi(2) + rng.random_range(-1.0..1.0)
            })
            .collect();
        let (mut p_ref, mut p) = (Vec::new(), Vec::new());
        let s_ref = viterbi_scalar(&c, &logb, &mut p_ref);
        let s = viterbi(&c, &logb, &mut p, &mut Lattice::default());
        assert!(p_ref.iter().any(|&state| state >= 256), "the test needs states past 255");
        assert_eq!((s.to_bits(), p), (s_ref.to_bits(), p_ref));
    }

    #[test]
    fn scaled_pass_is_exact_whenever_it_answers() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (mut answered, mut declined) = (0, 0);
        for case in 0..400 {
            let k = [3, 5, 8, 10, 20, 40][case % 6];
            let left_to_right = case % 2 == 0;
            let mut c = chain(k, left_to_right, &mut rng);
            if case % 10 == 3 {
                // Ergodic with transitions down to 1e-300: products with forward and backward
                // values underflow unless the mixing is scaled (see MIX_SCALE).
                let mut trans: Vec<f64> = (0..k * k).map(|_| 10f64.powf(-rng.random_range(0.0..300.0))).collect();
                for row in trans.chunks_exact_mut(k) {
                    let s: f64 = row.iter().sum();
                    row.iter_mut().for_each(|v| *v /= s);
                }
                c = Chain::new(&vec![1.0 / k as f64; k], &trans);
            }
            let spread = [1.0, 30.0, 300.0, 3000.0][(case / 6) % 4];
            let t_len = rng.random_range(2..300);
            let logb = walk(k, t_len, spread, &mut rng);
            let (ll, gamma, xi) = exact(&c, &logb);
            if !ll.is_finite() {
                continue;
            }
            match scaled(&c, &logb) {
                Some((ll_s, gamma_s, xi_s)) => {
                    answered += 1;
                    assert!((ll_s - ll).abs() <= 1e-12 * ll.abs().max(1.0), "case {case}: ll {ll_s} vs {ll}");
                    assert!(close(&gamma_s, &gamma, 1e-11), "case {case}: posteriors differ");
                    assert!(close(&xi_s, &xi, 1e-10), "case {case}: transition counts differ");
                }
                None => declined += 1,
            }
        }
        // The test must exercise both outcomes.
        assert!(answered > 100 && declined > 0, "answered {answered}, declined {declined}");
    }

    #[test]
    fn posteriors_made_while_the_recursions_run_equal_those_made_after() {
        // On two threads, the thread whose recursion finishes first starts on the posteriors of
        // the blocks whose rows are final (`SharedCombine`). The results must be those of one
        // thread, bit for bit: for the fixed-width kernels and the general one, for a sequence
        // whose first frame the forward pass redoes (a patch: the blocks made during the
        // recursions are then made again), and with the pool's other thread busy (the backward
        // pass then runs after the forward one on the same thread).
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        for (case, &(k, redo)) in [(10, false), (12, false), (10, true), (40, false), (9, true)].iter().enumerate() {
            let c = chain(k, false, &mut rng);
            let c = if redo {
                let mut start = vec![0.0; k];
                start[0] = 1.0;
                Chain::new(&start, &c.trans)
            } else {
                c
            };
            let mut logb = walk(k, 5_000 + 37 * case, 3.0, &mut rng);
            if redo {
                logb[k - 1] = logb[0] + 680.0;
            }
            let one = scaled_split(&c, &logb, &mut Lattice::default(), false);
            assert!(one.is_some(), "case {case}: the scaled pass gave up");
            let mut lattice = Lattice::default();
            for _ in 0..3 {
                let shared = two.install(|| scaled_split(&c, &logb, &mut lattice, true));
                assert_eq!(shared, one, "case {case}, two threads");
            }
            if redo && k < 12 {
                assert!(!lattice.scaled.fwd.patches.is_empty(), "case {case}: the first frame is redone");
            }
            let (release, blocked) = std::sync::mpsc::channel::<()>();
            two.spawn(move || {
                let _ = blocked.recv();
            });
            let busy = two.install(|| scaled_split(&c, &logb, &mut Lattice::default(), true));
            release.send(()).unwrap();
            assert_eq!(busy, one, "case {case}, the other thread busy");
        }
    }

    #[test]
    fn avx2_recursions_equal_the_portable_ones() {
        // The AVX2 frame steps (`fixed_avx2`) do the portable steps' operations in the same order:
        // the results must agree bit for bit, for every padded width (K from 3 to 32), on one
        // thread and two, for ergodic chains and sparse ones (zeros in the matrix), for data whose
        // forward values are flushed now and then (the carried row is then dropped for a frame),
        // and for a sequence whose first frame the forward pass redoes. (A backward value flushed
        // makes the pass give up, see `ScaledBackward`, so only the forward flushes show.)
        #[cfg(target_arch = "x86_64")]
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let mut compared = 0;
        for (case, &k) in [3, 4, 5, 8, 9, 10, 12, 13, 16, 20, 24, 31, 32, 10, 12, 7].iter().enumerate() {
            let mut c = chain(k, false, &mut rng);
            if case >= 13 {
                // Sparse: each state moves only to itself and the next two (cyclically).
                let trans: Vec<f64> = (0..k * k)
                    .map(|x| {
                        let (i, j) = (x / k, x % k);
                        if (j + k - i) % k < 3 { [0.9, 0.07, 0.03][(j + k - i) % k] } else { 0.0 }
                    })
                    .collect();
                c = Chain::new(&c.start_prob, &trans);
            }
            let redo = case == 15;
            if redo {
                let mut start = vec![0.0; k];
                start[0] = 1.0;
                c = Chain::new(&start, &c.trans);
            }
            // Emissions falling 3 or 60 nats per squared distance from the walk's state: some
            // forward values fall below `LOST` and are flushed (the test fails if the AVX2 step
            // ignores its flushes).
            let spread = if case % 2 == 0 { 3.0 } else { 60.0 };
            let mut logb = walk(k, 2_500 + 101 * case, spread, &mut rng);
            if redo {
                logb[k - 1] = logb[0] + 680.0;
            }
            for split in [false, true] {
                // (On the pool's thread, which starts the recursions.)
                let run = |portable: bool| {
                    two.install(|| {
                        PORTABLE_KERNELS.with(|p| p.set(portable));
                        let r = scaled_split(&c, &logb, &mut Lattice::default(), split);
                        PORTABLE_KERNELS.with(|p| p.set(false));
                        r
                    })
                };
                let (avx, port) = (run(false), run(true));
                assert_eq!(avx, port, "case {case} (K = {k}), split {split}");
                compared += usize::from(avx.is_some());
            }
        }
        assert!(compared >= 24, "only {compared} passes finished");
    }

    #[test]
    fn rows_redone_by_the_general_step_keep_their_padding_zero() {
        // The fixed-width posteriors read whole padded rows. A lattice that held a chain of 12
        // states has no padding in its rows of 12; one of 10 or 9 states then has the same
        // stride, and a frame its forward pass redoes on the slow path goes through the general
        // step, which must zero the padding itself. Here the first frame is redone: the chain
        // starts in state 0, and the data favours the last state, not reachable yet, by 680 nats.
        // The results must be those of a fresh lattice, bit for bit.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut reused = Lattice::default();
        let mut redone = 0;
        for case in 0..60 {
            let k = [12, 10, 9][case % 3];
            let mut trans: Vec<f64> = (0..k * k)
                .map(|i| if i % (k + 1) == 0 { 1.0 } else { 10f64.powf(-rng.random_range(0.0..10.0)) })
                .collect();
            for row in trans.chunks_exact_mut(k) {
                let s: f64 = row.iter().sum();
                row.iter_mut().for_each(|v| *v /= s);
            }
            let mut start = vec![0.0; k];
            start[0] = 1.0;
            let c = Chain::new(&start, &trans);
            let mut logb = walk(k, rng.random_range(100..300), 3.0, &mut rng);
            logb[k - 1] = logb[0] + 680.0;
            // (Whatever an earlier pass left: every value of the rows is nonzero.)
            reused.scaled.fwd.alpha.iter_mut().for_each(|v| *v = 1.0);
            reused.scaled.beta.iter_mut().for_each(|v| *v = 1.0);
            let again = scaled_in(&c, &logb, &mut reused);
            assert_eq!(again, scaled(&c, &logb), "case {case}");
            assert!(again.is_some(), "case {case}: the scaled pass gave up");
            redone += usize::from(k < 12 && !reused.scaled.fwd.patches.is_empty());
            let rows = logb.len() / k;
            for (t, (a, b)) in reused.scaled.fwd.alpha[..rows * 12]
                .chunks_exact(12)
                .zip(reused.scaled.beta.chunks_exact(12))
                .enumerate()
            {
                assert!(a[k..].iter().chain(&b[k..]).all(|&v| v == 0.0), "case {case}, frame {t}: padding not zero");
            }
        }
        assert_eq!(redone, 40, "the first frame of every chain of 10 or 9 states is redone");
    }

    #[test]
    fn a_dropped_state_the_data_returns_to_is_not_lost() {
        // 4 states, starting in state 0: the data first favours state 3 by 10 nats per frame for
        // `away` frames (the forward mass leaves state 0, which falls below 1e-290 after ~67
        // frames and is dropped), then favours state 0 by 10 nats per frame for `back` frames.
        // Left-to-right (`eps` = 0), only the dropped mass can explain the return: for long
        // returns the exact posteriors put it back on state 0 for the whole sequence, and the
        // scaled pass must decline once state 0 is dropped. With every transition at least `eps`,
        // state 0 is refilled each frame and the scaled pass must answer, and agree with the
        // exact pass, returns included.
        let k = 4;
        for eps in [0.0, 1e-250, 1e-150, 1e-3] {
            let mut trans = vec![eps; k * k];
            for i in 0..k {
                trans[i * k + i] = if i + 1 < k { 0.9 } else { 1.0 };
                if i + 1 < k {
                    trans[i * k + i + 1] = 0.1;
                }
                let sum: f64 = trans[i * k..(i + 1) * k].iter().sum();
                trans[i * k..(i + 1) * k].iter_mut().for_each(|a| *a /= sum);
            }
            let c = Chain::new(&[1.0, 0.0, 0.0, 0.0], &trans);
            let (mut answered, mut declined) = (0, 0);
            for (away, back) in (60..76).step_by(3).flat_map(|a| (0..=100).step_by(4).map(move |b| (a, b))) {
                let mut logb = Vec::new();
                for t in 0..away + back {
                    let (zero, three) = if t < away { (-10.0, 0.0) } else { (10.0, 0.0) };
                    logb.extend_from_slice(&[zero, -20.0, -20.0, three]);
                }
                let (ll, gamma, xi) = exact(&c, &logb);
                match scaled(&c, &logb) {
                    Some((ll_s, gamma_s, xi_s)) => {
                        answered += 1;
                        let case = format!("eps {eps:e}, away {away}, back {back}");
                        assert!((ll_s - ll).abs() <= 1e-12 * ll.abs(), "{case}: ll {ll_s} vs {ll}");
                        assert!(close(&gamma_s, &gamma, 1e-11), "{case}: posteriors differ");
                        assert!(close(&xi_s, &xi, 1e-10), "{case}: transition counts differ");
                    }
                    None => declined += 1,
                }
            }
            if eps == 0.0 {
                assert!(declined > 0, "left-to-right: a dropped state cannot be vouched for");
            } else {
                assert_eq!(declined, 0, "eps {eps:e}: refilled states need no exact pass");
                assert!(answered > 0);
            }
        }
    }

    mod window {
        include!("testdata/left_to_right_return.rs");
    }

    #[test]
    fn left_to_right_return_to_a_skipped_state() {
        // A real failure (see the data file): the absorbing last state fits the first 62 frames
        // best, state 5 the rest. A scaled pass drops the early route through states 1-6 (e^-700
        // behind) in the forward direction and state 7 near the end in the backward direction:
        // each removes the other's evidence. Forward-backward must match the exact pass.
        let k = 8;
        let mut trans = vec![0.0; k * k];
        for (i, &stay) in window::STAY.iter().enumerate() {
            trans[i * k + i] = stay;
            if i + 1 < k {
                trans[i * k + i + 1] = 1.0 - stay;
            }
        }
        let mut start = vec![0.0; k];
        start[0] = 1.0;
        let c = Chain::new(&start, &trans);
        let logb: Vec<f64> = window::LOGB.iter().flatten().copied().collect();
        let (ll, gamma, _) = exact(&c, &logb);
        let mut lattice = Lattice::default();
        let mut g = vec![0.0; logb.len()];
        let mut xi = vec![0.0; k * k];
        let ll_fb = forward_backward(&c, &logb, &mut lattice, &mut g, Some(&mut xi), false);
        assert!((ll_fb - ll).abs() <= 1e-9 * ll.abs(), "forward-backward {ll_fb} vs exact {ll}");
        assert!(close(&g, &gamma, 1e-9));
    }
}
