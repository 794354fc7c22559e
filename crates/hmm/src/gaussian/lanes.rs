//! The diagonal model's two products over the data, with frames in vector lanes.
//!
//! Training reads the data twice per iteration: the log emissions `x̃ · (W₂ ⊙ x̃ + W₁) + κ` of every
//! frame and state, and the statistics `Σ_t γ_t(s) x̃_t²` and `Σ_t γ_t(s) x̃_t`. Written as matrix
//! products (`[x̃², x̃] · W` and `Γᵀ [x̃², x̃]`), both read a prepared copy twice the data's size, and
//! a general product kernel pads K states to its tile (12 rows for K = 10). Here the centred data
//! is stored in groups of [`LANES`] frames, channel-major within a group (`z[g][d][lane]`, the last
//! group padded with zeros), so that one vector holds one channel of four frames: the squares are
//! made in registers (the copy is the data's size), no lane is padding but in the last group, and
//! both kernels use whole vectors. The emissions keep up to [`TILE`] states' sums of two vectors
//! of frames in registers, channel by channel; the statistics keep up to [`TILE`] states' sums for
//! one channel over a sub-block of frames whose posteriors were transposed into state-major rows.
//! On case A of issue 3 (12 000 frames, 43 channels, 10 states) one thread took 448-461 against
//! 607-951 µs for faer's product of the emissions, and 567-607 against 646-1 070 µs for the
//! statistics (best of 200, in a scratch crate, on the 2-core AMD EPYC these benchmarks run on;
//! `benches/README.md`, eighteenth session).
//!
//! The same code runs on AVX2 with fused multiply-adds where the CPU has them, and on plain
//! arrays of four otherwise (a multiply and an add: the results then differ in the last bits).
//! The sums' order is fixed by the data's length alone, never by the number of threads.

// The vector helpers are unsafe only because of their raw pointers (and, for AVX2, the CPU
// features that their callers check); each states what it needs.
#![allow(unsafe_op_in_unsafe_fn)]

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Frames per group of the prepared layout: two vectors of four.
pub(crate) const LANES: usize = 8;
/// States whose sums one pass over a group (emissions) or a sub-block (statistics) keeps in
/// registers: 2 x 5 accumulators, the data and its square, and a broadcast fit the sixteen.
const TILE: usize = 5;
/// Frames per sub-block of the statistics: its transposed posteriors (K x 256 values) and its
/// data stay in the level-2 cache while every state tile and channel passes over them. Whole
/// groups, so that each sub-block starts on one.
const SUB_FRAMES: usize = 256;
const _: () = assert!(SUB_FRAMES.is_multiple_of(LANES));

/// Prepared values for `frames` frames of `dim` channels: whole groups.
pub(crate) fn prepared_len(frames: usize, dim: usize) -> usize {
    frames.div_ceil(LANES) * LANES * dim
}

/// Centres the frames of `x` (rows of `dim`) on `center` into the first [`prepared_len`] values
/// of `z`, in the grouped layout (the padding frames are zero). Scoring and decoding prepare
/// every block they read, so this is on their path: with AVX2, whole groups are transposed four
/// frames by four channels in registers.
pub(crate) fn prepare(x: &[f64], center: &[f64], dim: usize, z: &mut [f64]) {
    let frames = x.len() / dim;
    let groups = frames.div_ceil(LANES);
    assert!(z.len() >= groups * LANES * dim && center.len() >= dim);
    #[cfg(target_arch = "x86_64")]
    if avx2() {
        let whole = frames / LANES;
        // SAFETY: AVX2 is present (checked just above); the sizes were checked.
        unsafe { prepare_groups_avx2(x, center, dim, z, whole) };
        // (A partial last group value by value.)
        return prepare_groups(x, center, dim, z, whole, groups);
    }
    prepare_groups(x, center, dim, z, 0, groups);
}

