//! Exact forward-backward for banded chains (left-to-right, with or without skips), four states
//! per AVX2 vector. It is the exact pass of training for such chains, which the scaled recursion
//! cannot serve (a state the data left underflows and cannot be refilled; see the `core` module
//! docs).
//!
//! Values are kept in extended range: a mantissa and an integer exponent held as a double, so
//! nothing under- or overflows however far a state falls behind (e⁻¹⁰⁰⁰⁰ is as exact as 0.5),
//! and a frame needs no transcendental function: each state gathers its few neighbours along the
//! chain's diagonals, aligns their exponents with a power of two built from bits, and multiplies.
//! Mantissas are renormalised (by bit operations) only every [`RENORMALISE`] frames, which keeps
//! that step off most frames' critical path; rescaling by a power of two is exact, so the results
//! are those of renormalising every frame. Only the emission densities are split once into
//! mantissa and exponent (one vectorised exponential per value, off the recursions' critical
//! path). Every operation rounds once, relative to the value itself, so the results are at least
//! as accurate as a log-space recursion's, whose error grows with the size of the logarithms.

/// Most diagonals a chain may have for the banded pass.
pub(crate) const MAX_DIAGONALS: usize = 4;

/// A sparse chain as its nonzero diagonals: diagonal o holds the transitions i → i + o, each as
/// mantissa and exponent. Rows are padded to a multiple of four states.
#[derive(Debug, Clone)]
pub(crate) struct Diagonals {
    /// States, and the padded row width.
    k: usize,
    width: usize,
    /// Values on each side of a stored row (zero mantissa, exponent −∞): the largest |o|.
    margin: usize,
    /// The offsets o.
    offsets: Vec<isize>,
    /// Per diagonal, `width` values each: a_{j−o, j} at j (forward: state j gathers from j − o)
    /// and a_{i, i+o} at i (backward: state i gathers from i + o), as mantissa and exponent; 0
    /// and −∞ where the entry is zero or outside the matrix.
    into_m: Vec<f64>,
    into_e: Vec<f64>,
    from_m: Vec<f64>,
    from_e: Vec<f64>,
}

/// `x = m · 2^e` with m in [1, 2), or (0, −∞) for x = 0 (x finite, non-negative), read from the
/// bits (exact; subnormals are scaled by 2^64 first).
fn split_scalar(x: f64) -> (f64, f64) {
    if x == 0.0 {
        return (0.0, f64::NEG_INFINITY);
    }
    let (x, bias) = if x < f64::MIN_POSITIVE { (x * 2f64.powi(64), 64.0) } else { (x, 0.0) };
    let (m, e) = crate::core::split_bits(x);
    (m, e as f64 - bias)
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
        let n = offsets.len();
        let (mut into_m, mut from_m) = (vec![0.0; n * width], vec![0.0; n * width]);
        let (mut into_e, mut from_e) = (vec![f64::NEG_INFINITY; n * width], vec![f64::NEG_INFINITY; n * width]);
        let entry = |i: isize, j: isize| {
            let inside = (0..k as isize).contains(&i) && (0..k as isize).contains(&j);
            split_scalar(if inside { trans[i as usize * k + j as usize].max(0.0) } else { 0.0 })
        };
        for (d, &o) in offsets.iter().enumerate() {
            for s in 0..k as isize {
                (into_m[d * width + s as usize], into_e[d * width + s as usize]) = entry(s - o, s);
                (from_m[d * width + s as usize], from_e[d * width + s as usize]) = entry(s, s + o);
            }
        }
        Some(Self { k, width, margin, offsets, into_m, into_e, from_m, from_e })
    }

    /// Row stride of the lattices: the padded width plus a margin on each side.
    fn stride(&self) -> usize {
        self.width + 2 * self.margin
    }
}

