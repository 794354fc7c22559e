//! Inference kernels shared by every emission model. They work on a T x K matrix of log emission
//! probabilities, so Gaussian and categorical models use the same code.
//!
//! Forward-backward runs in probability space with per-frame scaling (Rabiner's scaled recursions),
//! not in log space: it needs no exponential per transition, which makes it several times faster.
//! Two details make it as robust as the log form:
//! * each frame's emissions are shifted by the largest log emission among the states the forward
//!   pass can reach at that frame, so no factor overflows and the best reachable state never
//!   underflows, even when an unreachable state explains the frame far better;
//! * states the forward pass cannot reach (probability exactly zero) are excluded from the backward
//!   pass, so no `0 · ∞` ever forms. A frame no reachable state can emit makes the sequence
//!   impossible, which is reported as a log-likelihood of −∞, never NaN.
//!
//! Transitions are stored sparsely (predecessor and successor lists), so left-to-right models cost
//! O(T·K) instead of O(T·K²).
//!
//! Beam pruning at [`TINY`] = 1e-150: in forward-backward a transition, a predicted state
//! probability, an emission factor (relative to the best reachable state) or a filtered probability
//! below 1e-150 counts as zero. Every product the recursions form then stays a normal double
//! (subnormal arithmetic is ~100x slower on x86 and EM readily produces transitions of 1e-300), and
//! no posterior moves by more than ~1e-140 absolute. Viterbi works in log space and prunes nothing.

/// Probabilities below this are treated as zero by the scaled recursions (see the module docs).
pub(crate) const TINY: f64 = 1e-150;
/// ln(TINY): emission factors below exp(LN_TINY) of the best reachable state count as zero.
const LN_TINY: f64 = -345.387_763_949_107;

/// Transition matrix with its nonzero pattern, prepared for the recursions.
#[derive(Debug, Clone)]
pub(crate) struct Chain {
    pub k: usize,
    pub start: Vec<f64>,
    pub log_start: Vec<f64>,
    pub log_trans: Vec<f64>,
    /// For each state j: (i, a_ij) for every a_ij >= TINY.
    pub preds: Vec<Vec<(usize, f64)>>,
    /// For each state i: (j, a_ij) for every a_ij >= TINY.
    pub succs: Vec<Vec<(usize, f64)>>,
}

impl Chain {
    pub fn new(start: &[f64], trans: &[f64]) -> Self {
        let k = start.len();
        let mut preds = vec![Vec::new(); k];
        let mut succs = vec![Vec::new(); k];
        for i in 0..k {
            for j in 0..k {
                let a = trans[i * k + j];
                if a >= TINY {
                    preds[j].push((i, a));
                    succs[i].push((j, a));
                }
            }
        }
        Self {
            k,
            start: start.to_vec(),
            log_start: start.iter().map(|p| p.ln()).collect(),
            log_trans: trans.iter().map(|p| p.ln()).collect(),
            preds,
            succs,
        }
    }
}

/// Scratch buffers for forward-backward over one sequence.
#[derive(Debug, Default)]
pub(crate) struct Lattice {
    /// Normalised forward probabilities, T x K.
    pub alpha: Vec<f64>,
    /// Scaled backward probabilities, T x K.
    pub beta: Vec<f64>,
    /// Scaled emission factors exp(log b - log normaliser), zero for unreachable states, T x K.
    pub emit: Vec<f64>,
}

impl Lattice {
    fn resize(&mut self, n: usize) {
        self.alpha.resize(n, 0.0);
        self.beta.resize(n, 0.0);
        self.emit.resize(n, 0.0);
    }
}

/// One step of the scaled forward recursion: from the predicted state probabilities `pred` and the
/// frame's log emissions, writes the normalised forward probabilities to `alpha` and the emission
/// factors to `emit`; returns the frame's log normaliser (−∞ if no reachable state can emit it).
#[inline]
pub(crate) fn forward_step(pred: &[f64], logb: &[f64], alpha: &mut [f64], emit: &mut [f64]) -> f64 {
    let mut shift = f64::NEG_INFINITY;
    for (p, &l) in pred.iter().zip(logb) {
        if *p >= TINY && l > shift {
            shift = l;
        }
    }
    if shift == f64::NEG_INFINITY {
        alpha.fill(0.0);
        emit.fill(0.0);
        return f64::NEG_INFINITY;
    }
    let mut sum = 0.0;
    for j in 0..pred.len() {
        let x = logb[j] - shift;
        let (e, a) = if pred[j] >= TINY && x > LN_TINY {
            let e = x.exp();
            (e, e * pred[j])
        } else {
            (0.0, 0.0)
        };
        emit[j] = e;
        alpha[j] = a;
        sum += a;
    }
    let inv = 1.0 / sum;
    for j in 0..pred.len() {
        alpha[j] *= inv;
        if alpha[j] < TINY {
            alpha[j] = 0.0;
            emit[j] = 0.0;
        } else {
            emit[j] *= inv;
        }
    }
    shift + sum.ln()
}

/// Predicted state probabilities `pred_j = Σ_i alpha_i a_ij`.
#[inline]
pub(crate) fn predict(chain: &Chain, alpha: &[f64], pred: &mut [f64]) {
    for (j, p) in pred.iter_mut().enumerate() {
        let mut s = 0.0;
        for &(i, a) in &chain.preds[j] {
            // alpha is 0 or >= TINY and a >= TINY: the product is a normal number or skipped.
            if alpha[i] != 0.0 {
                s += alpha[i] * a;
            }
        }
        *p = s;
    }
}