/// Groups `g0..g1` of [`prepare`], value by value (the last one may be partial: its padding
/// frames are zero).
fn prepare_groups(x: &[f64], center: &[f64], dim: usize, z: &mut [f64], g0: usize, g1: usize) {
    let rows = x.chunks(LANES * dim).skip(g0);
    for (group, rows) in z.chunks_exact_mut(LANES * dim).skip(g0).take(g1 - g0).zip(rows) {
        if rows.len() < LANES * dim {
            group.fill(0.0);
        }
        for (l, row) in rows.chunks_exact(dim).enumerate() {
            for ((v, &a), &c) in group[l..].iter_mut().step_by(LANES).zip(row).zip(center) {
                *v = a - c;
            }
        }
    }
}

/// The first `whole` groups of [`prepare`] (all whole), four frames by four channels at a time:
/// four rows loaded, transposed by unpacks and lane permutes, centred and stored as four
/// channels' vectors; the channels beyond a multiple of four value by value.
///
/// # Safety
/// AVX2; `x` holds `whole` groups of frames and `z` their prepared values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn prepare_groups_avx2(x: &[f64], center: &[f64], dim: usize, z: &mut [f64], whole: usize) {
    let quads = dim / 4;
    for g in 0..whole {
        for half in 0..2 {
            let first = g * LANES + 4 * half;
            let src = x.as_ptr().add(first * dim);
            let dst = z.as_mut_ptr().add(g * LANES * dim + 4 * half);
            for q in 0..quads {
                let j = 4 * q;
                let r0 = _mm256_loadu_pd(src.add(j));
                let r1 = _mm256_loadu_pd(src.add(dim + j));
                let r2 = _mm256_loadu_pd(src.add(2 * dim + j));
                let r3 = _mm256_loadu_pd(src.add(3 * dim + j));
                let (t0, t1) = (_mm256_unpacklo_pd(r0, r1), _mm256_unpackhi_pd(r0, r1));
                let (t2, t3) = (_mm256_unpacklo_pd(r2, r3), _mm256_unpackhi_pd(r2, r3));
                let channels = [
                    _mm256_permute2f128_pd::<0x20>(t0, t2),
                    _mm256_permute2f128_pd::<0x20>(t1, t3),
                    _mm256_permute2f128_pd::<0x31>(t0, t2),
                    _mm256_permute2f128_pd::<0x31>(t1, t3),
                ];
                for (c, v) in channels.into_iter().enumerate() {
                    let centred = _mm256_sub_pd(v, _mm256_broadcast_sd(&center[j + c]));
                    _mm256_storeu_pd(dst.add((j + c) * LANES), centred);
                }
            }
            for j in 4 * quads..dim {
                for l in 0..4 {
                    *dst.add(j * LANES + l) = *src.add(l * dim + j) - center[j];
                }
            }
        }
    }
}

/// Four doubles, as the kernels use them.
trait Quad: Copy {
    /// All zero.
    fn zero() -> Self;
    /// # Safety
    /// `p` must point to four readable values.
    unsafe fn load(p: *const f64) -> Self;
    /// # Safety
    /// `p` must point to four writable values.
    unsafe fn store(self, p: *mut f64);
    /// # Safety
    /// `p` must point to a readable value.
    unsafe fn splat(p: *const f64) -> Self;
    fn mul(self, o: Self) -> Self;
    /// `self · a + b`, fused where the type is.
    fn mul_add(self, a: Self, b: Self) -> Self;
    /// (v0 + v1) + (v2 + v3).
    fn sum(self) -> f64;
}

impl Quad for [f64; 4] {
    #[inline(always)]
    fn zero() -> Self {
        [0.0; 4]
    }
    #[inline(always)]
    unsafe fn load(p: *const f64) -> Self {
        std::ptr::read_unaligned(p as *const [f64; 4])
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f64) {
        std::ptr::write_unaligned(p as *mut [f64; 4], self)
    }
    #[inline(always)]
    unsafe fn splat(p: *const f64) -> Self {
        [*p; 4]
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        std::array::from_fn(|i| self[i] * o[i])
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        std::array::from_fn(|i| self[i] * a[i] + b[i])
    }
    #[inline(always)]
    fn sum(self) -> f64 {
        (self[0] + self[1]) + (self[2] + self[3])
    }
}

