//! AVX2 versions of the scaled recursions' fixed-width frame steps
//! ([`ScaledForward::step_fixed`], [`ScaledBackward::step_fixed`]), written with intrinsics.
//!
//! The portable steps leave the vectorisation to the compiler, which for some widths and some
//! surrounding code splits the mixing sums' accumulators into single lanes, reassembled at every
//! row: with the carried row ([`Carry`]) added to the portable step, the backward pass of case A
//! of issue 3 (10 states, ergodic) went from about 41 to 70-95 ns per frame. Here every row is
//! whole vectors, and the mixed row's values are broadcast from memory (a permute per value from
//! a register cost 40-60 % more per frame on the AMD EPYC these benchmarks run on). The
//! operations and their order are those of the portable steps (products and sums apart, no fused
//! multiply-add; the same chains of accumulators, the same pairwise sums), so both give the same
//! results bit for bit (`avx2_recursions_equal_the_portable_ones`).

// Every function here is unsafe because it needs AVX2 (they are inlined into the callers that
// check for it, with the intrinsics); the other conditions of each are stated where they apply.
#![allow(unsafe_op_in_unsafe_fn)]

use std::arch::x86_64::*;

use super::{
    Carry, LOST, MIX_OVER_CARRY, MIX_SCALE, MIX_UNSCALE, SAFE_SUM, ScaledBackward, ScaledForward, carried,
    min_reachable, padded_width,
};

/// Vectors of four doubles in the widest padded row (32 states).
const MAX_VECTORS: usize = 8;

/// A padded row as vectors (the first S / 4 are used).
type Row = [__m256d; MAX_VECTORS];

/// The S values at `p` as vectors.
///
/// # Safety
/// `p` must point to S readable values.
#[inline(always)]
unsafe fn load<const S: usize>(p: *const f64) -> Row {
    let mut row = [_mm256_setzero_pd(); MAX_VECTORS];
    for (v, r) in row.iter_mut().enumerate().take(S / 4) {
        // SAFETY: the caller's guarantee.
        *r = unsafe { _mm256_loadu_pd(p.add(4 * v)) };
    }
    row
}

/// Stores the S values of `row` at `p`.
///
/// # Safety
/// `p` must point to S writable values.
#[inline(always)]
unsafe fn store<const S: usize>(row: &Row, p: *mut f64) {
    for (v, r) in row.iter().enumerate().take(S / 4) {
        // SAFETY: the caller's guarantee.
        unsafe { _mm256_storeu_pd(p.add(4 * v), *r) };
    }
}

/// `Σ_i x_i · m[i, :]` over the first k rows of a row-padded matrix of stride S, as
/// [`super::mix_fixed`]: rows i mod C apart in C chains of accumulators (C as there), then summed
/// pairwise.
///
/// # Safety
/// AVX2 must be present, and `x` point to k readable values (k ≤ S and the matrix's size are
/// checked).
#[inline(always)]
unsafe fn mix<const S: usize>(x: *const f64, m: &[f64], k: usize) -> Row {
    let chains = if S <= 8 {
        4
    } else if S <= 16 {
        2
    } else {
        1
    };
    assert!(k <= S && m.len() >= k * S);
    let mut acc = [[_mm256_setzero_pd(); MAX_VECTORS]; 4];
    let mut i = 0;
    while i + chains <= k {
        for (l, a) in acc.iter_mut().enumerate().take(chains) {
            // SAFETY: i + l < k (the caller's guarantee covers it).
            unsafe { add_row::<S>(a, x, m, i + l) };
        }
        i += chains;
    }
    for (l, a) in acc.iter_mut().enumerate().take(k - i) {
        // SAFETY: as above.
        unsafe { add_row::<S>(a, x, m, i + l) };
    }
    let mut sum = acc[0];
    for v in 0..S / 4 {
        sum[v] = match chains {
            4 => _mm256_add_pd(_mm256_add_pd(acc[0][v], acc[2][v]), _mm256_add_pd(acc[1][v], acc[3][v])),
            2 => _mm256_add_pd(acc[0][v], acc[1][v]),
            _ => acc[0][v],
        };
    }
    sum
}

/// Adds `x[i] · m[i, :]` to `acc` (the matrix of stride S).
///
/// # Safety
/// AVX2 must be present; `x[i]` must be readable and `m` hold row i.
#[inline(always)]
unsafe fn add_row<const S: usize>(acc: &mut Row, x: *const f64, m: &[f64], i: usize) {
    // SAFETY: the caller's guarantee.
    unsafe {
        let (xi, r) = (_mm256_broadcast_sd(&*x.add(i)), m.as_ptr().add(i * S));
        for (v, a) in acc.iter_mut().enumerate().take(S / 4) {
            *a = _mm256_add_pd(*a, _mm256_mul_pd(xi, _mm256_loadu_pd(r.add(4 * v))));
        }
    }
}

