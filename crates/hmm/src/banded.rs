//! Log-space forward and backward recursions for banded chains (left-to-right, with or without
//! skips), four states per AVX2 vector. They are the exact pass of training for such chains,
//! which the scaled recursion cannot serve (a state the data left underflows and cannot be
//! refilled; see the `core` module docs).
//!
//! Each state gathers its few neighbours along the chain's diagonals, so a frame is a handful of
//! vector additions, one vectorised exponential per extra diagonal and one vectorised logarithm:
//! no branch per state and no libm call, where the per-state recursion calls `exp` and `log1p`
//! for every pair of terms within 40 nats. The kernels are fdlibm's algorithms in vector form
//! (exponential within 2 ulp, logarithm within 1 ulp, both tested), so results agree with the
//! per-state recursion to rounding.

/// A term this many nats below the largest of its sum is below half an ulp of it and is skipped.
const SKIP: f64 = 40.0;

/// Most diagonals a chain may have for the banded recursions.
pub(crate) const MAX_DIAGONALS: usize = 4;

/// A sparse chain as its nonzero diagonals: diagonal o holds the transitions i → i + o. Rows are
/// padded to a multiple of four states with −∞.
#[derive(Debug, Clone)]
pub(crate) struct Diagonals {
    /// Padded row width.
    width: usize,
    /// −∞ values on each side of a gathered row: the largest |o|.
    margin: usize,
    /// Per diagonal, where the forward pass's state j finds its predecessor j − o in the padded
    /// row (margin − o), and the backward pass's state i its successor i + o (margin + o).
    into_start: Vec<usize>,
    from_start: Vec<usize>,
    /// Per diagonal, `width` values: ln a_{j−o, j} at j (forward), ln a_{i, i+o} at i (backward);
    /// −∞ where the entry is zero or outside the matrix.
    into: Vec<f64>,
    from: Vec<f64>,
}

impl Diagonals {
    /// The diagonals of a K x K row-major transition matrix, or `None` when it has more than
    /// [`MAX_DIAGONALS`] (or none).
    pub(crate) fn new(k: usize, trans: &[f64]) -> Option<Self> {
        let mut offsets: Vec<isize> = Vec::new();
        for i in 0..k {
            for j in 0..k {
                let o = j as isize - i as isize;
                if trans[i * k + j] > 0.0 && !offsets.contains(&o) {
                    offsets.push(o);
                }
            }
        }
        if offsets.is_empty() || offsets.len() > MAX_DIAGONALS {
            return None;
        }
        offsets.sort_unstable();
        let width = k.div_ceil(4) * 4;
        let margin = offsets.iter().map(|o| o.unsigned_abs()).max().unwrap_or(0);
        let mut into = vec![f64::NEG_INFINITY; offsets.len() * width];
        let mut from = into.clone();
        let log_of = |i: isize, j: isize| {
            let inside = (0..k as isize).contains(&i) && (0..k as isize).contains(&j);
            let a = if inside { trans[i as usize * k + j as usize] } else { 0.0 };
            if a > 0.0 { a.ln() } else { f64::NEG_INFINITY }
        };
        for (d, &o) in offsets.iter().enumerate() {
            for s in 0..k as isize {
                into[d * width + s as usize] = log_of(s - o, s);
                from[d * width + s as usize] = log_of(s, s + o);
            }
        }
        Some(Self {
            width,
            margin,
            into_start: offsets.iter().map(|&o| (margin as isize - o) as usize).collect(),
            from_start: offsets.iter().map(|&o| (margin as isize + o) as usize).collect(),
            into,
            from,
        })
    }
}

/// Row buffers of [`log_banded_recursions`]: the rows the forward and the backward recursion gather
/// from, with −∞ margins.
#[derive(Debug, Default)]
pub(crate) struct BandScratch {
    fwd_src: Vec<f64>,
    bwd_src: Vec<f64>,
    /// Per diagonal and state, the transition counts being summed.
    counts: Vec<f64>,
}

