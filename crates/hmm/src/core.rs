//! Inference kernels shared by every emission model. They work on a T x K matrix of log emission
//! probabilities, so Gaussian and categorical models use the same code.
//!
//! All results are exact over the whole double range; three paths get there cheaply:
//! * forward-backward first runs Rabiner's classic scaled recursion (K exponentials per frame,
//!   nothing else transcendental; dense chains use contiguous row loops). Its result is kept only if
//!   no state the data may still need underflowed: a state whose mass is at most 1e-270 while a
//!   neighbour was lost, or a frame normaliser at most 1e-280, sends the sequence to
//! * the exact pass (for sparse chains: a plain log-space recursion that combines each state's one
//!   or two neighbours with log-add-exp, rarely needing an exponential), in which every state carries its log forward (and backward) value and the
//!   mixing sums use probability space only as a fast path, redone in log space for a state whose
//!   sum may have lost underflowed terms. States far below the best one (e⁻¹⁰⁰⁰ is common with
//!   narrow Gaussians in many dimensions) are therefore never lost; a plainly scaled recursion would
//!   then be wrong by hundreds of nats when a later frame can only be explained through them;
//! * forward-only scoring of sparse (left-to-right) chains runs in log space directly, adding each
//!   state's one or two predecessors with log-add-exp, which needs no exponential when the terms are
//!   more than 40 nats apart: the common case when one motion is scored against another's model.
//!
//! Transitions are also stored sparsely (predecessor and successor lists), so left-to-right models
//! cost O(T·K) instead of O(T·K²). A frame no reachable state can emit makes the sequence
//! impossible, reported as a log-likelihood of −∞, never NaN. Viterbi runs in log space.

/// Below this a probability-space sum may have lost mass to underflowed terms; redo it in log space.
const SAFE_SUM: f64 = 1e-280;
/// exp(x) for x below this is treated as 0 in fast paths (e^-700 ≈ 1e-304; also avoids libm's slow
/// underflow path).
const EXP_CUTOFF: f64 = -700.0;

/// Transition matrix with its nonzero pattern, prepared for the recursions.
#[derive(Debug, Clone)]
pub(crate) struct Chain {
    pub k: usize,
    /// Row-major transition matrix, and whether it is dense enough for row-wise vector loops.
    pub trans: Vec<f64>,
    pub dense: bool,
    /// Transposed log transition matrix: `log_trans_t[j * k + i] = ln a_ij` (Viterbi reads columns).
    pub log_trans_t: Vec<f64>,
    pub start_prob: Vec<f64>,
    pub log_start: Vec<f64>,
    pub log_trans: Vec<f64>,
    /// For each state j: (i, a_ij) for every nonzero a_ij.
    pub preds: Vec<Vec<(usize, f64)>>,
    /// For each state i: (j, a_ij) for every nonzero a_ij.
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
                if a > 0.0 {
                    preds[j].push((i, a));
                    succs[i].push((j, a));
                }
            }
        }
        let nonzero = trans.iter().filter(|&&a| a > 0.0).count();
        Self {
            k,
            trans: trans.to_vec(),
            dense: 4 * nonzero > k * k,
            log_trans_t: (0..k * k).map(|x| trans[(x % k) * k + x / k].ln()).collect(),
            start_prob: start.to_vec(),
            log_start: start.iter().map(|p| p.ln()).collect(),
            log_trans: trans.iter().map(|p| p.ln()).collect(),
            preds,
            succs,
        }
    }
}