/// Forward pass only: log-likelihood of a sequence (T x K log emissions).
pub(crate) fn forward_log_likelihood(chain: &Chain, logb: &[f64], lattice: &mut Lattice) -> f64 {
    let k = chain.k;
    let t_len = logb.len() / k;
    lattice.resize(2 * k);
    let (cur, rest) = lattice.alpha.split_at_mut(k);
    let pred = &mut rest[..k];
    let emit = &mut lattice.emit[..k];
    let mut ll = forward_step(&chain.start, &logb[..k], cur, emit);
    for t in 1..t_len {
        if ll == f64::NEG_INFINITY {
            return ll;
        }
        predict(chain, cur, pred);
        ll += forward_step(pred, &logb[t * k..(t + 1) * k], cur, emit);
    }
    ll
}

/// Full forward-backward: returns the log-likelihood, writes posteriors to `gamma` (T x K) and, if
/// given, adds expected transition counts Σ_t ξ_t(i, j) to `xi_sum` (K x K).
pub(crate) fn forward_backward(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
) -> f64 {
    let k = chain.k;
    let t_len = logb.len() / k;
    lattice.resize(t_len * k);
    let mut pred = vec![0.0; k];
    let (alpha, emit, beta) = (&mut lattice.alpha, &mut lattice.emit, &mut lattice.beta);
    let mut ll = forward_step(&chain.start, &logb[..k], &mut alpha[..k], &mut emit[..k]);
    for t in 1..t_len {
        if ll == f64::NEG_INFINITY {
            return ll;
        }
        let (done, next) = alpha.split_at_mut(t * k);
        predict(chain, &done[(t - 1) * k..], &mut pred);
        ll += forward_step(&pred, &logb[t * k..(t + 1) * k], &mut next[..k], &mut emit[t * k..(t + 1) * k]);
    }
    if ll == f64::NEG_INFINITY {
        return ll;
    }
    // Backward: beta_t(i) = Σ_j a_ij w_{t+1}(j) with w = emit · beta, flushed below TINY so that
    // every product stays normal.
    let mut w = vec![0.0; k];
    let mut w_floor = vec![0.0; k];
    beta[(t_len - 1) * k..t_len * k].fill(1.0);
    for t in (0..t_len - 1).rev() {
        let (head, tail) = beta.split_at_mut((t + 1) * k);
        let next = &tail[..k];
        let e = &emit[(t + 1) * k..(t + 2) * k];
        for j in 0..k {
            let v = if e[j] == 0.0 || next[j] < TINY { 0.0 } else { e[j] * next[j] };
            w[j] = if v < TINY { 0.0 } else { v };
        }
        let cur = &mut head[t * k..];
        for i in 0..k {
            let mut s = 0.0;
            for &(j, a) in &chain.succs[i] {
                if w[j] != 0.0 {
                    s += a * w[j];
                }
            }
            cur[i] = s;
        }
    }
    for t in 0..t_len {
        let mut s = 0.0;
        for i in 0..k {
            let (a, b) = (alpha[t * k + i], beta[t * k + i]);
            let g = if a == 0.0 || b < TINY { 0.0 } else { a * b };
            gamma[t * k + i] = g;
            s += g;
        }
        if s > 0.0 {
            let inv = 1.0 / s;
            for g in &mut gamma[t * k..(t + 1) * k] {
                *g *= inv;
            }
        }
    }
    if let Some(xi) = xi_sum {
        for t in 0..t_len - 1 {
            let a_t = &alpha[t * k..(t + 1) * k];
            let e = &emit[(t + 1) * k..(t + 2) * k];
            let b = &beta[(t + 1) * k..(t + 2) * k];
            for j in 0..k {
                let v = if e[j] == 0.0 || b[j] < TINY { 0.0 } else { e[j] * b[j] };
                w[j] = v;
                // A term alpha·a·w is formed only if it is at least 1e-300 (normal and not negligible).
                w_floor[j] = if v > 0.0 { 1e-300 / v } else { f64::INFINITY };
            }
            for i in 0..k {
                if a_t[i] == 0.0 {
                    continue;
                }
                for &(j, a) in &chain.succs[i] {
                    let p = a_t[i] * a;
                    if p >= w_floor[j] {
                        xi[i * k + j] += p * w[j];
                    }
                }
            }
        }
    }
    ll
}

/// Viterbi path and its joint log-probability (log space, ties broken towards the lower state index
/// as hmmlearn does). Returns −∞ and an arbitrary path when the sequence is impossible.
pub(crate) fn viterbi(chain: &Chain, logb: &[f64], path: &mut Vec<usize>) -> f64 {
    let k = chain.k;
    let t_len = logb.len() / k;
    let mut delta = vec![0.0; t_len * k];
    for j in 0..k {
        delta[j] = chain.log_start[j] + logb[j];
    }
    for t in 1..t_len {
        let (done, next) = delta.split_at_mut(t * k);
        let prev = &done[(t - 1) * k..];
        for j in 0..k {
            let mut best = f64::NEG_INFINITY;
            for &(i, _) in &chain.preds[j] {
                let v = prev[i] + chain.log_trans[i * k + j];
                if v > best {
                    best = v;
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
            let v = d + chain.log_trans[i * k + state];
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