/// `row` times `factor`, lane by lane.
#[inline(always)]
unsafe fn scale<const S: usize>(row: &mut Row, factor: f64) {
    let f = _mm256_set1_pd(factor);
    for r in row.iter_mut().take(S / 4) {
        *r = _mm256_mul_pd(*r, f);
    }
}

/// Lane-wise product of two rows.
#[inline(always)]
unsafe fn product<const S: usize>(a: &Row, b: &Row) -> Row {
    let mut out = [_mm256_setzero_pd(); MAX_VECTORS];
    for v in 0..S / 4 {
        out[v] = _mm256_mul_pd(a[v], b[v]);
    }
    out
}

/// Lanes 0 and 2, and 1 and 3, of a vector side by side.
#[inline(always)]
unsafe fn halves(v: __m256d) -> (__m128d, __m128d) {
    (_mm256_extractf128_pd::<1>(v), _mm256_castpd256_pd128(v))
}

/// [`super::tree_sum`]: the vectors summed in order, then `(l0 + l2) + (l1 + l3)`.
#[inline(always)]
unsafe fn tree_sum<const S: usize>(row: &Row) -> f64 {
    let mut lanes = row[0];
    for r in row.iter().take(S / 4).skip(1) {
        lanes = _mm256_add_pd(lanes, *r);
    }
    let (hi, lo) = halves(lanes);
    let s = _mm_add_pd(lo, hi);
    _mm_cvtsd_f64(_mm_add_sd(s, _mm_unpackhi_pd(s, s)))
}

/// [`super::lane_min`]: the smallest of the K values (`pad` from
/// [`super::ChainAdjacency::pad_inf`] hides the padding).
#[inline(always)]
unsafe fn lane_min<const S: usize>(row: &Row, pad: &[f64]) -> f64 {
    assert!(pad.len() >= S);
    // SAFETY: `pad` holds S values (checked above).
    let pad = unsafe { load::<S>(pad.as_ptr()) };
    let mut lanes = _mm256_set1_pd(f64::INFINITY);
    for v in 0..S / 4 {
        // (min(a, b) is `a < b ? a : b`, as the portable fold.)
        lanes = _mm256_min_pd(_mm256_add_pd(row[v], pad[v]), lanes);
    }
    let (hi, lo) = halves(lanes);
    let pairs = _mm_min_pd(hi, lo);
    _mm_cvtsd_f64(_mm_min_sd(_mm_unpackhi_pd(pairs, pairs), pairs))
}

/// [`super::lane_max`]: the largest of S non-negative values (at least 0).
#[inline(always)]
unsafe fn lane_max<const S: usize>(row: &Row) -> f64 {
    let mut lanes = _mm256_setzero_pd();
    for r in row.iter().take(S / 4) {
        lanes = _mm256_max_pd(*r, lanes);
    }
    let (hi, lo) = halves(lanes);
    let pairs = _mm_max_pd(hi, lo);
    _mm_cvtsd_f64(_mm_max_sd(_mm_unpackhi_pd(pairs, pairs), pairs))
}

/// Writes `row · inv` to `out`, values below [`LOST`] flushed to zero; whether a nonzero value was
/// flushed.
#[inline(always)]
unsafe fn normalise_into<const S: usize>(row: &Row, inv: f64, out: &mut [f64]) -> bool {
    assert!(out.len() >= S);
    let (inv, lost, zero) = (_mm256_set1_pd(inv), _mm256_set1_pd(LOST), _mm256_setzero_pd());
    let mut flushed = zero;
    for v in 0..S / 4 {
        let x = _mm256_mul_pd(row[v], inv);
        let small = _mm256_cmp_pd::<_CMP_LT_OQ>(x, lost);
        // SAFETY: `out` holds S values (checked above).
        unsafe { _mm256_storeu_pd(out.as_mut_ptr().add(4 * v), _mm256_andnot_pd(small, x)) };
        flushed = _mm256_or_pd(flushed, _mm256_and_pd(small, _mm256_cmp_pd::<_CMP_NEQ_UQ>(x, zero)));
    }
    _mm256_movemask_pd(flushed) != 0
}

/// Keeps `row` (normaliser `sum`, its inverse `inv`) in `carry`, as [`Carry::keep`].
#[inline(always)]
unsafe fn keep<const S: usize>(carry: &mut Carry<S>, row: &Row, sum: f64, inv: f64, flushed: bool) {
    // SAFETY: the carried row holds S values.
    unsafe { store::<S>(row, carry.row.as_mut_ptr()) };
    carry.factor = inv * MIX_OVER_CARRY;
    carry.valid = carried(sum, flushed);
}