#[inline]
fn exp_or_zero(x: f64) -> f64 {
    if x > EXP_CUTOFF { x.exp() } else { 0.0 }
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
    let mut shift = f64::NEG_INFINITY;
    let mut any_slow = first;
    if chain.dense && !first {
        // Mixing sums row by row (contiguous, vectorisable): sums = Σ_i α_i A[i, :].
        state.sums.fill(0.0);
        for i in 0..k {
            let ai = state.alpha[i];
            if ai != 0.0 {
                for (s, &a) in state.sums.iter_mut().zip(&chain.trans[i * k..(i + 1) * k]) {
                    *s += ai * a;
                }
            }
        }
    }
    for j in 0..k {
        if first {
            state.fast[j] = false;
            state.slow[j] = chain.log_start[j] + logb[j];
            shift = shift.max(state.slow[j]);
            continue;
        }
        let s = if chain.dense { state.sums[j] } else { chain.preds[j].iter().map(|&(i, a)| state.alpha[i] * a).sum() };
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
            for &(i, _) in &chain.preds[j] {
                m = m.max(state.prev_log[i] + chain.log_trans[i * k + j]);
            }
            let lp = if m == f64::NEG_INFINITY {
                m
            } else {
                let mut t = 0.0;
                for &(i, _) in &chain.preds[j] {
                    t += (state.prev_log[i] + chain.log_trans[i * k + j] - m).exp();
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
    let Lattice { log_alpha, log_w, lost, pred, .. } = lattice;
    if let Some(ll) = scaled_forward(chain, logb, log_alpha, log_w, lost, pred) {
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
    let t_len = logb.len() / k;
    la.resize(t_len * k, 0.0);
    for j in 0..k {
        la[j] = chain.log_start[j] + logb[j];
    }
    for t in 1..t_len {
        for j in 0..k {
            let mut acc = f64::NEG_INFINITY;
            for &(i, _) in &chain.preds[j] {
                acc = log_add(acc, la[(t - 1) * k + i] + chain.log_trans[i * k + j]);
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
    /// Scaled pass: states whose forward value underflowed (T x K), and predicted probabilities.
    lost: Vec<bool>,
    pred: Vec<f64>,
}

/// Full forward-backward: returns the log-likelihood, writes posteriors to `gamma` (T x K) and, if
/// given, adds expected transition counts Σ_t ξ_t(i, j) to `xi_sum` (K x K).
///
/// Runs the classic scaled recursion first (K exponentials per frame, nothing else transcendental)
/// and keeps its result when it is provably exact: no state the data may still need was lost to
/// underflow. Otherwise the sequence is redone by [`forward_backward_exact`].
pub(crate) fn forward_backward(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
) -> f64 {
    let k = chain.k;
    let mut xi_local = xi_sum.as_ref().map(|_| vec![0.0; k * k]);
    match forward_backward_scaled(chain, logb, lattice, gamma, xi_local.as_deref_mut()) {
        Some(ll) => {
            if let (Some(dst), Some(src)) = (xi_sum, xi_local) {
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += s;
                }
            }
            ll
        }
        None if chain.dense => forward_backward_exact(chain, logb, lattice, gamma, xi_sum),
        None => forward_backward_log_sparse(chain, logb, lattice, gamma, xi_sum),
    }
}

/// log(e^a + e^b), skipping the exponential when the terms are more than 40 nats apart.
#[inline]
fn log_add(a: f64, b: f64) -> f64 {
    let (hi, lo) = if a > b { (a, b) } else { (b, a) };
    if hi - lo > 40.0 || lo == f64::NEG_INFINITY { hi } else { hi + (lo - hi).exp().ln_1p() }
}

/// Plain log-space forward-backward for sparse chains (the fallback of the scaled pass there): each
/// state combines its one or two neighbours with [`log_add`], so the recursions rarely need an
/// exponential; posteriors and transition counts take one each.
fn forward_backward_log_sparse(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
) -> f64 {
    let k = chain.k;
    let t_len = logb.len() / k;
    let ll = log_forward_sparse(chain, logb, &mut lattice.log_alpha);
    if ll == f64::NEG_INFINITY {
        return ll;
    }
    let (la, lb) = (&lattice.log_alpha, &mut lattice.log_beta);
    lb.resize(t_len * k, 0.0);
    lb[(t_len - 1) * k..].fill(0.0);
    for t in (0..t_len - 1).rev() {
        for i in 0..k {
            let mut acc = f64::NEG_INFINITY;
            for &(j, _) in &chain.succs[i] {
                acc = log_add(acc, chain.log_trans[i * k + j] + logb[(t + 1) * k + j] + lb[(t + 1) * k + j]);
            }
            lb[t * k + i] = acc;
        }
    }
    for t in 0..t_len {
        let row = &mut gamma[t * k..(t + 1) * k];
        let mut s = 0.0;
        for i in 0..k {
            row[i] = exp_or_zero(la[t * k + i] + lb[t * k + i] - ll);
            s += row[i];
        }
        if s > 0.0 {
            for g in row.iter_mut() {
                *g /= s;
            }
        }
    }
    if let Some(xi) = xi_sum {
        for t in 0..t_len - 1 {
            for i in 0..k {
                // No cut-off on the forward term alone: with densities (log b > 0) the backward
                // term can make up for a forward term far below e^-700.
                let a = la[t * k + i] - ll;
                if a == f64::NEG_INFINITY {
                    continue;
                }
                for &(j, _) in &chain.succs[i] {
                    xi[i * k + j] +=
                        exp_or_zero(a + chain.log_trans[i * k + j] + logb[(t + 1) * k + j] + lb[(t + 1) * k + j]);
                }
            }
        }
    }
    ll
}

/// The scaled forward pass of [`forward_backward_scaled`]: fills normalised forward probabilities,
/// emission factors (already divided by the frame normaliser) and lost flags; returns the
/// log-likelihood, or `None` when scaling may have lost a state that matters.
fn scaled_forward(
    chain: &Chain,
    logb: &[f64],
    alpha: &mut Vec<f64>,
    emit: &mut Vec<f64>,
    lost: &mut Vec<bool>,
    pred: &mut Vec<f64>,
) -> Option<f64> {
    let k = chain.k;
    let t_len = logb.len() / k;
    alpha.resize(t_len * k, 0.0);
    emit.resize(t_len * k, 0.0);
    lost.resize(t_len * k, false);
    pred.resize(k, 0.0);
    let mut ll = 0.0;
    for t in 0..t_len {
        let row = &logb[t * k..(t + 1) * k];
        if t == 0 {
            pred.copy_from_slice(&chain.start_prob);
        } else {
            let prev = &alpha[(t - 1) * k..t * k];
            let prev_lost = &lost[(t - 1) * k..t * k];
            if chain.dense {
                // pred = Σ_i α_i A[i, :], row by row (contiguous, vectorisable).
                pred.fill(0.0);
                for (i, &ai) in prev.iter().enumerate() {
                    if ai != 0.0 {
                        for (p, &a) in pred.iter_mut().zip(&chain.trans[i * k..(i + 1) * k]) {
                            *p += ai * a;
                        }
                    }
                }
            } else {
                for j in 0..k {
                    let mut s = 0.0;
                    for &(i, a) in &chain.preds[j] {
                        s += prev[i] * a;
                    }
                    pred[j] = s;
                }
            }
            let any_lost = prev_lost.iter().any(|&l| l);
            for j in 0..k {
                if pred[j] > LOST_MARGIN || (pred[j] > 0.0 && !any_lost) {
                    continue;
                }
                // Small or zero: was mass lost on the way in?
                let mut needs_lost = false;
                let mut fed = false;
                for &(i, _) in &chain.preds[j] {
                    needs_lost |= prev_lost[i];
                    fed |= prev[i] > 0.0;
                }
                if (needs_lost && pred[j] <= LOST_MARGIN) || (pred[j] == 0.0 && fed) {
                    return None;
                }
            }
        }
        let mut shift = f64::NEG_INFINITY;
        for j in 0..k {
            if pred[j] > 0.0 && row[j] > shift {
                shift = row[j];
            }
        }
        if shift == f64::NEG_INFINITY {
            return None;
        }
        let (a_row, rest) = alpha[t * k..].split_at_mut(k);
        let _ = rest;
        let e_row = &mut emit[t * k..(t + 1) * k];
        let l_row = &mut lost[t * k..(t + 1) * k];
        let mut sum = 0.0;
        for j in 0..k {
            let e = if pred[j] > 0.0 { exp_or_zero(row[j] - shift) } else { 0.0 };
            e_row[j] = e;
            a_row[j] = e * pred[j];
            sum += a_row[j];
        }
        if sum <= SAFE_SUM {
            return None;
        }
        let inv = 1.0 / sum;
        for j in 0..k {
            let a = a_row[j] * inv;
            l_row[j] = pred[j] > 0.0 && a < LOST;
            if l_row[j] {
                a_row[j] = 0.0;
                e_row[j] = 0.0;
            } else {
                a_row[j] = a;
                e_row[j] *= inv;
            }
        }
        ll += shift + sum.ln();
    }
    Some(ll)
}

/// Rabiner's scaled forward-backward in probability space, or `None` when scaling may have lost a
/// state that matters: a state whose forward (or backward) mass is at most [`SAFE_SUM`] while one
/// of its predecessors (successors) underflowed, or a frame whose normaliser is at most `SAFE_SUM`.
/// Underflowed states that are not needed carry less than 1e-280 of any sum they enter.
fn forward_backward_scaled(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
) -> Option<f64> {
    let k = chain.k;
    let t_len = logb.len() / k;
    let Lattice { log_alpha: alpha, log_beta: beta, log_w: emit, lost, pred, .. } = lattice;
    beta.resize(t_len * k, 0.0);
    let ll = scaled_forward(chain, logb, alpha, emit, lost, pred)?;
    // Backward, only for states the forward pass reached.
    // Backward, only for states the forward pass reached; w_j = emit_{t+1}(j) β_{t+1}(j) is kept
    // per frame for the ξ sums.
    beta[(t_len - 1) * k..].fill(1.0);
    let w_all = &mut lattice.w;
    w_all.resize(t_len * k, 0.0);
    for t in (0..t_len - 1).rev() {
        let (head, tail) = beta.split_at_mut((t + 1) * k);
        let next = &tail[..k];
        let e = &emit[(t + 1) * k..(t + 2) * k];
        let next_lost = &lost[(t + 1) * k..(t + 2) * k];
        let w = &mut w_all[t * k..(t + 1) * k];
        for j in 0..k {
            w[j] = e[j] * next[j];
        }
        let any_lost = next_lost.iter().any(|&l| l);
        for i in 0..k {
            if alpha[t * k + i] == 0.0 {
                head[t * k + i] = 0.0;
                continue;
            }
            let s = if chain.dense {
                chain.trans[i * k..(i + 1) * k].iter().zip(w.iter()).map(|(a, w)| a * w).sum::<f64>()
            } else {
                chain.succs[i].iter().map(|&(j, a)| a * w[j]).sum::<f64>()
            };
            if s <= LOST_MARGIN && (any_lost || s == 0.0) {
                let mut needs_lost = false;
                let mut fed = false;
                for &(j, _) in &chain.succs[i] {
                    needs_lost |= next_lost[j];
                    fed |= e[j] > 0.0;
                }
                if needs_lost || (s == 0.0 && fed) {
                    return None;
                }
            }
            head[t * k + i] = s;
        }
    }
    for t in 0..t_len {
        let mut s = 0.0;
        for i in 0..k {
            let g = alpha[t * k + i] * beta[t * k + i];
            gamma[t * k + i] = g;
            s += g;
        }
        if !(s > SAFE_SUM && s.is_finite()) {
            return None;
        }
        let inv = 1.0 / s;
        for g in &mut gamma[t * k..(t + 1) * k] {
            *g *= inv;
        }
    }
    if let Some(xi) = xi_sum {
        for t in 0..t_len - 1 {
            let a_t = &alpha[t * k..(t + 1) * k];
            let w = &lattice.w[t * k..(t + 1) * k];
            for i in 0..k {
                let ai = a_t[i];
                if ai == 0.0 {
                    continue;
                }
                if chain.dense {
                    let row = &chain.trans[i * k..(i + 1) * k];
                    for ((x, &a), &wj) in xi[i * k..(i + 1) * k].iter_mut().zip(row).zip(w) {
                        *x += ai * a * wj;
                    }
                } else {
                    for &(j, a) in &chain.succs[i] {
                        xi[i * k + j] += ai * a * w[j];
                    }
                }
            }
        }
    }
    Some(ll)
}

/// Exact forward-backward over the whole double range (see the module docs).
fn forward_backward_exact(
    chain: &Chain,
    logb: &[f64],
    lattice: &mut Lattice,
    gamma: &mut [f64],
    xi_sum: Option<&mut [f64]>,
) -> f64 {
    let k = chain.k;
    let t_len = logb.len() / k;
    lattice.log_alpha.resize(t_len * k, 0.0);
    lattice.log_beta.resize(t_len * k, 0.0);
    lattice.log_norm.resize(t_len, 0.0);
    lattice.log_w.resize(t_len * k, 0.0);
    lattice.w.resize(t_len * k, 0.0);
    lattice.w_max.resize(t_len, 0.0);
    let mut state = ForwardState::new(k);
    let mut ll = 0.0;
    for t in 0..t_len {
        let c = forward_step(chain, &mut state, &logb[t * k..(t + 1) * k], t == 0);
        lattice.log_norm[t] = c;
        ll += c;
        if ll == f64::NEG_INFINITY {
            return ll;
        }
        for i in 0..k {
            lattice.log_alpha[t * k + i] = state.log_alpha(i);
        }
    }
    let Lattice { log_alpha: la, log_beta: lb, log_norm: ln, log_w: lw_all, w: w_all, w_max, .. } = lattice;
    // Backward in the same normalisation: log w_j = log b_{t+1}(j) − log c_{t+1} + log β_{t+1}(j),
    // log β_t(i) = log Σ_j a_ij w_j. The weights are kept for the ξ sums below.
    lb[(t_len - 1) * k..].fill(0.0);
    for t in (0..t_len - 1).rev() {
        let lw = &mut lw_all[t * k..(t + 1) * k];
        let w = &mut w_all[t * k..(t + 1) * k];
        let mw = next_weights(logb, lb, ln, t, k, lw, w);
        w_max[t] = mw;
        for i in 0..k {
            let mut s = 0.0;
            for &(j, a) in &chain.succs[i] {
                s += a * w[j];
            }
            lb[t * k + i] = if s > SAFE_SUM {
                mw + s.ln()
            } else {
                let mut m = f64::NEG_INFINITY;
                for &(j, _) in &chain.succs[i] {
                    m = m.max(chain.log_trans[i * k + j] + lw[j]);
                }
                if m == f64::NEG_INFINITY {
                    m
                } else {
                    let mut acc = 0.0;
                    for &(j, _) in &chain.succs[i] {
                        acc += (chain.log_trans[i * k + j] + lw[j] - m).exp();
                    }
                    m + acc.ln()
                }
            };
        }
    }
    // Posteriors, normalised per frame as hmmlearn does.
    for t in 0..t_len {
        let row = &mut gamma[t * k..(t + 1) * k];
        let mut m = f64::NEG_INFINITY;
        for i in 0..k {
            row[i] = la[t * k + i] + lb[t * k + i];
            m = m.max(row[i]);
        }
        let mut s = 0.0;
        for g in row.iter_mut() {
            *g = exp_or_zero(*g - m);
            s += *g;
        }
        for g in row.iter_mut() {
            *g /= s;
        }
    }
    if let Some(xi) = xi_sum {
        let mut a_exp = vec![0.0; k];
        for t in 0..t_len - 1 {
            let (lw, w, mw) = (&lw_all[t * k..(t + 1) * k], &w_all[t * k..(t + 1) * k], w_max[t]);
            let ma = la[t * k..(t + 1) * k].iter().fold(f64::NEG_INFINITY, |m, &x| m.max(x));
            let f = ma + mw;
            if f <= 600.0 {
                // Fast path: ξ = exp(la_i − ma) a_ij w_j exp(f); any product lost to underflow is
                // below 1e-308 e^600 ≈ 1e-47.
                let scale = f.exp();
                for i in 0..k {
                    a_exp[i] = exp_or_zero(la[t * k + i] - ma);
                }
                for i in 0..k {
                    if a_exp[i] == 0.0 {
                        continue;
                    }
                    for &(j, a) in &chain.succs[i] {
                        xi[i * k + j] += a_exp[i] * a * w[j] * scale;
                    }
                }
            } else {
                for i in 0..k {
                    for &(j, _) in &chain.succs[i] {
                        xi[i * k + j] += exp_or_zero(la[t * k + i] + chain.log_trans[i * k + j] + lw[j]);
                    }
                }
            }
        }
    }
    ll
}

/// Log weights of frame t+1 for the backward pass: `lw_j = log b_{t+1}(j) − log c_{t+1} + log β_{t+1}(j)`,
/// their maximum `mw`, and `w_j = exp(lw_j − mw)`. Returns `mw`.
#[inline]
fn next_weights(logb: &[f64], lb: &[f64], ln: &[f64], t: usize, k: usize, lw: &mut [f64], w: &mut [f64]) -> f64 {
    let mut mw = f64::NEG_INFINITY;
    for j in 0..k {
        lw[j] = logb[(t + 1) * k + j] - ln[t + 1] + lb[(t + 1) * k + j];
        mw = mw.max(lw[j]);
    }
    for j in 0..k {
        w[j] = exp_or_zero(lw[j] - mw);
    }
    mw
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
            if chain.dense {
                for (&p, &l) in prev.iter().zip(&chain.log_trans_t[j * k..(j + 1) * k]) {
                    let v = p + l;
                    if v > best {
                        best = v;
                    }
                }
            } else {
                for &(i, _) in &chain.preds[j] {
                    let v = prev[i] + chain.log_trans[i * k + j];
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