/// An AVX2 vector; its methods may run only where the CPU has AVX2 and FMA (the kernels'
/// entry points check).
#[cfg(target_arch = "x86_64")]
impl Quad for __m256d {
    #[inline(always)]
    fn zero() -> Self {
        // SAFETY: only reached from kernels compiled for AVX2 (see the impl's doc).
        unsafe { _mm256_setzero_pd() }
    }
    #[inline(always)]
    unsafe fn load(p: *const f64) -> Self {
        _mm256_loadu_pd(p)
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f64) {
        _mm256_storeu_pd(p, self)
    }
    #[inline(always)]
    unsafe fn splat(p: *const f64) -> Self {
        _mm256_broadcast_sd(&*p)
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        // SAFETY: as in `zero`.
        unsafe { _mm256_mul_pd(self, o) }
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        // SAFETY: as in `zero`.
        unsafe { _mm256_fmadd_pd(self, a, b) }
    }
    #[inline(always)]
    fn sum(self) -> f64 {
        let mut v = [0.0; 4];
        // SAFETY: `v` holds four values.
        unsafe { self.store(v.as_mut_ptr()) };
        v.sum()
    }
}

/// Whether the AVX2 transposition of [`prepare`] runs here.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn avx2() -> bool {
    #[cfg(test)]
    if tests::PORTABLE.with(|p| p.get()) {
        return false;
    }
    std::arch::is_x86_feature_detected!("avx2")
}

/// Whether the AVX2 kernels run here (they also need FMA).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn avx2_fma() -> bool {
    avx2() && std::arch::is_x86_feature_detected!("fma")
}

/// Log emissions of the frames of `z` (grouped, [`prepare`]) into `out` (rows of `k`, as many
/// frames as it holds): `out[t][s] = κ_s + Σ_d x̃_td (w₂[s][d] x̃_td + w₁[s][d])`, with `w` in rows
/// of `2 dim` per state (`w₂` then `w₁`).
pub(crate) fn log_emissions(z: &[f64], w: &[f64], konst: &[f64], k: usize, dim: usize, out: &mut [f64]) {
    let frames = out.len() / k;
    assert!(z.len() >= prepared_len(frames, dim) && w.len() >= 2 * dim * k && konst.len() >= k);
    #[cfg(target_arch = "x86_64")]
    if avx2_fma() {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn run(z: &[f64], w: &[f64], konst: &[f64], k: usize, dim: usize, out: &mut [f64]) {
            emissions_any::<__m256d>(z, w, konst, k, dim, out)
        }
        // SAFETY: AVX2 and FMA are present (checked just above); the sizes were checked.
        return unsafe { run(z, w, konst, k, dim, out) };
    }
    // SAFETY: the sizes were checked above.
    unsafe { emissions_any::<[f64; 4]>(z, w, konst, k, dim, out) }
}

/// [`log_emissions`] on vectors `V`.
///
/// # Safety
/// The sizes [`log_emissions`] checks; `V`'s CPU features.
#[inline(always)]
unsafe fn emissions_any<V: Quad>(z: &[f64], w: &[f64], konst: &[f64], k: usize, dim: usize, out: &mut [f64]) {
    let frames = out.len() / k;
    for g in 0..frames.div_ceil(LANES) {
        let group = z.as_ptr().add(g * LANES * dim);
        let rows = &mut out[g * LANES * k..((g + 1) * LANES).min(frames) * k];
        let mut s0 = 0;
        while s0 < k {
            match k - s0 {
                1 => emissions_tile::<V, 1>(group, w, konst, k, dim, s0, rows),
                2 => emissions_tile::<V, 2>(group, w, konst, k, dim, s0, rows),
                3 => emissions_tile::<V, 3>(group, w, konst, k, dim, s0, rows),
                4 => emissions_tile::<V, 4>(group, w, konst, k, dim, s0, rows),
                _ => emissions_tile::<V, TILE>(group, w, konst, k, dim, s0, rows),
            }
            s0 += TILE;
        }
    }
}