/// [`ScaledForward::step_fixed`] on AVX2.
#[inline(always)]
pub(super) unsafe fn forward_step<const S: usize>(fwd: &mut ScaledForward, t: usize, carry: &mut Carry<S>) -> bool {
    let chain = fwd.chain;
    let k = chain.k;
    const { assert!(S.is_multiple_of(4) && S / 4 <= MAX_VECTORS) };
    debug_assert!(S == fwd.stride && S == padded_width(k));
    // Mixing sums times MIX_SCALE (see `ScaledForward::step`).
    let pred = if t == 0 {
        let mut p = [0.0f64; S];
        for (c, v) in p.iter_mut().enumerate().take(k) {
            *v = chain.start_prob[c] * MIX_SCALE;
        }
        // SAFETY: `p` holds S values.
        unsafe { load::<S>(p.as_ptr()) }
    } else if carry.valid {
        // SAFETY: the carried row holds S values (`mix` checks k ≤ S).
        let mut p = unsafe { mix::<S>(carry.row.as_ptr(), &chain.adj().trans_carry_pad, k) };
        scale::<S>(&mut p, carry.factor);
        p
    } else {
        // SAFETY: as in `ScaledForward::step`; the row holds S values (`mix` checks k ≤ S).
        let prev = unsafe { fwd.alpha.get((t - 1) * S..t * S) };
        unsafe { mix::<S>(prev.as_ptr(), &chain.adj().trans_pad, k) }
    };
    assert!(fwd.emit.len() >= (t + 1) * S);
    // SAFETY: the emission row holds S values (checked above).
    let e = unsafe { load::<S>(fwd.emit.as_ptr().add(t * S)) };
    let prod = product::<S>(&e, &pred);
    let scaled_sum = tree_sum::<S>(&prod);
    let sum = scaled_sum * MIX_UNSCALE;
    if sum.is_nan() || sum <= SAFE_SUM {
        carry.valid = false;
        return fwd.step(t);
    }
    if t > 0 {
        fwd.reach.step(chain);
    }
    let fed = if fwd.reach.all {
        lane_min::<S>(&pred, &chain.adj().pad_inf)
    } else {
        let mut p = [0.0f64; S];
        // SAFETY: `p` holds S values.
        unsafe { store::<S>(&pred, p.as_mut_ptr()) };
        min_reachable(&p[..k], &fwd.reach)
    };
    let fed_min = fed * MIX_UNSCALE;
    let inv = 1.0 / scaled_sum;
    // SAFETY: as in `ScaledForward::step`.
    let a_row = unsafe { fwd.alpha.get_mut(t * S..(t + 1) * S) };
    let flushed = normalise_into::<S>(&prod, inv, a_row);
    keep::<S>(carry, &prod, scaled_sum, inv, flushed);
    fwd.finish(t, sum, fed_min)
}

/// [`ScaledBackward::step_fixed`] on AVX2.
#[inline(always)]
pub(super) unsafe fn backward_step<const S: usize>(
    bwd: &mut ScaledBackward,
    t: usize,
    t_len: usize,
    carry: &mut Carry<S>,
) {
    if t + 1 == t_len {
        carry.valid = false;
        return bwd.step(t, t_len);
    }
    let chain = bwd.chain;
    let k = chain.k;
    const { assert!(S.is_multiple_of(4) && S / 4 <= MAX_VECTORS) };
    debug_assert!(S == bwd.stride && S == padded_width(k));
    assert!(bwd.emit.len() >= (t + 2) * S);
    // SAFETY: the emission row holds S values (checked above).
    let e = unsafe { load::<S>(bwd.emit.as_ptr().add((t + 1) * S)) };
    let next = if carry.valid {
        carry.row.as_ptr()
    } else {
        // SAFETY: as in `ScaledBackward::step`.
        unsafe { bwd.beta.get((t + 1) * S..(t + 2) * S) }.as_ptr()
    };
    // SAFETY: both rows hold S values.
    let w = product::<S>(&e, &unsafe { load::<S>(next) });
    let mut w_row = [0.0f64; S];
    // SAFETY: `w_row` holds S values.
    unsafe { store::<S>(&w, w_row.as_mut_ptr()) };
    // (Sums times MIX_SCALE, see `ScaledBackward::step`.)
    let u = if carry.valid {
        // SAFETY: `w_row` holds S values (`mix` checks k ≤ S).
        let mut u = unsafe { mix::<S>(w_row.as_ptr(), &chain.adj().trans_t_carry_pad, k) };
        scale::<S>(&mut u, carry.factor);
        u
    } else {
        // SAFETY: as above.
        unsafe { mix::<S>(w_row.as_ptr(), &chain.adj().trans_t_pad, k) }
    };
    let e_max = lane_max::<S>(&e);
    let u_min = lane_min::<S>(&u, &chain.adj().pad_inf) * MIX_UNSCALE;
    bwd.error += k as f64 * LOST * e_max / u_min;
    let norm = tree_sum::<S>(&u);
    let inv = if norm > 0.0 { 1.0 / norm } else { 0.0 };
    // SAFETY: as in `ScaledBackward::step`.
    let b_row = unsafe { bwd.beta.get_mut(t * S..(t + 1) * S) };
    let flushed = normalise_into::<S>(&u, inv, b_row);
    keep::<S>(carry, &u, norm, inv, flushed);
    // SAFETY: as in `ScaledBackward::step`.
    unsafe { bwd.beta_norm.set(t, norm * MIX_UNSCALE) };
}