impl BandScratch {
    /// Bytes held by the buffers.
    pub(crate) fn heap_bytes(&self) -> usize {
        (self.fwd_src.capacity() + self.bwd_src.capacity() + self.counts.capacity()) * 8
    }
}

/// Whether this CPU runs the banded recursions (AVX2 and FMA).
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Adds the expected transition counts Σ_t ξ_t(i, i + o) of every diagonal to `xi` (K x K), from
/// the log forward and backward values of [`log_banded_recursions`] and the log-likelihood `ll`;
/// each frame's terms are exponentiated four states at a time and summed per transition in frame
/// order. Returns `false` (adding nothing) when the CPU has no AVX2 and FMA.
#[allow(clippy::too_many_arguments)]
pub(crate) fn banded_transition_counts(
    diag: &Diagonals,
    logb: &[f64],
    la: &[f64],
    lb: &[f64],
    ll: f64,
    xi: &mut [f64],
    scratch: &mut BandScratch,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: AVX2 and FMA are present (checked just above).
        unsafe { avx2::transition_counts(diag, logb, la, lb, ll, xi, scratch) };
        return true;
    }
    let _ = (diag, logb, la, lb, ll, xi, scratch);
    false
}

/// Log forward values into `la` and log backward values into `lb` (T x K each, unnormalised) for
/// the log emissions `logb`, returning the log-likelihood (−∞ when the sequence is impossible;
/// `lb` is then left unset). `None` when the CPU has no AVX2 and FMA: the caller runs the
/// per-state recursion instead.
pub(crate) fn log_banded_recursions(
    log_start: &[f64],
    diag: &Diagonals,
    logb: &[f64],
    la: &mut Vec<f64>,
    lb: &mut Vec<f64>,
    scratch: &mut BandScratch,
) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: AVX2 and FMA are present (checked just above).
        return Some(unsafe { avx2::recursions(log_start, diag, logb, la, lb, scratch) });
    }
    let _ = (log_start, diag, logb, la, lb, scratch);
    None
}