/// States `s0..s0 + J` of one group of frames (`rows`: its frames' output rows, at most
/// [`LANES`]).
///
/// # Safety
/// `group` points to one whole group of `dim` channels; `w` and `konst` hold the states' terms.
#[inline(always)]
unsafe fn emissions_tile<V: Quad, const J: usize>(
    group: *const f64,
    w: &[f64],
    konst: &[f64],
    k: usize,
    dim: usize,
    s0: usize,
    rows: &mut [f64],
) {
    let mut lo = [V::zero(); J];
    let mut hi = [V::zero(); J];
    for d in 0..dim {
        let z0 = V::load(group.add(d * LANES));
        let z1 = V::load(group.add(d * LANES + 4));
        for j in 0..J {
            let row = w.as_ptr().add(2 * dim * (s0 + j));
            let (w2, w1) = (V::splat(row.add(d)), V::splat(row.add(dim + d)));
            lo[j] = z0.mul_add(z0.mul_add(w2, w1), lo[j]);
            hi[j] = z1.mul_add(z1.mul_add(w2, w1), hi[j]);
        }
    }
    let mut sums = [[0.0f64; LANES]; J];
    for j in 0..J {
        lo[j].store(sums[j].as_mut_ptr());
        hi[j].store(sums[j].as_mut_ptr().add(4));
    }
    for (l, row) in rows.chunks_exact_mut(k).enumerate() {
        for j in 0..J {
            row[s0 + j] = sums[j][l] + konst[s0 + j];
        }
    }
}

/// Scratch of [`stats`], kept between calls: the posteriors of a sub-block by state, and the
/// sums as vectors of lanes.
#[derive(Debug, Clone, Default)]
pub(crate) struct StatsScratch {
    gamma_t: Vec<f64>,
    sums: Vec<f64>,
}

/// The diagonal statistics of the frames of `z` (grouped) with posteriors `gamma` (rows of `k`,
/// as many frames as it holds) into `moments` (rows of `2 dim` per state: `Σγx̃²` then `Σγx̃`),
/// replacing its contents.
pub(crate) fn stats(z: &[f64], gamma: &[f64], k: usize, dim: usize, scratch: &mut StatsScratch, moments: &mut [f64]) {
    let frames = gamma.len() / k;
    assert!(z.len() >= prepared_len(frames, dim) && moments.len() >= 2 * dim * k);
    scratch.gamma_t.resize(k * SUB_FRAMES, 0.0);
    scratch.sums.clear();
    scratch.sums.resize(2 * k * dim * 4, 0.0);
    #[cfg(target_arch = "x86_64")]
    if avx2_fma() {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn run(z: &[f64], gamma: &[f64], k: usize, dim: usize, scratch: &mut StatsScratch, m: &mut [f64]) {
            stats_any::<__m256d>(z, gamma, k, dim, scratch, m)
        }
        // SAFETY: AVX2 and FMA are present (checked just above); the sizes were checked.
        return unsafe { run(z, gamma, k, dim, scratch, moments) };
    }
    // SAFETY: the sizes were checked above.
    unsafe { stats_any::<[f64; 4]>(z, gamma, k, dim, scratch, moments) }
}