/// Lattices of the banded pass for one sequence (T rows of [`Diagonals::stride`] values, each a
/// mantissa array and an exponent array): forward and backward values, emission densities, and
/// the transition counts being summed.
#[derive(Debug, Default)]
pub(crate) struct BandScratch {
    /// Row stride, margin and padded width the lattices were laid out for: no pass writes the
    /// margins, so they keep their fill between passes of the same layout.
    layout: (usize, usize, usize),
    am: Vec<f64>,
    ae: Vec<f64>,
    bm: Vec<f64>,
    be: Vec<f64>,
    em: Vec<f64>,
    ee: Vec<f64>,
    counts: Vec<f64>,
}

impl BandScratch {
    /// Bytes held by the buffers.
    pub(crate) fn heap_bytes(&self) -> usize {
        [&self.am, &self.ae, &self.bm, &self.be, &self.em, &self.ee, &self.counts]
            .iter()
            .map(|v| v.capacity() * 8)
            .sum()
    }
}

/// Whether this CPU runs the banded pass (AVX2 and FMA).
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

/// One sequence for [`forward_backward`]: its T x K log emissions, where the posteriors (T x K)
/// go, where its expected transition counts are added (K x K, if asked), and its scratch.
pub(crate) struct BandedSequence<'a> {
    pub logb: &'a [f64],
    pub gamma: &'a mut [f64],
    pub xi_sum: Option<&'a mut [f64]>,
    pub scratch: &'a mut BandScratch,
}