/// [`log_banded_recursions`] of two sequences at once (their recursions interleaved, which hides
/// the latency of each; the results are those of two separate calls). `None` without AVX2 and FMA.
pub(crate) fn log_banded_recursions_pair(
    log_start: &[f64],
    diag: &Diagonals,
    logb: [&[f64]; 2],
    lattices: [(&mut Vec<f64>, &mut Vec<f64>, &mut BandScratch); 2],
) -> Option<[f64; 2]> {
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: AVX2 and FMA are present (checked just above).
        return Some(unsafe { avx2::recursions_pair(log_start, diag, logb, lattices) });
    }
    let _ = (log_start, diag, logb, lattices);
    None
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{BandScratch, Diagonals, SKIP};
    use std::arch::x86_64::*;

    /// One sequence's recursions in progress (see [`recursions`]).
    struct Run<'a> {
        diag: &'a Diagonals,
        k: usize,
        t_len: usize,
        logb: &'a [f64],
        la: &'a mut Vec<f64>,
        lb: &'a mut Vec<f64>,
        fwd_src: &'a mut Vec<f64>,
        bwd_src: &'a mut Vec<f64>,
    }

    impl<'a> Run<'a> {
        fn new(
            log_start: &[f64],
            diag: &'a Diagonals,
            logb: &'a [f64],
            la: &'a mut Vec<f64>,
            lb: &'a mut Vec<f64>,
            scratch: &'a mut BandScratch,
        ) -> Self {
            let k = log_start.len();
            let t_len = logb.len() / k;
            let BandScratch { fwd_src, bwd_src, .. } = scratch;
            for src in [&mut *fwd_src, &mut *bwd_src] {
                src.clear();
                src.resize(diag.width + 2 * diag.margin, f64::NEG_INFINITY);
            }
            la.resize(t_len * k, 0.0);
            lb.resize(t_len * k, 0.0);
            for j in 0..k {
                la[j] = log_start[j] + logb[j];
            }
            lb[(t_len - 1) * k..].fill(0.0);
            Self { diag, k, t_len, logb, la, lb, fwd_src, bwd_src }
        }

        /// Forward frame t and backward frame T − 1 − t (1 ≤ t < T): the two recursions are
        /// independent, and each alone would wait on its own exponential and logarithm every
        /// frame.
        ///
        /// # Safety
        /// The CPU must have AVX2 and FMA (inlined into a function compiled for them).
        #[inline(always)]
        unsafe fn step(&mut self, t: usize) {
            let (k, diag) = (self.k, self.diag);
            let (w, margin) = (diag.width, diag.margin);
            let tb = self.t_len - 1 - t;
            let (la, lb, logb) = (&mut *self.la, &mut *self.lb, self.logb);
            self.fwd_src[margin..margin + k].copy_from_slice(&la[(t - 1) * k..t * k]);
            for ((x, &b), &e) in self.bwd_src[margin..margin + k]
                .iter_mut()
                .zip(&lb[(tb + 1) * k..(tb + 2) * k])
                .zip(&logb[(tb + 1) * k..(tb + 2) * k])
            {
                *x = b + e;
            }
            let mut out = [[0.0f64; 4]; 2];
            for b in (0..w).step_by(4) {
                // SAFETY: the caller runs with AVX2 and FMA; `out` holds two rows of four doubles
                // (the stores are unaligned).
                unsafe {
                    let f = log_sum_block(&diag.into_start, &diag.into, self.fwd_src, b, w);
                    let g = log_sum_block(&diag.from_start, &diag.from, self.bwd_src, b, w);
                    _mm256_storeu_pd(out[0].as_mut_ptr(), f);
                    _mm256_storeu_pd(out[1].as_mut_ptr(), g);
                }
                let n = 4.min(k - b);
                for s in 0..n {
                    la[t * k + b + s] = out[0][s] + logb[t * k + b + s];
                    lb[tb * k + b + s] = out[1][s];
                }
            }
        }

        /// The log-likelihood from the last forward row.
        fn log_likelihood(&self) -> f64 {
            let last = &self.la[(self.t_len - 1) * self.k..];
            let m = last.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
            if m == f64::NEG_INFINITY || m.is_nan() {
                return f64::NEG_INFINITY;
            }
            m + last.iter().map(|v| (v - m).exp()).sum::<f64>().ln()
        }
    }

    /// See [`super::log_banded_recursions`].
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn recursions(
        log_start: &[f64],
        diag: &Diagonals,
        logb: &[f64],
        la: &mut Vec<f64>,
        lb: &mut Vec<f64>,
        scratch: &mut BandScratch,
    ) -> f64 {
        let mut run = Run::new(log_start, diag, logb, la, lb, scratch);
        for t in 1..run.t_len {
            // SAFETY: this function runs with AVX2 and FMA.
            unsafe { run.step(t) };
        }
        run.log_likelihood()
    }

    /// [`recursions`] of two sequences at once, frame by frame in one loop: four independent
    /// chains of exponentials and logarithms in flight instead of two.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn recursions_pair(
        log_start: &[f64],
        diag: &Diagonals,
        logb: [&[f64]; 2],
        lattices: [(&mut Vec<f64>, &mut Vec<f64>, &mut BandScratch); 2],
    ) -> [f64; 2] {
        let [(la0, lb0, s0), (la1, lb1, s1)] = lattices;
        let mut a = Run::new(log_start, diag, logb[0], la0, lb0, s0);
        let mut b = Run::new(log_start, diag, logb[1], la1, lb1, s1);
        let common = a.t_len.min(b.t_len);
        for t in 1..common {
            // SAFETY (here and below): this function runs with AVX2 and FMA.
            unsafe {
                a.step(t);
                b.step(t);
            }
        }
        for t in common.max(1)..a.t_len {
            unsafe { a.step(t) };
        }
        for t in common.max(1)..b.t_len {
            unsafe { b.step(t) };
        }
        [a.log_likelihood(), b.log_likelihood()]
    }

    /// The four values of `v` from `i`.
    fn four(v: &[f64], i: usize) -> &[f64; 4] {
        v[i..i + 4].try_into().expect("four values")
    }

    /// See [`super::banded_transition_counts`].
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn transition_counts(
        diag: &Diagonals,
        logb: &[f64],
        la: &[f64],
        lb: &[f64],
        ll: f64,
        xi: &mut [f64],
        scratch: &mut BandScratch,
    ) {
        let (w, margin, n) = (diag.width, diag.margin, diag.from_start.len());
        let k = xi.len().isqrt();
        let t_len = logb.len() / k;
        let BandScratch { fwd_src: cur, bwd_src: next, counts } = scratch;
        // cur: la_t − ll over a padded row (no margins needed: state i reads itself); next:
        // log b_{t+1} + lb_{t+1} with −∞ margins, read at i + o.
        cur.clear();
        cur.resize(w, f64::NEG_INFINITY);
        next.clear();
        next.resize(w + 2 * margin, f64::NEG_INFINITY);
        counts.clear();
        counts.resize(n * w, 0.0);
        for t in 0..t_len.saturating_sub(1) {
            for (c, &a) in cur[..k].iter_mut().zip(&la[t * k..(t + 1) * k]) {
                *c = a - ll;
            }
            for ((x, &b), &e) in next[margin..margin + k]
                .iter_mut()
                .zip(&lb[(t + 1) * k..(t + 2) * k])
                .zip(&logb[(t + 1) * k..(t + 2) * k])
            {
                *x = b + e;
            }
            for d in 0..n {
                for b in (0..w).step_by(4) {
                    let acc: &mut [f64; 4] = (&mut counts[d * w + b..d * w + b + 4]).try_into().expect("four values");
                    // SAFETY: this function runs with AVX2 and FMA; every pointer is to four
                    // doubles (unaligned loads and stores).
                    unsafe {
                        let x = _mm256_add_pd(
                            _mm256_add_pd(
                                _mm256_loadu_pd(four(cur, b).as_ptr()),
                                _mm256_loadu_pd(four(&diag.from, d * w + b).as_ptr()),
                            ),
                            _mm256_loadu_pd(four(next, diag.from_start[d] + b).as_ptr()),
                        );
                        let sum = _mm256_add_pd(_mm256_loadu_pd(acc.as_ptr()), exp4(x));
                        _mm256_storeu_pd(acc.as_mut_ptr(), sum);
                    }
                }
            }
        }
        for (d, &s0) in diag.from_start.iter().enumerate() {
            let o = s0 as isize - margin as isize;
            for i in 0..k {
                let j = i as isize + o;
                if diag.from[d * w + i] > f64::NEG_INFINITY && (0..k as isize).contains(&j) {
                    xi[i * k + j as usize] += counts[d * w + i];
                }
            }
        }
    }

    /// ln Σ_d exp(src[starts[d] + s] + logs[d][s]) for the four states s = b..b+4 of a padded row
    /// (−∞ when every term is −∞): the terms relative to their maximum (which contributes exactly
    /// 1), so the sum never under- or overflows.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA (inlined into a function compiled for them).
    #[inline(always)]
    unsafe fn log_sum_block(starts: &[usize], logs: &[f64], src: &[f64], b: usize, w: usize) -> __m256d {
        // SAFETY: the caller runs with AVX2 and FMA (see the function's contract).
        unsafe {
            let neg_inf = _mm256_set1_pd(f64::NEG_INFINITY);
            let load = |v: &[f64], at: usize| -> __m256d {
                let four: &[f64; 4] = v[at..at + 4].try_into().expect("four values");
                // SAFETY: `four` is four readable doubles; the load is unaligned.
                _mm256_loadu_pd(four.as_ptr())
            };
            let term = |d: usize| _mm256_add_pd(load(src, starts[d] + b), load(logs, d * w + b));
            // A term more than SKIP nats below the largest changes nothing (1 + e^-40 rounds to
            // 1); when that holds for every other term of all four states, the sum is the maximum.
            let skip = _mm256_set1_pd(-SKIP);
            if starts.len() == 2 {
                // Left-to-right: one exponential (the smaller term's), no work for the larger.
                let (t0, t1) = (term(0), term(1));
                let (hi, lo) = (_mm256_max_pd(t0, t1), _mm256_min_pd(t0, t1));
                let gap = _mm256_sub_pd(lo, hi); // NaN where both are −∞: skipped, −∞ kept
                if _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_GT_OQ>(gap, skip)) == 0 {
                    return hi;
                }
                let sum = _mm256_add_pd(_mm256_set1_pd(1.0), exp4(gap));
                let finite = _mm256_cmp_pd::<_CMP_GT_OQ>(hi, neg_inf);
                return _mm256_blendv_pd(neg_inf, _mm256_add_pd(hi, ln4(sum)), finite);
            }
            let mut hi = term(0);
            for d in 1..starts.len() {
                hi = _mm256_max_pd(hi, term(d));
            }
            // Terms within SKIP of the maximum, per state (the maximum itself is one).
            let one = _mm256_set1_pd(1.0);
            let mut near = _mm256_setzero_pd();
            for d in 0..starts.len() {
                let within = _mm256_cmp_pd::<_CMP_GT_OQ>(_mm256_sub_pd(term(d), hi), skip);
                near = _mm256_add_pd(near, _mm256_and_pd(within, one));
            }
            if _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_GT_OQ>(near, _mm256_set1_pd(1.5))) == 0 {
                return hi;
            }
            // Rows whose terms are all −∞ take 0 as the reference (their sum is then 0).
            let finite = _mm256_cmp_pd::<_CMP_GT_OQ>(hi, neg_inf);
            let reference = _mm256_and_pd(hi, finite);
            let mut sum = _mm256_setzero_pd();
            for d in 0..starts.len() {
                sum = _mm256_add_pd(sum, exp4(_mm256_sub_pd(term(d), reference)));
            }
            _mm256_blendv_pd(neg_inf, _mm256_add_pd(hi, ln4(sum)), finite)
        }
    }

    /// e^x per lane, or 0 for x ≤ −700 (and NaN): the core module's scalar `exp_kernel` in vector
    /// form (Cody-Waite reduction by ln 2, degree-13 Taylor polynomial, exponent assembled from
    /// the rounding constant's bits), the polynomial by Estrin's scheme.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[inline(always)]
    pub(super) unsafe fn exp4(x: __m256d) -> __m256d {
        // SAFETY: the caller runs with AVX2 and FMA (see the function's contract).
        unsafe {
            const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
            const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
            const SHIFTER: f64 = 6_755_399_441_055_744.0;
            const C: [f64; 14] = [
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
            let xc = _mm256_max_pd(_mm256_min_pd(x, _mm256_set1_pd(709.0)), _mm256_set1_pd(-708.0));
            let kf = _mm256_fmadd_pd(xc, _mm256_set1_pd(std::f64::consts::LOG2_E), _mm256_set1_pd(SHIFTER));
            let n = _mm256_sub_pd(kf, _mm256_set1_pd(SHIFTER));
            let r = _mm256_fnmadd_pd(n, _mm256_set1_pd(LN2_LO), _mm256_fnmadd_pd(n, _mm256_set1_pd(LN2_HI), xc));
            // Estrin's scheme: depth four products instead of Horner's thirteen (the recursions
            // wait on this every frame).
            let pair = |i: usize| _mm256_fmadd_pd(_mm256_set1_pd(C[i + 1]), r, _mm256_set1_pd(C[i]));
            let r2 = _mm256_mul_pd(r, r);
            let r4 = _mm256_mul_pd(r2, r2);
            let r8 = _mm256_mul_pd(r4, r4);
            let s0 = _mm256_fmadd_pd(pair(2), r2, pair(0));
            let s1 = _mm256_fmadd_pd(pair(6), r2, pair(4));
            let s2 = _mm256_fmadd_pd(pair(10), r2, pair(8));
            let u0 = _mm256_fmadd_pd(s1, r4, s0);
            let u1 = _mm256_fmadd_pd(pair(12), r4, s2);
            let p = _mm256_fmadd_pd(u1, r8, u0);
            let bias = _mm256_set1_epi64x(SHIFTER.to_bits() as i64 - 1023);
            let e = _mm256_slli_epi64::<52>(_mm256_sub_epi64(_mm256_castpd_si256(kf), bias));
            let y = _mm256_mul_pd(p, _mm256_castsi256_pd(e));
            _mm256_and_pd(y, _mm256_cmp_pd::<_CMP_GT_OQ>(x, _mm256_set1_pd(-700.0)))
        }
    }

    /// ln x per lane for positive normal x (−∞ for x ≤ 0 and NaN): fdlibm's (musl's log.c)
    /// reduction to m ∈ [√2/2, √2) by integer operations on the bits, the exponent converted
    /// exactly through the 2^52 trick (AVX2 has no integer-to-double conversion), then its
    /// polynomial in s = f / (2 + f).
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[inline(always)]
    pub(super) unsafe fn ln4(x: __m256d) -> __m256d {
        // SAFETY: the caller runs with AVX2 and FMA (see the function's contract).
        unsafe {
            const LN2_HI: f64 = 6.931_471_803_691_238_e-1;
            const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
            const LG: [f64; 7] = [
                6.666_666_666_666_735e-1,
                3.999_999_999_940_942e-1,
                2.857_142_874_366_239e-1,
                2.222_219_843_214_978_4e-1,
                1.818_357_216_161_805e-1,
                1.531_383_769_920_937_3e-1,
                1.479_819_860_511_658_6e-1,
            ];
            const TWO52: f64 = 4_503_599_627_370_496.0;
            let set = _mm256_set1_pd;
            let ix = _mm256_add_epi64(
                _mm256_castpd_si256(x),
                _mm256_set1_epi64x(((0x3ff0_0000 - 0x3fe6_a09e) as i64) << 32),
            );
            let top = _mm256_or_si256(_mm256_srli_epi64::<52>(ix), _mm256_set1_epi64x(0x4330_0000_0000_0000));
            let dk = _mm256_sub_pd(_mm256_castsi256_pd(top), set(TWO52 + 1023.0));
            let mant = _mm256_add_epi64(
                _mm256_and_si256(ix, _mm256_set1_epi64x(0x000f_ffff_ffff_ffff)),
                _mm256_set1_epi64x(0x3fe6_a09e << 32),
            );
            let f = _mm256_sub_pd(_mm256_castsi256_pd(mant), set(1.0));
            let hfsq = _mm256_mul_pd(_mm256_mul_pd(set(0.5), f), f);
            let s = _mm256_div_pd(f, _mm256_add_pd(set(2.0), f));
            let z = _mm256_mul_pd(s, s);
            let w = _mm256_mul_pd(z, z);
            let t1 = _mm256_mul_pd(w, _mm256_fmadd_pd(w, _mm256_fmadd_pd(w, set(LG[5]), set(LG[3])), set(LG[1])));
            let t2 = _mm256_mul_pd(
                z,
                _mm256_fmadd_pd(
                    w,
                    _mm256_fmadd_pd(w, _mm256_fmadd_pd(w, set(LG[6]), set(LG[4])), set(LG[2])),
                    set(LG[0]),
                ),
            );
            // s (hfsq + R) + k ln2_lo − hfsq + f + k ln2_hi, in fdlibm's order.
            let mut y = _mm256_mul_pd(s, _mm256_add_pd(hfsq, _mm256_add_pd(t2, t1)));
            y = _mm256_add_pd(y, _mm256_mul_pd(dk, set(LN2_LO)));
            y = _mm256_sub_pd(y, hfsq);
            y = _mm256_add_pd(y, f);
            y = _mm256_add_pd(y, _mm256_mul_pd(dk, set(LN2_HI)));
            _mm256_blendv_pd(set(f64::NEG_INFINITY), y, _mm256_cmp_pd::<_CMP_GT_OQ>(x, _mm256_setzero_pd()))
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;
        use rand::{Rng, SeedableRng};
        use rand_chacha::ChaCha8Rng;

        /// Applies a four-lane kernel to every value (tests only; requires AVX2 and FMA).
        fn lanes(xs: &[f64], f: impl Fn(__m256d) -> __m256d) -> Vec<f64> {
            let mut ys = Vec::with_capacity(xs.len());
            for c in xs.chunks(4) {
                let mut v = [1.0; 4];
                v[..c.len()].copy_from_slice(c);
                let mut out = [0.0; 4];
                // SAFETY: four readable and writable doubles.
                unsafe { _mm256_storeu_pd(out.as_mut_ptr(), f(_mm256_loadu_pd(v.as_ptr()))) };
                ys.extend_from_slice(&out[..c.len()]);
            }
            ys
        }

        fn have_avx2() -> bool {
            std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        }

        fn ulp(a: f64, b: f64) -> i64 {
            (a.to_bits() as i64 - b.to_bits() as i64).abs()
        }

        #[test]
        fn vector_logarithm_is_within_one_ulp() {
            if !have_avx2() {
                return;
            }
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            // The whole normal range (log-uniform), the range the recursions use (sums in [1, 4])
            // and the reduction's boundaries.
            let mut xs: Vec<f64> = (0..20_000).map(|_| 10f64.powf(rng.random_range(-307.0..308.0))).collect();
            xs.extend((0..20_000).map(|_| rng.random_range(1.0..4.0)));
            xs.extend([1.0, 2.0, 0.5, std::f64::consts::SQRT_2, std::f64::consts::FRAC_1_SQRT_2]);
            xs.extend([
                1.0 + f64::EPSILON,
                f64::MIN_POSITIVE,
                f64::MAX,
                0.707_106_781_186_547_5,
                0.707_106_781_186_547_7,
            ]);
            // SAFETY (for the kernel calls here and below): AVX2 and FMA are present.
            let ys = lanes(&xs, |v| unsafe { ln4(v) });
            for (&x, &y) in xs.iter().zip(&ys) {
                assert!(ulp(y, x.ln()) <= 1, "ln({x}) = {y}, libm {}", x.ln());
            }
            let special = lanes(&[1.0, 0.0, -1.0, f64::NAN, f64::NEG_INFINITY, -0.0], |v| unsafe { ln4(v) });
            assert_eq!(special[0], 0.0);
            assert!(special[1..].iter().all(|&y| y == f64::NEG_INFINITY), "{special:?}");
        }

        #[test]
        fn vector_exponential_is_within_two_ulp() {
            if !have_avx2() {
                return;
            }
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let mut xs: Vec<f64> = (0..20_000).map(|_| rng.random_range(-700.0..709.0)).collect();
            xs.extend((0..20_000).map(|_| rng.random_range(-2.0..2.0)));
            xs.extend([0.0, -0.0, 1.0, -1.0, 709.0, -699.999, 1e-300, -1e-300]);
            let ys = lanes(&xs, |v| unsafe { exp4(v) });
            for (&x, &y) in xs.iter().zip(&ys) {
                assert!(ulp(y, x.exp()) <= 2, "exp({x}) = {y}, libm {}", x.exp());
            }
            let cut = lanes(&[-700.5, -1e4, f64::NEG_INFINITY, f64::NAN], |v| unsafe { exp4(v) });
            assert_eq!(cut, vec![0.0; 4]);
        }
    }
}