/// [`stats`] on vectors `V`.
///
/// # Safety
/// The sizes [`stats`] checks and makes; `V`'s CPU features.
#[inline(always)]
unsafe fn stats_any<V: Quad>(
    z: &[f64],
    gamma: &[f64],
    k: usize,
    dim: usize,
    scratch: &mut StatsScratch,
    moments: &mut [f64],
) {
    let frames = gamma.len() / k;
    let StatsScratch { gamma_t, sums } = scratch;
    for t0 in (0..frames).step_by(SUB_FRAMES) {
        let n = SUB_FRAMES.min(frames - t0);
        // Whole groups: the padding frames' data is zero, and so are their posteriors here.
        let vectors = n.div_ceil(LANES) * (LANES / 4);
        for (i, g) in gamma[t0 * k..(t0 + n) * k].chunks_exact(k).enumerate() {
            for (s, &v) in g.iter().enumerate() {
                gamma_t[s * SUB_FRAMES + i] = v;
            }
        }
        for row in gamma_t.chunks_exact_mut(SUB_FRAMES) {
            row[n..vectors * 4].fill(0.0);
        }
        let block = z.as_ptr().add(t0 * dim);
        let mut s0 = 0;
        while s0 < k {
            match k - s0 {
                1 => stats_tile::<V, 1>(block, gamma_t, sums, dim, s0, vectors),
                2 => stats_tile::<V, 2>(block, gamma_t, sums, dim, s0, vectors),
                3 => stats_tile::<V, 3>(block, gamma_t, sums, dim, s0, vectors),
                4 => stats_tile::<V, 4>(block, gamma_t, sums, dim, s0, vectors),
                _ => stats_tile::<V, TILE>(block, gamma_t, sums, dim, s0, vectors),
            }
            s0 += TILE;
        }
    }
    for s in 0..k {
        for d in 0..dim {
            let at = sums.as_ptr().add(((s * dim + d) * 2) * 4);
            moments[s * 2 * dim + d] = V::load(at).sum();
            moments[s * 2 * dim + dim + d] = V::load(at.add(4)).sum();
        }
    }
}