/// Forward-backward of up to two sequences of a banded chain (their recursions interleaved, which
/// hides the latency of each; the results are those of separate calls): writes each sequence's
/// posteriors, adds its transition counts and returns its log-likelihood (−∞ when impossible,
/// the posteriors then unset). `None` when the CPU has no AVX2 and FMA.
pub(crate) fn forward_backward<const N: usize>(
    start: &[f64],
    diag: &Diagonals,
    seqs: [BandedSequence<'_>; N],
) -> Option<[f64; N]> {
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: AVX2 and FMA are present (checked just above).
        return Some(unsafe { avx2::forward_backward(start, diag, seqs) });
    }
    let _ = (start, diag, seqs);
    None
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{BandScratch, BandedSequence, Diagonals, split_scalar};
    use std::arch::x86_64::*;

    /// 1.5 · 2^52: adding it to an integer-valued double below 2^51 in magnitude leaves the
    /// integer in the low mantissa bits.
    const SHIFTER: f64 = 6_755_399_441_055_744.0;

    /// Frames between renormalisations of the recursions' mantissas. A frame multiplies a
    /// mantissa by a transition mantissa in [1, 2) and an emission mantissa in [0.7, 1.42] and sums
    /// at most [`MAX_DIAGONALS`](super::MAX_DIAGONALS) terms, so from [1, 2) it stays within
    /// [0.7⁸, 2^29] until the next renormalisation: products of forward, backward, transition and
    /// emission values stay far inside the double range, and a term dropped by the alignment
    /// (more than 2^1022 below the largest exponent) is still negligible.
    const RENORMALISE: usize = 8;

    /// Four doubles of `v` from `i`, unchecked: every index of this module is within its row by
    /// construction (rows of `stride` values, a block of four at margin + b + o with b + 4 ≤
    /// width and |o| ≤ margin; diagonal and count arrays of width values per diagonal), which the
    /// bounds checks of slicing cost more than the arithmetic here to verify again. Debug builds
    /// check.
    ///
    /// # Safety
    /// AVX2 (inlined into a function compiled for it), and `i + 4 <= v.len()`.
    #[inline(always)]
    unsafe fn load(v: &[f64], i: usize) -> __m256d {
        debug_assert!(i + 4 <= v.len(), "load of {i}..{} from {} values", i + 4, v.len());
        // SAFETY: the caller guarantees four readable doubles from `i`; the load is unaligned.
        unsafe { _mm256_loadu_pd(v.as_ptr().add(i)) }
    }

    /// Stores four doubles into `v` from `i`, unchecked (see [`load`]).
    ///
    /// # Safety
    /// AVX2 (inlined into a function compiled for it), and `i + 4 <= v.len()`.
    #[inline(always)]
    unsafe fn store(v: &mut [f64], i: usize, x: __m256d) {
        debug_assert!(i + 4 <= v.len(), "store to {i}..{} of {} values", i + 4, v.len());
        // SAFETY: the caller guarantees four writable doubles from `i`; the store is unaligned.
        unsafe { _mm256_storeu_pd(v.as_mut_ptr().add(i), x) }
    }

    /// 2^d per lane for integer-valued d ≤ 1023 (−∞ allowed); 0 below −1022, where a term is
    /// far below half an ulp of the largest one it is added to, and 0 for NaN (−∞ − (−∞), a
    /// zero term aligned to a sum of zeros): `maxpd` returns its second operand when the first is
    /// NaN.
    ///
    /// # Safety
    /// AVX2 and FMA (inlined into a function compiled for them).
    #[inline(always)]
    unsafe fn pow2(d: __m256d) -> __m256d {
        // SAFETY: the caller runs with AVX2.
        unsafe {
            let d = _mm256_max_pd(d, _mm256_set1_pd(-1023.0));
            let biased = _mm256_add_pd(d, _mm256_set1_pd(SHIFTER + 1023.0));
            _mm256_castsi256_pd(_mm256_slli_epi64::<52>(_mm256_castpd_si256(biased)))
        }
    }

    /// `v · 2^e` renormalised to a mantissa in [1, 2) and an exponent; (0, −∞) where v = 0. v must
    /// be 0 or a positive normal double.
    ///
    /// # Safety
    /// AVX2 (inlined into a function compiled for it).
    #[inline(always)]
    unsafe fn normalise(v: __m256d, e: __m256d) -> (__m256d, __m256d) {
        // SAFETY: the caller runs with AVX2.
        unsafe {
            let bits = _mm256_castpd_si256(v);
            let biased = _mm256_or_si256(_mm256_srli_epi64::<52>(bits), _mm256_set1_epi64x(0x4330_0000_0000_0000));
            let shift = _mm256_sub_pd(_mm256_castsi256_pd(biased), _mm256_set1_pd(4_503_599_627_370_496.0 + 1023.0));
            let m = _mm256_castsi256_pd(_mm256_or_si256(
                _mm256_and_si256(bits, _mm256_set1_epi64x(0x000f_ffff_ffff_ffff)),
                _mm256_set1_epi64x(0x3ff0_0000_0000_0000),
            ));
            let zero = _mm256_cmp_pd::<_CMP_EQ_OQ>(v, _mm256_setzero_pd());
            (
                _mm256_andnot_pd(zero, m),
                _mm256_blendv_pd(_mm256_add_pd(e, shift), _mm256_set1_pd(f64::NEG_INFINITY), zero),
            )
        }
    }

    /// e^x per lane as (p, n) with e^x = p · 2^n, p in [0.7, 1.42] and n an integer: Cody-Waite
    /// reduction by ln 2 (exact for any |n| < 2^50 with fused multiply-adds) and the degree-13
    /// Taylor polynomial of e^r on |r| ≤ ln 2 / 2 (Estrin's scheme); (0, −∞) for x = −∞.
    ///
    /// # Safety
    /// AVX2 and FMA (inlined into a function compiled for them).
    #[inline(always)]
    pub(super) unsafe fn exp_split(x: __m256d) -> (__m256d, __m256d) {
        const LN2: f64 = std::f64::consts::LN_2;
        const LN2_LO: f64 = 2.319_046_813_846_299_6e-17; // ln 2 − LN2
        const C: [f64; 14] = crate::core::EXP_TAYLOR;
        // SAFETY: the caller runs with AVX2 and FMA.
        unsafe {
            let set = _mm256_set1_pd;
            let xc = _mm256_max_pd(_mm256_min_pd(x, set(1e15)), set(-1e15));
            let n = _mm256_sub_pd(_mm256_fmadd_pd(xc, set(std::f64::consts::LOG2_E), set(SHIFTER)), set(SHIFTER));
            let r = _mm256_fnmadd_pd(n, set(LN2_LO), _mm256_fnmadd_pd(n, set(LN2), xc));
            // (A closure would not be compiled with the caller's target features.)
            #[inline(always)]
            unsafe fn pair(r: __m256d, i: usize) -> __m256d {
                // SAFETY: inlined into a function compiled with AVX2 and FMA.
                unsafe { _mm256_fmadd_pd(_mm256_set1_pd(C[i + 1]), r, _mm256_set1_pd(C[i])) }
            }
            let r2 = _mm256_mul_pd(r, r);
            let r4 = _mm256_mul_pd(r2, r2);
            let r8 = _mm256_mul_pd(r4, r4);
            let s0 = _mm256_fmadd_pd(pair(r, 2), r2, pair(r, 0));
            let s1 = _mm256_fmadd_pd(pair(r, 6), r2, pair(r, 4));
            let s2 = _mm256_fmadd_pd(pair(r, 10), r2, pair(r, 8));
            let u0 = _mm256_fmadd_pd(s1, r4, s0);
            let u1 = _mm256_fmadd_pd(pair(r, 12), r4, s2);
            let p = _mm256_fmadd_pd(u1, r8, u0);
            let possible = _mm256_cmp_pd::<_CMP_GT_OQ>(x, set(f64::NEG_INFINITY));
            (_mm256_and_pd(p, possible), _mm256_blendv_pd(set(f64::NEG_INFINITY), n, possible))
        }
    }

    /// Σ_d (m_d · 2^{e_d}) over terms given as mantissas and exponents, as (S, E) with S > 0 the
    /// sum relative to the largest exponent E (S = 0, E = −∞ when every term is zero: a zero is
    /// always mantissa 0 with exponent −∞).
    ///
    /// # Safety
    /// AVX2 and FMA (inlined into a function compiled for them).
    #[inline(always)]
    unsafe fn sum_terms<const N: usize>(m: [__m256d; N], e: [__m256d; N]) -> (__m256d, __m256d) {
        // SAFETY: the caller runs with AVX2 and FMA.
        unsafe {
            let mut top = e[0];
            for x in &e[1..] {
                top = _mm256_max_pd(top, *x);
            }
            let mut s = _mm256_mul_pd(m[0], pow2(_mm256_sub_pd(e[0], top)));
            for d in 1..N {
                s = _mm256_fmadd_pd(m[d], pow2(_mm256_sub_pd(e[d], top)), s);
            }
            (s, top)
        }
    }

    /// The sum over a block of four states of their diagonal neighbours' terms, as (S, E) of
    /// [`sum_terms`]: forward (`BACK` false), state j gathers α(j − o) a_{j−o,j} from the row at
    /// `row`; backward, state i gathers a_{i,i+o} b(i + o) β(i + o), `emit` holding b. The
    /// number of diagonals is a constant, so the terms stay in registers. No closures here: they
    /// would not be compiled with the caller's target features.
    ///
    /// # Safety
    /// AVX2 and FMA (inlined into a function compiled for them).
    #[inline(always)]
    unsafe fn gather<const BACK: bool, const ND: usize>(
        diag: &Diagonals,
        offsets: &[isize; ND],
        vm: &[f64],
        ve: &[f64],
        emit: Option<(&[f64], &[f64])>,
        row: usize,
        b: usize,
    ) -> (__m256d, __m256d) {
        let w = diag.width;
        // SAFETY: the caller runs with AVX2.
        let mut m = [unsafe { _mm256_setzero_pd() }; ND];
        let mut e = m;
        // SAFETY: the caller runs with AVX2 and FMA.
        unsafe {
            for d in 0..ND {
                let o = offsets[d];
                let at = (row as isize + b as isize + if BACK { o } else { -o }) as usize;
                let (lm, le) = if BACK { (&diag.from_m, &diag.from_e) } else { (&diag.into_m, &diag.into_e) };
                let (mut tm, mut te) = (
                    _mm256_mul_pd(load(vm, at), load(lm, d * w + b)),
                    _mm256_add_pd(load(ve, at), load(le, d * w + b)),
                );
                if let Some((em, ee)) = emit {
                    tm = _mm256_mul_pd(tm, load(em, at));
                    te = _mm256_add_pd(te, load(ee, at));
                }
                m[d] = tm;
                e[d] = te;
            }
            sum_terms(m, e)
        }
    }

    /// `a[i..i + 4] + b[i..i + 4]`.
    ///
    /// # Safety
    /// AVX2 (inlined into a function compiled for it).
    #[inline(always)]
    unsafe fn add4(a: &[f64], b: &[f64], i: usize) -> __m256d {
        // SAFETY: the caller runs with AVX2.
        unsafe { _mm256_add_pd(load(a, i), load(b, i)) }
    }

    /// The sum of four lanes, (0 + 2) + (1 + 3).
    ///
    /// # Safety
    /// AVX2 (inlined into a function compiled for it).
    #[inline(always)]
    unsafe fn horizontal_sum(v: __m256d) -> f64 {
        // SAFETY: the caller runs with AVX2.
        unsafe {
            let m = _mm_add_pd(_mm256_castpd256_pd128(v), _mm256_extractf128_pd::<1>(v));
            _mm_cvtsd_f64(_mm_add_sd(m, _mm_unpackhi_pd(m, m)))
        }
    }

    /// One sequence's pass in progress.
    struct Run<'a, 'b, const ND: usize> {
        diag: &'a Diagonals,
        offsets: [isize; ND],
        t_len: usize,
        seq: BandedSequence<'b>,
    }

    impl<const ND: usize> Run<'_, '_, ND> {
        /// Sizes the lattices, splits the emission densities and the start probabilities and sets
        /// the first forward row and the last backward row.
        ///
        /// # Safety
        /// AVX2 and FMA (inlined into a function compiled for them).
        #[inline(always)]
        unsafe fn begin(&mut self, start: &[f64]) {
            let diag = self.diag;
            let (k, w, st, margin) = (diag.k, diag.width, diag.stride(), diag.margin);
            let t_len = self.t_len;
            let BandScratch { layout, am, ae, bm, be, em, ee, counts } = &mut *self.seq.scratch;
            // Only what no step writes is set here: the margins (the neighbours beyond the first
            // and last state), which keep their fill from earlier passes of the same layout, and
            // the padding states of the first forward and the last backward row. The passes write
            // every other value before reading it.
            let fresh = *layout != (st, margin, w);
            *layout = (st, margin, w);
            let last = (t_len - 1) * st;
            for (v, fill) in [
                (am, 0.0),
                (bm, 0.0),
                (em, 0.0),
                (ae, f64::NEG_INFINITY),
                (be, f64::NEG_INFINITY),
                (ee, f64::NEG_INFINITY),
            ] {
                if fresh {
                    v.clear();
                }
                if v.len() < t_len * st {
                    v.resize(t_len * st, fill);
                }
                v[margin + k..margin + w].fill(fill);
                v[last + margin + k..last + margin + w].fill(fill);
            }
            counts.clear();
            counts.resize(diag.offsets.len() * w, 0.0);
            let logb = self.seq.logb;
            let scratch = &mut *self.seq.scratch;
            let mut row = [f64::NEG_INFINITY; 4];
            for t in 0..t_len {
                for b in (0..w / 4).map(|i| 4 * i) {
                    // SAFETY: the caller runs with AVX2 and FMA; whole blocks are read in place
                    // (b + 4 ≤ k), the last partial one through a copy padded with −∞.
                    unsafe {
                        let x = if b + 4 <= k {
                            load(logb, t * k + b)
                        } else {
                            let n = k - b;
                            row[..n].copy_from_slice(&logb[t * k + b..t * k + b + n]);
                            row[n..].fill(f64::NEG_INFINITY);
                            load(&row, 0)
                        };
                        let (p, e) = exp_split(x);
                        store(&mut scratch.em, t * st + margin + b, p);
                        store(&mut scratch.ee, t * st + margin + b, e);
                    }
                }
            }
            for j in 0..k {
                let (sm, se) = split_scalar(start[j].max(0.0));
                let at = margin + j;
                let (m, e) = split_scalar(sm * scratch.em[at]);
                scratch.am[at] = m;
                scratch.ae[at] = e + se + scratch.ee[at];
                let end = (t_len - 1) * st + at;
                scratch.bm[end] = 1.0;
                scratch.be[end] = 0.0;
            }
        }

        /// Forward frame t (1 ≤ t < T): α_t(j) = Σ_o α_{t−1}(j − o) a_{j−o, j} · b_t(j).
        ///
        /// # Safety
        /// AVX2 and FMA (inlined into a function compiled for them).
        #[inline(always)]
        unsafe fn forward(&mut self, t: usize) {
            let diag = self.diag;
            let (w, st, margin) = (diag.width, diag.stride(), diag.margin);
            let s = &mut *self.seq.scratch;
            let prev = (t - 1) * st + margin;
            for b in (0..w / 4).map(|i| 4 * i) {
                // SAFETY: the caller runs with AVX2 and FMA.
                unsafe {
                    let (sum, top) = gather::<false, ND>(diag, &self.offsets, &s.am, &s.ae, None, prev, b);
                    let at = t * st + margin + b;
                    let v = _mm256_mul_pd(sum, load(&s.em, at));
                    let e = _mm256_add_pd(top, load(&s.ee, at));
                    let (m, e) = if t.is_multiple_of(RENORMALISE) { normalise(v, e) } else { (v, e) };
                    store(&mut s.am, at, m);
                    store(&mut s.ae, at, e);
                }
            }
        }

        /// Backward frame t (0 ≤ t < T − 1): β_t(i) = Σ_o a_{i, i+o} b_{t+1}(i + o) β_{t+1}(i + o).
        ///
        /// # Safety
        /// AVX2 and FMA (inlined into a function compiled for them).
        #[inline(always)]
        unsafe fn backward(&mut self, t: usize) {
            let diag = self.diag;
            let (w, st, margin) = (diag.width, diag.stride(), diag.margin);
            let s = &mut *self.seq.scratch;
            let next = (t + 1) * st + margin;
            for b in (0..w / 4).map(|i| 4 * i) {
                // SAFETY: the caller runs with AVX2 and FMA.
                unsafe {
                    let (sum, top) =
                        gather::<true, ND>(diag, &self.offsets, &s.bm, &s.be, Some((&s.em, &s.ee)), next, b);
                    let (m, e) = if t.is_multiple_of(RENORMALISE) { normalise(sum, top) } else { (sum, top) };
                    let at = t * st + margin + b;
                    store(&mut s.bm, at, m);
                    store(&mut s.be, at, e);
                }
            }
        }

        /// The log-likelihood, then the posteriors and the transition counts.
        ///
        /// # Safety
        /// AVX2 and FMA (inlined into a function compiled for them).
        #[inline(always)]
        unsafe fn finish(self) -> f64 {
            let diag = self.diag;
            let (k, w, st, margin) = (diag.k, diag.width, diag.stride(), diag.margin);
            let t_len = self.t_len;
            let BandedSequence { gamma, xi_sum, scratch: s, .. } = self.seq;
            // P(O) = Σ_j α_{T−1}(j) = p_m · 2^p_e.
            let last = (t_len - 1) * st + margin;
            let p_e = s.ae[last..last + k].iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
            if p_e == f64::NEG_INFINITY {
                return f64::NEG_INFINITY;
            }
            let p_m: f64 = (0..k).map(|j| s.am[last + j] * (s.ae[last + j] - p_e).exp2()).sum();
            let ll = p_m.ln() + p_e * std::f64::consts::LN_2;
            // Posteriors: α β per frame relative to P(O) (Σ_j α_t(j) β_t(j) = P(O) in every
            // frame, so no term of weight can underflow), normalised.
            let mut g = [0.0f64; 4];
            // SAFETY: the caller runs with AVX2.
            let top = unsafe { _mm256_set1_pd(p_e) };
            for t in 0..t_len {
                let at = t * st + margin;
                let out = &mut gamma[t * k..(t + 1) * k];
                // SAFETY: the caller runs with AVX2 and FMA.
                let total = unsafe {
                    let mut total = _mm256_setzero_pd();
                    for b in (0..w / 4).map(|i| 4 * i) {
                        let m = _mm256_mul_pd(load(&s.am, at + b), load(&s.bm, at + b));
                        let v = _mm256_mul_pd(m, pow2(_mm256_sub_pd(add4(&s.ae, &s.be, at + b), top)));
                        total = _mm256_add_pd(total, v);
                        if b + 4 <= k {
                            store(out, b, v);
                        } else {
                            store(&mut g, 0, v);
                            out[b..].copy_from_slice(&g[..k - b]);
                        }
                    }
                    horizontal_sum(total)
                };
                if total > 0.0 {
                    let inv = 1.0 / total;
                    for v in out.iter_mut() {
                        *v *= inv;
                    }
                }
            }
            // Transition counts: α_t(i) a_{i,i+o} b_{t+1}(i+o) β_{t+1}(i+o) / P(O), summed over t in
            // frame order per transition.
            if let Some(xi) = xi_sum {
                // SAFETY: the caller runs with AVX2.
                let inv_p = unsafe { _mm256_set1_pd(1.0 / p_m) };
                // Each (diagonal, block) sums over the frames in a register (in frame order).
                for d in 0..ND {
                    let o = self.offsets[d];
                    for b in (0..w / 4).map(|i| 4 * i) {
                        // SAFETY: the caller runs with AVX2 and FMA.
                        unsafe {
                            let (am_d, ae_d) = (load(&diag.from_m, d * w + b), load(&diag.from_e, d * w + b));
                            let mut acc = load(&s.counts, d * w + b);
                            for t in 0..t_len.saturating_sub(1) {
                                let at = t * st + margin + b;
                                let nb = ((t + 1) * st + margin + b) as isize + o;
                                let nb = nb as usize;
                                let m = _mm256_mul_pd(
                                    _mm256_mul_pd(load(&s.am, at), am_d),
                                    _mm256_mul_pd(load(&s.em, nb), load(&s.bm, nb)),
                                );
                                let e = _mm256_add_pd(
                                    _mm256_add_pd(load(&s.ae, at), ae_d),
                                    _mm256_add_pd(load(&s.ee, nb), load(&s.be, nb)),
                                );
                                let x = _mm256_mul_pd(_mm256_mul_pd(m, inv_p), pow2(_mm256_sub_pd(e, top)));
                                acc = _mm256_add_pd(acc, x);
                            }
                            store(&mut s.counts, d * w + b, acc);
                        }
                    }
                }
                for (d, &o) in diag.offsets.iter().enumerate() {
                    for i in 0..k {
                        let j = i as isize + o;
                        if diag.from_m[d * w + i] > 0.0 && (0..k as isize).contains(&j) {
                            xi[i * k + j as usize] += s.counts[d * w + i];
                        }
                    }
                }
            }
            ll
        }
    }

    /// See [`super::forward_backward`].
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn forward_backward<const N: usize>(
        start: &[f64],
        diag: &Diagonals,
        seqs: [BandedSequence<'_>; N],
    ) -> [f64; N] {
        match diag.offsets.len() {
            1 => forward_backward_with::<N, 1>(start, diag, seqs),
            2 => forward_backward_with::<N, 2>(start, diag, seqs),
            3 => forward_backward_with::<N, 3>(start, diag, seqs),
            _ => forward_backward_with::<N, 4>(start, diag, seqs),
        }
    }

    /// [`forward_backward`] for chains of `ND` diagonals.
    #[target_feature(enable = "avx2,fma")]
    fn forward_backward_with<const N: usize, const ND: usize>(
        start: &[f64],
        diag: &Diagonals,
        seqs: [BandedSequence<'_>; N],
    ) -> [f64; N] {
        let k = diag.k;
        let mut offsets = [0; ND];
        offsets.copy_from_slice(&diag.offsets[..ND]);
        let mut runs = seqs.map(|seq| Run { diag, offsets, t_len: seq.logb.len() / k, seq });
        let longest = runs.iter().map(|r| r.t_len).max().unwrap_or(0);
        for run in runs.iter_mut() {
            // SAFETY (here and below): this function runs with AVX2 and FMA.
            unsafe { run.begin(start) };
        }
        // Forward frame t and backward frame T − 1 − t of every sequence in one step: independent
        // recursions, so each one's latency hides behind the others'.
        for t in 1..longest {
            for run in runs.iter_mut() {
                if t < run.t_len {
                    let tb = run.t_len - 1 - t;
                    unsafe {
                        run.forward(t);
                        run.backward(tb);
                    }
                }
            }
        }
        let mut out = [0.0; N];
        for (ll, run) in out.iter_mut().zip(runs) {
            *ll = unsafe { run.finish() };
        }
        out
    }

    #[cfg(test)]
    mod tests {
        use super::*;
        use rand::{Rng, SeedableRng};
        use rand_chacha::ChaCha8Rng;

        fn have_avx2() -> bool {
            std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        }

        /// (p, n) of every value (requires AVX2 and FMA).
        fn splits(xs: &[f64]) -> Vec<(f64, f64)> {
            #[target_feature(enable = "avx2,fma")]
            fn run(xs: &[f64]) -> Vec<(f64, f64)> {
                let mut out = Vec::new();
                for c in xs.chunks(4) {
                    let mut v = [0.0; 4];
                    v[..c.len()].copy_from_slice(c);
                    let (mut p, mut n) = ([0.0; 4], [0.0; 4]);
                    // SAFETY: this function runs with AVX2 and FMA.
                    unsafe {
                        let (a, b) = exp_split(load(&v, 0));
                        store(&mut p, 0, a);
                        store(&mut n, 0, b);
                    }
                    out.extend(p.iter().zip(&n).take(c.len()).map(|(&a, &b)| (a, b)));
                }
                out
            }
            // SAFETY: the callers check for AVX2 and FMA.
            unsafe { run(xs) }
        }

        #[test]
        fn exponential_split_is_within_two_ulp_and_exact_far_out() {
            if !have_avx2() {
                return;
            }
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let mut xs: Vec<f64> = (0..20_000).map(|_| rng.random_range(-700.0..700.0)).collect();
            xs.extend([0.0, -0.0, 1.0, -1.0, 700.0, -700.0, 1e-300]);
            for (&x, &(p, n)) in xs.iter().zip(&splits(&xs)) {
                let (want, got) = (x.exp(), p * n.exp2());
                let ulp = (want.to_bits() as i64 - got.to_bits() as i64).abs();
                assert!(ulp <= 2 && n.fract() == 0.0, "exp({x}) = {p} 2^{n}, libm {want}");
            }
            // Far outside the double range (log densities of many narrow dimensions): ln p + n ln 2
            // must give x back to rounding.
            let far: Vec<f64> = (0..2000).map(|_| rng.random_range(-1e7..1e7)).collect();
            for (&x, &(p, n)) in far.iter().zip(&splits(&far)) {
                let back = p.ln() + n * std::f64::consts::LN_2;
                assert!((0.7..1.42).contains(&p) && (back - x).abs() <= 4e-16 * x.abs().max(1.0), "{x}: {p} 2^{n}");
            }
            let none = splits(&[f64::NEG_INFINITY]);
            assert_eq!(none[0], (0.0, f64::NEG_INFINITY));
        }

        #[test]
        fn scalar_split_is_exact_down_to_subnormals() {
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let mut xs: Vec<f64> = (0..5000).map(|_| rng.random_range(-1074.0..1023.0f64).exp2()).collect();
            xs.extend([1.0, 2.0, 0.5, 1.0 - f64::EPSILON, f64::MAX, f64::MIN_POSITIVE, 5e-324, 3e-310]);
            for &x in &xs {
                let (m, e) = split_scalar(x);
                assert!((1.0..2.0).contains(&m) && e.fract() == 0.0, "{x}: {m} 2^{e}");
                // m · 2^e rebuilt in two steps so that no intermediate leaves the double range.
                assert_eq!(m * (e / 2.0).floor().exp2() * (e - (e / 2.0).floor()).exp2(), x, "{x}: {m} 2^{e}");
            }
            assert_eq!(split_scalar(0.0), (0.0, f64::NEG_INFINITY));
        }
    }
}