/// States `s0..s0 + J` over the `vectors` vectors of frames (whole groups) of one sub-block
/// (`block`: its first group), added into their lanes' sums (`sums`: per state and channel, the
/// vector of `Σγx̃²` then that of `Σγx̃`).
///
/// # Safety
/// `block` points to the sub-block's groups; `gamma_t` and `sums` have the sizes [`stats`] makes.
#[inline(always)]
unsafe fn stats_tile<V: Quad, const J: usize>(
    block: *const f64,
    gamma_t: &[f64],
    sums: &mut [f64],
    dim: usize,
    s0: usize,
    vectors: usize,
) {
    for d in 0..dim {
        let at = |j: usize| ((s0 + j) * dim + d) * 2 * 4;
        let mut sq: [V; J] = std::array::from_fn(|j| V::load(sums.as_ptr().add(at(j))));
        let mut lin: [V; J] = std::array::from_fn(|j| V::load(sums.as_ptr().add(at(j) + 4)));
        // A group at a time (pointers stepped, no index arithmetic), both of its vectors into
        // the same sums.
        let (mut x_at, mut g_at) = (block.add(d * LANES), gamma_t.as_ptr().add(s0 * SUB_FRAMES));
        for _ in 0..vectors / 2 {
            let (x0, x1) = (V::load(x_at), V::load(x_at.add(4)));
            let (q0, q1) = (x0.mul(x0), x1.mul(x1));
            for j in 0..J {
                let (g0, g1) = (V::load(g_at.add(j * SUB_FRAMES)), V::load(g_at.add(j * SUB_FRAMES + 4)));
                lin[j] = g0.mul_add(x0, lin[j]);
                sq[j] = g0.mul_add(q0, sq[j]);
                lin[j] = g1.mul_add(x1, lin[j]);
                sq[j] = g1.mul_add(q1, sq[j]);
            }
            x_at = x_at.add(LANES * dim);
            g_at = g_at.add(LANES);
        }
        for j in 0..J {
            sq[j].store(sums.as_mut_ptr().add(at(j)));
            lin[j].store(sums.as_mut_ptr().add(at(j) + 4));
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    thread_local! {
        /// Set by tests on their thread: the kernels run on plain arrays.
        pub(crate) static PORTABLE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    }

    /// The emissions and statistics, summed frame by frame in the plain order.
    fn naive(
        x: &[f64],
        c: &[f64],
        w: &[f64],
        konst: &[f64],
        gamma: &[f64],
        k: usize,
        d: usize,
    ) -> (Vec<f64>, Vec<f64>) {
        let t = x.len() / d;
        let mut e = vec![0.0; t * k];
        let mut m = vec![0.0; 2 * d * k];
        for r in 0..t {
            for s in 0..k {
                let mut v = konst[s];
                for j in 0..d {
                    let z = x[r * d + j] - c[j];
                    v += w[2 * d * s + j] * z * z + w[2 * d * s + d + j] * z;
                    m[2 * d * s + j] += gamma[r * k + s] * z * z;
                    m[2 * d * s + d + j] += gamma[r * k + s] * z;
                }
                e[r * k + s] = v;
            }
        }
        (e, m)
    }

    #[test]
    fn grouped_kernels_equal_the_plain_sums() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // Frame counts around the group and sub-block sizes; state counts over every tile width.
        for &(t, k, d) in &[(1, 1, 1), (7, 3, 2), (8, 5, 43), (9, 6, 5), (255, 10, 43), (257, 11, 3), (600, 14, 9)] {
            let x: Vec<f64> = (0..t * d).map(|_| rng.random_range(-3.0..3.0)).collect();
            let c: Vec<f64> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
            let w: Vec<f64> = (0..2 * d * k).map(|_| rng.random_range(-2.0..2.0)).collect();
            let konst: Vec<f64> = (0..k).map(|_| rng.random_range(-5.0..5.0)).collect();
            let gamma: Vec<f64> = (0..t * k).map(|_| rng.random_range(0.0..1.0)).collect();
            let (e_ref, m_ref) = naive(&x, &c, &w, &konst, &gamma, k, d);
            // (Where the CPU has no AVX2 and FMA, both passes run the portable kernels.)
            for portable in [false, true] {
                PORTABLE.with(|p| p.set(portable));
                let mut z = vec![f64::NAN; prepared_len(t, d)];
                prepare(&x, &c, d, &mut z);
                let mut e = vec![f64::NAN; t * k];
                log_emissions(&z, &w, &konst, k, d, &mut e);
                let mut m = vec![f64::NAN; 2 * d * k];
                stats(&z, &gamma, k, d, &mut StatsScratch::default(), &mut m);
                for (a, b) in e.iter().zip(&e_ref).chain(m.iter().zip(&m_ref)) {
                    assert!(
                        (a - b).abs() <= 1e-12 * (1.0 + b.abs()),
                        "t={t} k={k} d={d} portable={portable}: {a} vs {b}"
                    );
                }
            }
            PORTABLE.with(|p| p.set(false));
        }
    }

    #[test]
    fn statistics_do_not_depend_on_what_the_scratch_held() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let (t, k, d) = (300, 7, 4);
        let x: Vec<f64> = (0..t * d).map(|_| rng.random_range(-3.0..3.0)).collect();
        let gamma: Vec<f64> = (0..t * k).map(|_| rng.random_range(0.0..1.0)).collect();
        let mut z = vec![0.0; prepared_len(t, d)];
        prepare(&x, &vec![0.0; d], d, &mut z);
        let mut scratch = StatsScratch::default();
        let (mut a, mut b) = (vec![0.0; 2 * d * k], vec![0.0; 2 * d * k]);
        stats(&z, &gamma, k, d, &mut scratch, &mut a);
        // A longer block first leaves other sums and posteriors in the scratch.
        let longer: Vec<f64> = gamma.iter().chain(&gamma).copied().collect();
        let mut z2 = vec![0.0; prepared_len(2 * t, d)];
        let x2: Vec<f64> = x.iter().chain(&x).copied().collect();
        prepare(&x2, &vec![0.0; d], d, &mut z2);
        stats(&z2, &longer, k, d, &mut scratch, &mut vec![0.0; 2 * d * k]);
        stats(&z, &gamma, k, d, &mut scratch, &mut b);
        assert_eq!(a, b);
    }
}
