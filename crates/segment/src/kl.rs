//! Kohlmorgen-Lemm on-line stochastic segmentation, with Kulić's scaffolding by known primitives.
//!
//! The stream `y_t` (standardised, see [`Standardizer`]) is delay-embedded,
//! `x_t = (y_t, y_{t-τ}, …, y_{t-(m-1)τ})`, and every frame `t` defines a window density
//! `p_t = (1/W) Σ_{w<W} N(x_{t-w}, σ² I)`. The distance between two window densities is their
//! integrated squared difference; with the Gaussian constant dropped (it under/overflows in 70
//! dimensions) it is
//!
//! `d(p_a, p_b) = (S(a,a) - 2 S(a,b) + S(b,b)) / W²`, `S(a,b) = Σ_{w,v<W} k(x_{a-w}, x_{b-v})`,
//! `k(u,v) = exp(-|u-v|² / 4σ²)`,
//!
//! which lies in `[0, 2]` whatever the units. An HMM whose states are the windows of the last `L` frames
//! is decoded on-line in cost form: `c_s(t) = d(p_s, p_t) + min(c_s(t-1), o(t-1) + C)`,
//! `o(t) = min_s c_s(t)`, with one new state per frame and switching cost `C`.
//!
//! Cost per frame. `|x_i - x_j|²` is the sum over lags of raw squared distances, so one row of raw
//! distances per frame (`B = L + W - 1` of them, `O(B·D)`) gives the kernel row `K(t, t-ℓ)` for every
//! lag. The column sums `G_t(i) = Σ_{v<W} K(i, t-v)` move by one add and one subtract per entry, and
//! `S(s,t) = Σ_{w<W} G_t(s-w)` is a running sum over `s`. A frame thus costs `O(B·D)` plus `O(B)`,
//! and the state is `O(L·W + L·D)` (the kernel rows of the last `W` frames), independent of the stream
//! length. Costs are renormalised by `o(t)` every frame so that they stay bounded for days.
//!
//! Boundaries. The best path is backtracked through per-frame records of `(argmin state, its entry
//! time)`: the path before a switch at `e` is always the best path at `e - 1`. A switch (entry time) is
//! final once it has stayed in the best path for `Δ` frames (`commit`), or when it is `L` frames old.
//! The reported change frame is the entry time minus the window lag `((m-1)τ + W - 1) / 2`: a window
//! density is half old, half new there. The detection delay is therefore at least that lag plus `Δ`
//! plus the time the evidence needs to outweigh `C`. Committed boundaries are never retracted; a later
//! revision of the path before the last committed boundary is ignored (the one difference to the
//! exhaustive off-line optimum over the same cost, see [`crate::offline`]).
//!
//! Verification. A window state matches one phase of a motion, so inside a motion whose cycle (or
//! sequence of phases) is longer than `W` the path switches from phase to phase, and those switches
//! look like changes of motion. Each committed switch is therefore checked before it is reported: the
//! `B = verify_block` seconds of embedded points before the change are compared with the `B` seconds
//! after it by the (biased) MMD² of a broad kernel `exp(-|u-v|² / 2h²)` (`h²` the median squared
//! distance of warm-up points, the usual median rule), and that MMD² is divided by
//! [`VERIFY_FLOOR`] plus the larger MMD² between the two halves of either block. A switch is reported
//! when this contrast reaches `verify_threshold`: the two sides must differ more than each side
//! differs within itself. Switches into or out of a caller's known state are not verified: a known
//! state holds every phase of its primitive, so matching it is evidence enough. Reports wait until the
//! block after the change is complete (a further `B - lag - Δ` or so), and a dropped switch is still
//! final for the path. The check costs `O((2B)²·m·D)` once per committed switch, not per frame.
//!
//! Scaffolding (Kulić and Nakamura 2008). A [`KnownState`] is a fixed density built from the frames of a
//! known primitive, with per-channel weights that emphasise the channels that move in it. Switching
//! into it costs `known_switch_factor · C` (the `C - 2ς² ln K_s` of the paper), and its distance uses
//! the weighted kernel `exp(-Δxᵀ W Δx / 4σ²)`. Known states never leave the history and can be
//! replaced while the stream runs ([`KlSegmenter::set_known_states`]).
//!
//! Seen states. Besides the caller's known states, the segmenter scaffolds itself with what it has
//! seen: every segment it reports that was decoded in a window state and lasts `seen_min_length` to
//! `seen_max_length` seconds becomes a known state of its own ([`SegmentState::Seen`], weights from
//! channel activity), the most recent `seen_states` of them kept. A motion that comes back is then
//! entered whole, every phase at once, as with a known primitive; switches into or out of a seen
//! state are verified like window switches, because a seen segment may hold part of a motion only.
//! With `seen_runs = r`, each such segment is also joined to the up to `r` segments before it that
//! were decoded in window states (runs no longer than `seen_max_length`), so that a motion the
//! first pass cut into phases can be entered whole the next time; off by default, because a pass
//! then needs about three times as many states. With `seen_short_heads` (on by default), a segment
//! too short to be kept (decoded in window states too) goes into the seen state of the segment
//! right after it: often the first phase of a motion, or its entry, which the seen state then
//! holds when the motion comes back. Seen states are kept across [`Segmenter::flush`]
//! and known-state changes, and cost one known state's `O(W·m·D)` per frame each.
//!
//! Calibration. Unless given, the standardisation, `σ` (mean distance of an embedded point to its `d`
//! nearest neighbours, over warm-up points thinned to about 20 Hz so that the rule does not depend on
//! the frame rate) and `C` (a quantile of `d(p_t, p_{t-W})` over the warm-up, times `W` and a scale)
//! are estimated from the first `warmup` seconds, which are buffered and then replayed.

use mneme_hmm::exp_in_place;
use serde::{Deserialize, Serialize};

use crate::standardize::{Scaling, Standardizer};
use crate::{Result, SegmentBoundary, SegmentError, SegmentState, Segmenter, check_frame};

/// Parameters of [`KlSegmenter`]. Times are in seconds and converted to frames with `rate`; every
/// scale-dependent value is calibrated unless set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KlConfig {
    /// Frame rate of the stream (Hz).
    pub rate: f64,
    /// Embedding dimension `m` (number of delayed copies).
    pub embedding: usize,
    /// Embedding delay `τ` (s), at least one frame.
    pub delay: f64,
    /// Window length `W` (s), at least two frames.
    pub window: f64,
    /// History length `L` (s): window states older than this are dropped.
    pub history: f64,
    /// Commit delay `Δ` (s): a switch must survive this long in the best path to become final.
    pub commit: f64,
    /// Warm-up (s) over which the calibration is estimated (ignored when a full calibration is given).
    pub warmup: f64,
    /// Channel standardisation.
    pub scaling: Scaling,
    /// Kernel width `σ` in standardised units; calibrated when `None`.
    pub sigma: Option<f64>,
    /// Factor applied to the calibrated `σ`.
    pub sigma_scale: f64,
    /// Switching cost `C`; calibrated when `None`.
    pub switch_cost: Option<f64>,
    /// Quantile of the warm-up distances `d(p_t, p_{t-W})` the calibrated `C` is based on.
    pub switch_cost_quantile: f64,
    /// Calibrated `C` = `switch_cost_scale · W · quantile`.
    pub switch_cost_scale: f64,
    /// Switching into a known state costs this fraction of `C` (`1 - ln K_s / ln k`; in `(0, 1]`).
    pub known_switch_factor: f64,
    /// A channel is active in a known primitive when its variance there is at least this fraction of
    /// the mean channel variance; active channels get weight 1, inactive ones `inactive_weight`, then
    /// the weights are scaled to mean 1.
    pub activity_threshold: f64,
    /// Weight of inactive channels before normalisation.
    pub inactive_weight: f64,
    /// Frames from the switch to the reported change; `((m-1)τ + W - 1) / 2` when `None`.
    pub boundary_lag: Option<usize>,
    /// Shortest segment (s): switches closer than this are merged into one boundary at their midpoint
    /// (the path passed through a window straddling the change), and a switch closer than this after
    /// a committed boundary is taken as a revision of it. `None` = the window length; 0 reports every
    /// switch of the path.
    pub min_segment: Option<f64>,
    /// Kohlmorgen and Lemm's on-line rule: a new window state's cost is computed over the whole
    /// history (with the past optima as they were), so the path can switch into the window that
    /// completes a change at the time the change happened. `false` lets a state start at its own
    /// frame only, which is an exact on-line Viterbi but detects a new motion about `C / d` frames
    /// late.
    pub retrospective: bool,
    /// Verification block `B` (s): before a switch of the path is reported, the `B` seconds of
    /// embedded points before the change are compared with the `B` seconds after it by a kernel
    /// two-sample statistic (MMD², broad kernel); the switch is dropped when the two blocks are alike.
    /// Blocks long enough to hold a whole cycle of a motion tell a new motion from the next phase of
    /// the same one, which a window state cannot. Decisions wait until the block after the change is
    /// complete. 0 turns the verification off.
    pub verify_block: f64,
    /// A switch is kept when its contrast is at least this: the MMD² of its two blocks (kernel
    /// `exp(-|u-v|² / 2h²)`, `h²` the median squared distance of warm-up points, so in `[0, 2]`
    /// whatever the units) over [`VERIFY_FLOOR`] plus the larger MMD² between the halves of either
    /// block.
    pub verify_threshold: f64,
    /// How many of the segments this segmenter closed itself are kept as states (the most recent
    /// ones; 0 keeps none). A seen segment is one more known state, built from its own frames: when
    /// the motion comes again, the path can enter the whole of it at once, every phase included,
    /// instead of switching from window to window. Switches into or out of a seen state are
    /// verified like window switches.
    pub seen_states: usize,
    /// Shortest segment (s) kept as a seen state: shorter ones are mostly a phase of a motion, or a
    /// transition.
    pub seen_min_length: f64,
    /// Longest segment (s) kept as a seen state: a longer one has mostly missed a change.
    pub seen_max_length: f64,
    /// How many segments before a closed one are joined to it as seen states too (runs of up to
    /// `seen_runs + 1` consecutive segments decoded in window states, each as long as a seen segment
    /// may be). A motion that was cut into phases the first time can then be entered whole.
    pub seen_runs: usize,
    /// Whether a segment shorter than `seen_min_length`, decoded in window states, goes into the
    /// seen state of the segment right after it (when that one is kept and the two together are
    /// at most `seen_max_length`). A motion whose first phase was cut off then comes back whole
    /// instead of as its first phase, a new window state, then the seen rest.
    pub seen_short_heads: bool,
}

impl Default for KlConfig {
    fn default() -> Self {
        Self {
            rate: 60.0,
            embedding: 2,
            delay: 0.2,
            window: 1.0,
            history: 10.0,
            commit: 0.5,
            warmup: 10.0,
            scaling: Scaling::default(),
            sigma: None,
            sigma_scale: 1.0,
            switch_cost: None,
            switch_cost_quantile: 0.5,
            switch_cost_scale: 0.5,
            known_switch_factor: 0.5,
            activity_threshold: 0.1,
            inactive_weight: 0.2,
            boundary_lag: None,
            min_segment: None,
            retrospective: true,
            verify_block: 2.5,
            verify_threshold: 0.35,
            seen_states: 16,
            seen_min_length: 1.5,
            seen_max_length: 8.0,
            seen_runs: 0,
            seen_short_heads: true,
        }
    }
}

impl KlConfig {
    /// The default configuration at another frame rate.
    pub fn at_rate(rate: f64) -> Self {
        Self { rate, ..Self::default() }
    }
}

/// The verification statistic's floor (in MMD², which lies in `[0, 2]`): the denominator of the
/// contrast is at least this, so that blocks that are each nearly constant are compared by their
/// MMD² alone.
pub const VERIFY_FLOOR: f64 = 0.05;

/// The frame counts derived from a [`KlConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct KlGeometry {
    /// Embedding dimension `m`.
    pub embedding: usize,
    /// Delay `τ` (frames).
    pub delay: usize,
    /// Window `W` (frames).
    pub window: usize,
    /// History `L` (frames).
    pub history: usize,
    /// Commit delay `Δ` (frames).
    pub commit: usize,
    /// Warm-up (frames).
    pub warmup: usize,
    /// Reported change = switch frame minus this.
    pub boundary_lag: usize,
    /// Shortest segment (frames).
    pub min_segment: usize,
    /// Verification block (frames); 0 = no verification.
    #[serde(default)]
    pub verify_block: usize,
}

impl KlGeometry {
    /// Frames spanned by the delays, `(m-1)τ`: the first embedded point is this frame.
    pub fn embedding_span(&self) -> usize {
        (self.embedding - 1) * self.delay
    }

    /// First frame with a full window (the first frame the decoder sees).
    pub fn first_window(&self) -> usize {
        self.embedding_span() + self.window - 1
    }

    /// Number of kernel lags kept, `L + W - 1`.
    pub fn band(&self) -> usize {
        self.history + self.window - 1
    }
}

/// Everything the segmenter estimates from the stream before it can run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KlCalibration {
    /// Channel standardisation.
    pub standardizer: Standardizer,
    /// Kernel width `σ` (standardised units).
    pub sigma: f64,
    /// Switching cost `C`.
    pub switch_cost: f64,
    /// `1 / 2h²` of the verification kernel, `h²` the median squared distance between warm-up points;
    /// `None` (a calibration from before the verification existed) leaves switches unverified.
    #[serde(default)]
    pub verify_gamma: Option<f64>,
}

/// A known primitive to scaffold the segmenter with: frames of it (in the caller's units, in time
/// order) and optional per-channel weights (computed from channel activity when absent).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KnownState {
    /// Caller's identifier; reported in [`SegmentState::Known`].
    pub id: u64,
    /// Frames of the primitive, one row per frame.
    pub frames: Vec<Vec<f64>>,
    /// Per-channel weights (non-negative, not all zero); `None` = from activity.
    pub weights: Option<Vec<f64>>,
}

impl KnownState {
    /// A known state from frames of the primitive, weights from channel activity.
    pub fn new(id: u64, frames: Vec<Vec<f64>>) -> Self {
        Self { id, frames, weights: None }
    }
}

/// A known state ready for decoding: standardised embedded points and weights, with the running sums
/// against the current window.
#[derive(Debug, Clone)]
struct KnownRuntime {
    id: u64,
    /// A segment of the stream kept by the segmenter itself, not a caller's state.
    seen: bool,
    /// For a seen state, the frames `[start, end)` of the stream it was made from.
    span: (usize, usize),
    weights: Vec<f64>,
    /// `weights` repeated for each delayed copy (length `m·D`).
    embedded_weights: Vec<f64>,
    /// `n` embedded points, `d` values each.
    points: Vec<f64>,
    n: usize,
    /// `Σ_{i,j} k_w(z_i, z_j) / n²`.
    self_term: f64,
    /// Ring of `lag0 + 1` rows: weighted raw squared distances `|y_t - y_{t-v}|²_w`, `v < W`.
    d2w: Vec<f64>,
    /// Ring of `W + 1` rows: weighted kernel `K_w(t, t-v)`, `v < W`.
    kw: Vec<f64>,
    /// Weighted self-sum of the current window.
    window_self: f64,
    /// Ring of `W`: `Σ_i k_w(z_i, x_t)`.
    cross: Vec<f64>,
    /// Scratch of the `n` kernel values `k_w(z_i, x_t)` of the newest point.
    cross_terms: Vec<f64>,
    cost: f64,
    entry: usize,
    active: bool,
}

/// Per-frame record of the best path's end, for backtracking.
#[derive(Debug, Clone, Copy)]
struct BestRecord {
    state: SegmentState,
    entry: usize,
}

/// A switch in the current best path that is not final yet.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    /// Switch frame reported (the midpoint of merged switches).
    entry: usize,
    /// First and last switch merged into this one.
    merged_from: usize,
    last_entry: usize,
    previous: SegmentState,
    next: SegmentState,
    first_seen: usize,
}

/// The decoder proper, once calibrated.
#[derive(Debug, Clone)]
struct Core {
    geo: KlGeometry,
    dim: usize,
    inv4s2: f64,
    switch_cost: f64,
    known_switch: f64,
    band: usize,
    /// Standardised frames, ring of `raw_cap`.
    raw: Vec<f64>,
    raw_cap: usize,
    /// Ring of `lag0 + 1` rows of `band` raw squared distances `|y_t - y_{t-ℓ}|²`.
    d2: Vec<f64>,
    /// Ring of `W + 1` rows of `band` kernel values `K(t, t-ℓ)`.
    k: Vec<f64>,
    /// Ring of `band`: `G_t(i)`.
    g: Vec<f64>,
    /// Ring of `L`, per window state: `S(s,s)`, cost, entry time.
    self_sum: Vec<f64>,
    cost: Vec<f64>,
    entry: Vec<usize>,
    /// Ring of `L + 1`: the optimum `o(t)` (absolute within the history).
    optimum: Vec<f64>,
    /// Whether a new state's cost is computed over the history (Kohlmorgen-Lemm) or starts now.
    retrospective: bool,
    /// Scratch: `S(s,t)` for the states in the history.
    cross: Vec<f64>,
    /// Ring of `L + 2` best-path records.
    best: Vec<BestRecord>,
    known: Vec<KnownRuntime>,
    candidates: Vec<Candidate>,
    scratch_candidates: Vec<Candidate>,
    /// Committed switches waiting for the block after their change (in commit order).
    verifying: Vec<Candidate>,
    last_commit: usize,
    committed_any: bool,
    /// Next frame index.
    t: usize,
    /// Scratch: the current embedded point.
    xt: Vec<f64>,
    /// Scratch for strength computations.
    scratch_a: Vec<f64>,
    scratch_b: Vec<f64>,
    /// `1 / 2h²` of the verification kernel; 0 = switches are not verified.
    verify_gamma: f64,
    /// Contrast a switch needs to be kept.
    verify_threshold: f64,
    /// Switches dropped by the verification (for diagnostics).
    rejected: usize,
    /// Seen states kept at most, and the shortest and longest segment kept (frames).
    seen_cap: usize,
    seen_min: usize,
    seen_max: usize,
    /// Serial number of the next seen state.
    seen_serial: u64,
    /// Where the segment that the next reported boundary closes began (frame of this stream).
    segment_start: usize,
    /// Segments joined into runs of seen states at most, and the starts of the last ones closed in
    /// window states (oldest first, at most `seen_runs`).
    seen_runs: usize,
    run_starts: Vec<usize>,
    /// Whether short segments go into the next seen state, and the last segment closed in window
    /// states if it was too short to be kept (its start and end).
    short_heads: bool,
    short_head: Option<(usize, usize)>,
    /// Channel-activity rule of known states (threshold, inactive weight).
    activity: (f64, f64),
}

impl Core {
    fn new(geo: KlGeometry, dim: usize, sigma: f64, switch_cost: f64, known_switch_factor: f64) -> Self {
        let band = geo.band();
        let lag0 = geo.embedding_span();
        // The ring holds the band, and a verification's two blocks as late as the history horizon.
        let raw_cap =
            (2 * geo.history + 2 * geo.window).max(geo.history + 2 * geo.verify_block + geo.window) + lag0 + 2;
        Self {
            geo,
            dim,
            inv4s2: 1.0 / (4.0 * sigma * sigma),
            switch_cost,
            known_switch: known_switch_factor * switch_cost,
            band,
            raw: vec![0.0; raw_cap * dim],
            raw_cap,
            d2: vec![0.0; (lag0 + 1) * band],
            k: vec![0.0; (geo.window + 1) * band],
            g: vec![0.0; band],
            self_sum: vec![0.0; geo.history],
            cost: vec![0.0; geo.history],
            entry: vec![0; geo.history],
            cross: vec![0.0; geo.history],
            optimum: vec![0.0; geo.history + 1],
            retrospective: true,
            best: vec![BestRecord { state: SegmentState::Unassigned, entry: 0 }; geo.history + 2],
            known: Vec::new(),
            candidates: Vec::with_capacity(64),
            scratch_candidates: Vec::with_capacity(64),
            verifying: Vec::with_capacity(64),
            last_commit: 0,
            committed_any: false,
            t: 0,
            xt: vec![0.0; geo.embedding * dim],
            scratch_a: Vec::new(),
            scratch_b: Vec::new(),
            verify_gamma: 0.0,
            verify_threshold: 0.0,
            rejected: 0,
            seen_cap: 0,
            seen_min: 0,
            seen_max: 0,
            seen_serial: 0,
            segment_start: 0,
            seen_runs: 0,
            run_starts: Vec::new(),
            short_heads: false,
            short_head: None,
            activity: (0.1, 0.2),
        }
    }

    fn reset_stream(&mut self) {
        self.t = 0;
        self.last_commit = 0;
        self.committed_any = false;
        self.segment_start = 0;
        self.run_starts.clear();
        self.short_head = None;
        self.candidates.clear();
        self.verifying.clear();
        for k in &mut self.known {
            k.window_self = 0.0;
            k.cost = 0.0;
            k.entry = 0;
        }
    }

    fn frame(&self, i: usize) -> &[f64] {
        let o = (i % self.raw_cap) * self.dim;
        &self.raw[o..o + self.dim]
    }

    /// Kernel `K(i, j)` for `i, j` within the band of the current frame, both embedded.
    #[inline]
    fn kernel(&self, i: usize, j: usize) -> f64 {
        let (newer, lag) = if i >= j { (i, i - j) } else { (j, j - i) };
        self.k[(newer % (self.geo.window + 1)) * self.band + lag]
    }

    fn best_at(&self, t: usize) -> BestRecord {
        self.best[t % self.best.len()]
    }

    /// Processes standardised frame `z` as frame `self.t`; final boundaries go to `out`.
    fn step(&mut self, z: &[f64], decided_at: usize, out: &mut Vec<SegmentBoundary>) {
        let t = self.t;
        self.t += 1;
        let geo = self.geo;
        let (w, l, band, dim) = (geo.window, geo.history, self.band, self.dim);
        let lag0 = geo.embedding_span();
        let t0 = geo.first_window();
        let o = (t % self.raw_cap) * dim;
        self.raw[o..o + dim].copy_from_slice(z);

        // Raw squared distances to the last `band` frames.
        let rows_d2 = lag0 + 1;
        let drow = (t % rows_d2) * band;
        let max_lag = t.min(band - 1);
        let (raw, cap) = (&self.raw, self.raw_cap);
        let frame = |i: usize| &raw[(i % cap) * dim..(i % cap) * dim + dim];
        dists_to::<false>(frame(t), |lag| frame(t - lag), &[], &mut self.d2[drow..drow + max_lag + 1]);
        // Known states: keep their window sums current.
        for kidx in 0..self.known.len() {
            self.update_known(kidx, t);
        }
        if t < lag0 {
            return;
        }
        // Kernel row over embedded points: lags with t - lag >= lag0.
        let krow = (t % (w + 1)) * band;
        let max_klag = (t - lag0).min(band - 1);
        for lag in 0..=max_klag {
            let mut e = 0.0;
            for j in 0..geo.embedding {
                e += self.d2[((t - j * geo.delay) % rows_d2) * band + lag];
            }
            self.k[krow + lag] = -e * self.inv4s2;
        }
        exp_in_place(&mut self.k[krow..=krow + max_klag]);
        for lag in max_klag + 1..band {
            self.k[krow + lag] = 0.0;
        }
        // Column sums G_t(i) = Σ_{v<W} K(i, t-v) for i in [t-band+1, t].
        let i_lo = (t + 1).saturating_sub(band).max(lag0);
        {
            let k_t = &self.k[krow..krow + band];
            let old_row = (t >= w + lag0).then(|| ((t - w) % (w + 1)) * band);
            let split = if t >= w { (t - w).clamp(i_lo, t) } else { i_lo };
            let mut gi = i_lo % band;
            for i in i_lo..split {
                // i < t - W: both kernels are in rows t and t - W.
                let sub = old_row.map_or(0.0, |r| self.k[r + (t - w - i)]);
                self.g[gi] += k_t[t - i] - sub;
                gi += 1;
                if gi == band {
                    gi = 0;
                }
            }
            for i in split..t {
                let sub = if old_row.is_some() { self.kernel(i, t - w) } else { 0.0 };
                self.g[gi] += k_t[t - i] - sub;
                gi += 1;
                if gi == band {
                    gi = 0;
                }
            }
        }
        let mut g_new = 0.0;
        for v in 0..w.min(t - lag0 + 1) {
            g_new += self.k[krow + v];
        }
        self.g[t % band] = g_new;

        if t < t0 {
            return;
        }

        // S(s,t) for window states s in [s_lo, t] by a running sum over G.
        let s_lo = (t + 1).saturating_sub(l).max(t0);
        let n_states = t - s_lo + 1;
        let mut run = 0.0;
        for i in s_lo + 1 - w..=s_lo {
            run += self.g[i % band];
        }
        self.cross[0] = run;
        let (mut gi, mut go) = ((s_lo + 1) % band, (s_lo + 1 - w) % band);
        for k in 1..n_states {
            run += self.g[gi] - self.g[go];
            self.cross[k] = run;
            gi += 1;
            if gi == band {
                gi = 0;
            }
            go += 1;
            if go == band {
                go = 0;
            }
        }
        let stt = self.cross[n_states - 1];
        let inv_w2 = 1.0 / (w * w) as f64;
        let first = t == t0;
        let switch = self.switch_cost;
        let orow = l + 1;
        let o_prev = if first { 0.0 } else { self.optimum[(t - 1) % orow] };
        let switch_in = o_prev + switch;

        let mut best_cost = f64::INFINITY;
        let mut best = BestRecord { state: SegmentState::Window(t), entry: t };
        let mut slot = s_lo % l;
        for (k, s) in (s_lo..t).enumerate() {
            if k > 0 {
                slot += 1;
                if slot == l {
                    slot = 0;
                }
            }
            let d = ((self.self_sum[slot] - 2.0 * self.cross[k] + stt) * inv_w2).max(0.0);
            let stay = self.cost[slot];
            let c = if stay <= switch_in {
                d + stay
            } else {
                self.entry[slot] = t;
                d + switch_in
            };
            self.cost[slot] = c;
            if c < best_cost {
                best_cost = c;
                best = BestRecord { state: SegmentState::Window(s), entry: self.entry[slot] };
            }
        }
        // The new state: its cost over the history, as if it had existed (past optima kept as they were).
        let slot = t % l;
        self.self_sum[slot] = stt;
        let (mut c_new, mut e_new) = (if first { 0.0 } else { switch_in }, t);
        if self.retrospective && !first {
            c_new = f64::INFINITY;
            for (k, tp) in (s_lo..=t).enumerate() {
                let d =
                    if tp == t { 0.0 } else { ((self.self_sum[tp % l] - 2.0 * self.cross[k] + stt) * inv_w2).max(0.0) };
                let sw = if tp == t0 { 0.0 } else { self.optimum[(tp - 1) % orow] + switch };
                if c_new <= sw {
                    c_new += d;
                } else {
                    c_new = d + sw;
                    e_new = tp;
                }
            }
        }
        self.cost[slot] = c_new;
        self.entry[slot] = e_new;
        if c_new < best_cost {
            best_cost = c_new;
            best = BestRecord { state: SegmentState::Window(t), entry: e_new };
        }
        let known_in = o_prev + self.known_switch;
        for kn in &mut self.known {
            let d = kn.distance(w);
            let c = if first || !kn.active {
                kn.active = true;
                kn.entry = t;
                if first { d } else { d + known_in }
            } else if kn.cost <= known_in {
                d + kn.cost
            } else {
                kn.entry = t;
                d + known_in
            };
            kn.cost = c;
            if c < best_cost {
                best_cost = c;
                best = BestRecord { state: kn.state(), entry: kn.entry };
            }
        }
        self.optimum[t % orow] = best_cost;
        // Costs are absolute within the history; rebase them before they lose precision.
        if best_cost > 1e6 {
            for s in s_lo..=t {
                self.cost[s % l] -= best_cost;
            }
            for kn in &mut self.known {
                kn.cost -= best_cost;
            }
            for o in &mut self.optimum {
                *o -= best_cost;
            }
        }
        let hist = self.best.len();
        self.best[t % hist] = best;
        self.backtrack_and_commit(t, decided_at, out);
    }

    /// Brings known runtime `kidx`'s window sums up to frame `t` (its distances to the new frame
    /// and the new embedded point), in AVX2 where the processor has it: the same operations in the
    /// same order in wider vectors, and the same exponentials ([`exp_in_place`]), so the result
    /// does not depend on the path.
    fn update_known(&mut self, kidx: usize, t: usize) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the processor has AVX2 (checked just above).
            return unsafe { self.update_known_avx2(kidx, t) };
        }
        self.update_known_any(kidx, t);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn update_known_avx2(&mut self, kidx: usize, t: usize) {
        self.update_known_any(kidx, t);
    }

    #[inline(always)]
    fn update_known_any(&mut self, kidx: usize, t: usize) {
        let geo = self.geo;
        let (w, dim, lag0) = (geo.window, self.dim, geo.embedding_span());
        let rows_d2 = lag0 + 1;
        let cap = self.raw_cap;
        let raw = &self.raw;
        let frame = |i: usize| &raw[(i % cap) * dim..(i % cap) * dim + dim];
        let kn = &mut self.known[kidx];
        // Weighted raw distances |y_t - y_{t-v}|²_w for v < W (within frames seen).
        let row = (t % rows_d2) * w;
        dists_to::<true>(frame(t), |v| frame(t - v), &kn.weights, &mut kn.d2w[row..row + w.min(t + 1)]);
        if t < lag0 {
            return;
        }
        let inv4s2 = self.inv4s2;
        let krow = (t % (w + 1)) * w;
        let max_v = (t - lag0).min(w - 1);
        // Embedded distances summed lag by lag (the same order as point by point), then kernels.
        let kw = &mut kn.kw[krow..krow + w];
        kw.fill(0.0);
        for j in 0..geo.embedding {
            let d2w = &kn.d2w[((t - j * geo.delay) % rows_d2) * w..][..w];
            for (e, &d) in kw[..=max_v].iter_mut().zip(d2w) {
                *e += d;
            }
        }
        for e in kw[..=max_v].iter_mut() {
            *e = -*e * inv4s2;
        }
        exp_in_place(&mut kw[..=max_v]);
        // Cross term of the new point against the known points.
        let d = geo.embedding * dim;
        let xt = &mut self.xt;
        for j in 0..geo.embedding {
            xt[j * dim..(j + 1) * dim].copy_from_slice(frame(t - j * geo.delay));
        }
        let (terms, points) = (&mut kn.cross_terms, &kn.points);
        dists_to::<true>(xt, |i| &points[i * d..(i + 1) * d], &kn.embedded_weights, terms);
        for e in terms.iter_mut() {
            *e = -*e * inv4s2;
        }
        exp_in_place(terms);
        kn.cross[t % w] = terms.iter().sum();
        // Weighted self-sum of the window [t-W+1, t]: exact every W frames, incremental otherwise.
        let rows_kw = w + 1;
        if (t - lag0).is_multiple_of(w) || t < lag0 + w {
            let lo = (t + 1).saturating_sub(w).max(lag0);
            let mut s = 0.0;
            for i in lo..=t {
                s += 1.0;
                let row = &kn.kw[(i % rows_kw) * w..][..w];
                for j in lo..i {
                    s += 2.0 * row[i - j];
                }
            }
            kn.window_self = s;
        } else {
            let mut add = 1.0;
            let mut sub = 1.0;
            let newest = &kn.kw[(t % rows_kw) * w..][..w];
            // Row of frame j, stepped with j instead of by a division per frame.
            let mut rj = (t + 1 - w) % rows_kw;
            for j in t + 1 - w..t {
                add += 2.0 * newest[t - j];
                sub += 2.0 * kn.kw[rj * w + j - (t - w)];
                rj += 1;
                if rj == rows_kw {
                    rj = 0;
                }
            }
            kn.window_self += add - sub;
        }
    }

    fn backtrack_and_commit(&mut self, t: usize, decided_at: usize, out: &mut Vec<SegmentBoundary>) {
        let t0 = self.geo.first_window();
        let hist = self.best.len();
        let oldest = (t + 1).saturating_sub(hist).max(t0);
        let mut fresh = std::mem::take(&mut self.scratch_candidates);
        fresh.clear();
        let rec = self.best_at(t);
        let (mut state, mut e) = (rec.state, rec.entry);
        // Switches closer than the shortest segment to the last committed one are revisions of it.
        let min_seg = self.geo.min_segment;
        let floor = if self.committed_any { self.last_commit + min_seg } else { t0 };
        while e > floor && e > oldest {
            let prev = self.best_at(e - 1);
            fresh.push(Candidate {
                entry: e,
                merged_from: e,
                last_entry: e,
                previous: prev.state,
                next: state,
                first_seen: t,
            });
            state = prev.state;
            e = prev.entry;
        }
        fresh.reverse();
        // Switches closer than the shortest segment pass through a transitional window (one that
        // straddles the change): they are one boundary, at their midpoint.
        if min_seg > 0 && fresh.len() > 1 {
            let mut merged = 0;
            for k in 1..fresh.len() {
                let c = fresh[k];
                let m = &mut fresh[merged];
                if c.entry - m.merged_from < min_seg {
                    let span_start = m.merged_from;
                    m.entry = (span_start + c.entry).div_ceil(2);
                    m.next = c.next;
                    m.last_entry = c.entry;
                } else {
                    merged += 1;
                    fresh[merged] = c;
                }
            }
            fresh.truncate(merged + 1);
        }
        // Carry over how long each switch has been in the best path; a switch that moved by less than
        // half a window is the same switch, refined.
        let near = self.geo.window / 2;
        for c in fresh.iter_mut() {
            if let Some(old) = self.candidates.iter().find(|o| o.entry.abs_diff(c.entry) <= near) {
                c.first_seen = c.first_seen.min(old.first_seen);
            }
        }
        self.scratch_candidates = std::mem::replace(&mut self.candidates, fresh);
        let horizon = self.geo.history;
        let mut n = 0;
        while n < self.candidates.len() {
            let c = self.candidates[n];
            // Final once stable for Δ and no further switch within the shortest segment can join it.
            let settled = t - c.first_seen >= self.geo.commit && t >= c.last_entry + min_seg;
            if settled || c.entry + horizon <= t {
                self.commit(c, decided_at, out);
                n += 1;
            } else {
                break;
            }
        }
        self.candidates.drain(..n);
        // Committed switches whose block after the change is complete are verified.
        let span = self.verify_span();
        let mut n = 0;
        while n < self.verifying.len() && t + 1 >= self.verifying[n].entry.saturating_sub(self.geo.boundary_lag) + span
        {
            n += 1;
        }
        for k in 0..n {
            let c = self.verifying[k];
            self.verify(c, decided_at, out);
        }
        self.verifying.drain(..n);
    }

    /// Frames the verification needs after a change (0 when off).
    fn verify_span(&self) -> usize {
        if self.verify_gamma > 0.0 { self.geo.verify_block } else { 0 }
    }

    /// The verification statistic of a change at `c`: the MMD² between the embedded points of
    /// `[c - B, c)` and `[c, c + B)` (as many as exist: the frames after the change up to the current
    /// one), divided by [`VERIFY_FLOOR`] plus the larger MMD² between the two halves of either block.
    /// A motion whose phases differ within a block is no evidence of a change unless the two sides
    /// differ more than the halves of each side do. `None` when a block has fewer than `W` points.
    fn verification(&self, c: usize) -> Option<f64> {
        let geo = self.geo;
        let (b, lag0) = (geo.verify_block, geo.embedding_span());
        // Oldest frame whose whole embedding is still in the ring.
        let oldest = (self.t + lag0).saturating_sub(self.raw_cap);
        let lo = c.saturating_sub(b).max(lag0).max(oldest);
        let hi = (c + b).min(self.t);
        if c < lo + geo.window || hi < c + geo.window {
            return None;
        }
        // Quarters: the two halves of the block before the change, then of the block after it.
        let cuts = [lo, (lo + c) / 2, c, (c + hi) / 2, hi];
        let quarter = |i: usize| (1..4).find(|&q| i < cuts[q]).unwrap_or(4) - 1;
        let gamma = self.verify_gamma;
        // sums[p][q]: kernel sum over ordered pairs of quarter p x quarter q (p <= q kept).
        let mut sums = [[0.0f64; 4]; 4];
        // Raw squared distances r(a, b), b < a, of the frames behind the embedded points: a ring of
        // the last `lag0 + 1` frames' rows, so that each pair of frames is measured once.
        let (base, ring) = (lo - lag0, lag0 + 1);
        let width = hi - base;
        let mut raw = vec![0.0; ring * width];
        // Kernel values of point i against the points before it (once per verification, not per frame).
        let mut row = Vec::with_capacity(hi - lo);
        for i in base..hi {
            let r = (i % ring) * width;
            dists_to::<false>(self.frame(i), |b| self.frame(base + b), &[], &mut raw[r..r + (i - base)]);
            if i < lo {
                continue;
            }
            let qi = quarter(i);
            sums[qi][qi] += 1.0;
            row.clear();
            row.extend((lo..i).map(|j| {
                let mut e = 0.0;
                for k in 0..geo.embedding {
                    let lag = k * geo.delay;
                    e += raw[((i - lag) % ring) * width + j - lag - base];
                }
                -gamma * e
            }));
            exp_in_place(&mut row);
            for (j, &k) in (lo..i).zip(&row) {
                let qj = quarter(j);
                if qi == qj {
                    sums[qi][qi] += 2.0 * k;
                } else {
                    sums[qj][qi] += k;
                }
            }
        }
        // Each quarter holds at least one point: both blocks hold at least `W >= 2`.
        let n: [f64; 4] = std::array::from_fn(|q| (cuts[q + 1] - cuts[q]) as f64);
        // MMD² between the union of quarters `a` and the union `b` (disjoint, contiguous ranges).
        let mmd = |a: std::ops::Range<usize>, b: std::ops::Range<usize>| {
            let within = |r: &std::ops::Range<usize>| {
                let mut s = 0.0;
                for p in r.clone() {
                    s += sums[p][p];
                    s += 2.0 * sums[p][p + 1..r.end].iter().sum::<f64>();
                }
                s
            };
            let na: f64 = n[a.clone()].iter().sum();
            let nb: f64 = n[b.clone()].iter().sum();
            let mut cross = 0.0;
            for p in a.clone() {
                for q in b.clone() {
                    cross += sums[p][q];
                }
            }
            (within(&a) / (na * na) + within(&b) / (nb * nb) - 2.0 * cross / (na * nb)).max(0.0)
        };
        let across = mmd(0..2, 2..4);
        let within = mmd(0..1, 1..2).max(mmd(2..3, 3..4));
        Some(across / (VERIFY_FLOOR + within))
    }

    /// A switch is final: it ends the revisable part of the path, and is reported now, or once the
    /// verification has the block after its change.
    fn commit(&mut self, c: Candidate, decided_at: usize, out: &mut Vec<SegmentBoundary>) {
        self.last_commit = c.last_entry.max(c.entry);
        self.committed_any = true;
        let known = matches!(c.previous, SegmentState::Known(_)) || matches!(c.next, SegmentState::Known(_));
        if self.verify_gamma > 0.0 && !known {
            self.verifying.push(c);
        } else {
            self.emit(c, decided_at, out);
        }
    }

    /// Reports a committed switch unless the blocks either side of its change are alike.
    fn verify(&mut self, c: Candidate, decided_at: usize, out: &mut Vec<SegmentBoundary>) {
        if let Some(contrast) = self.verification(c.entry.saturating_sub(self.geo.boundary_lag))
            && contrast < self.verify_threshold
        {
            self.rejected += 1;
        } else {
            self.emit(c, decided_at, out);
        }
    }

    fn emit(&mut self, c: Candidate, decided_at: usize, out: &mut Vec<SegmentBoundary>) {
        let strength = self.state_distance(c.previous, c.next);
        let frame = c.entry.saturating_sub(self.geo.boundary_lag);
        out.push(SegmentBoundary {
            frame,
            switch_frame: c.entry,
            decided_at,
            strength,
            previous: c.previous,
            next: c.next,
        });
        let start = std::mem::replace(&mut self.segment_start, frame);
        // A segment decoded in a known or seen state is known already.
        if matches!(c.previous, SegmentState::Window(_)) {
            // A short segment just before this one goes into its state (or this one alone, if the
            // two together cannot be kept).
            let head = self.short_head.take().filter(|&(_, end)| end == start).map(|(s, _)| s);
            let len = frame.saturating_sub(start);
            let joined = match head {
                Some(s) if self.short_heads && len >= self.seen_min && frame.saturating_sub(s) <= self.seen_max => {
                    self.remember(s, frame)
                }
                _ => false,
            };
            if !joined {
                self.remember(start, frame);
            }
            if len < self.seen_min {
                self.short_head = Some((start, frame));
            }
            // Runs ending here, shortest first.
            for k in (0..self.run_starts.len()).rev() {
                self.remember(self.run_starts[k], frame);
            }
            if self.seen_runs > 0 {
                if self.run_starts.len() == self.seen_runs {
                    self.run_starts.remove(0);
                }
                self.run_starts.push(start);
            }
        } else {
            self.run_starts.clear();
            self.short_head = None;
        }
    }

    /// Keeps the segment `[start, end)` as a seen state if its length qualifies and its frames are
    /// still in the ring (true then); the oldest seen state goes when there are more than `seen_cap`.
    fn remember(&mut self, start: usize, end: usize) -> bool {
        let len = end.saturating_sub(start);
        let lag0 = self.geo.embedding_span();
        if self.seen_cap == 0
            || len < self.seen_min.max(lag0 + 1)
            || len > self.seen_max
            || self.t > start + self.raw_cap
        {
            return false;
        }
        let rows: Vec<&[f64]> = (start..end).map(|i| self.frame(i)).collect();
        let weights = activity_weights(&rows, self.activity.0, self.activity.1);
        let mut rt = KnownRuntime::build(self.seen_serial, true, &rows, weights, self.geo, self.inv4s2, None);
        rt.span = (start, end);
        self.seen_serial += 1;
        if self.known.iter().filter(|k| k.seen).count() >= self.seen_cap
            && let Some(oldest) = self.known.iter().position(|k| k.seen)
        {
            self.known.remove(oldest);
        }
        self.known.push(rt);
        let kidx = self.known.len() - 1;
        self.catch_up(kidx);
        true
    }

    /// Brings a new known runtime's window sums up to date from the frames in the ring.
    fn catch_up(&mut self, kidx: usize) {
        let geo = self.geo;
        let t_end = self.t;
        let from = t_end.saturating_sub(2 * geo.window + geo.embedding_span() + 2);
        for t in from..t_end {
            self.update_known(kidx, t);
        }
    }

    /// The known or seen runtime behind a state.
    fn runtime(&self, s: SegmentState) -> Option<&KnownRuntime> {
        match s {
            SegmentState::Known(id) => self.known.iter().find(|k| !k.seen && k.id == id),
            SegmentState::Seen(id) => self.known.iter().find(|k| k.seen && k.id == id),
            _ => None,
        }
    }

    fn flush(&mut self, decided_at: usize, out: &mut Vec<SegmentBoundary>) {
        let pending = std::mem::take(&mut self.candidates);
        for c in &pending {
            self.commit(*c, decided_at, out);
        }
        self.candidates = pending;
        self.candidates.clear();
        let verifying = std::mem::take(&mut self.verifying);
        for c in &verifying {
            self.verify(*c, decided_at, out);
        }
        self.verifying = verifying;
        self.verifying.clear();
        self.reset_stream();
    }

    /// Integrated squared distance between two states' normalised densities (for reporting).
    fn state_distance(&mut self, a: SegmentState, b: SegmentState) -> f64 {
        let d = self.geo.embedding * self.dim;
        let weights: Vec<f64> = [b, a]
            .iter()
            .find_map(|s| self.runtime(*s).map(|k| k.weights.clone()))
            .unwrap_or_else(|| vec![1.0; self.dim]);
        let mut pa = std::mem::take(&mut self.scratch_a);
        let mut pb = std::mem::take(&mut self.scratch_b);
        let ok = self.points_of(a, &mut pa) && self.points_of(b, &mut pb);
        // The report needs no more than 32 points a side (evenly thinned).
        for p in [&mut pa, &mut pb] {
            let n = p.len() / d;
            if n > 32 {
                let kept: Vec<f64> = (0..32).flat_map(|k| p[(k * n / 32) * d..(k * n / 32 + 1) * d].to_vec()).collect();
                *p = kept;
            }
        }
        let r = if ok && !pa.is_empty() && !pb.is_empty() {
            let ew = |u: &[f64], v: &[f64]| {
                let mut e = 0.0;
                for (i, (x, y)) in u.iter().zip(v).enumerate() {
                    let diff = x - y;
                    e += weights[i % self.dim] * diff * diff;
                }
                (-e * self.inv4s2).exp()
            };
            let sum = |p: &[f64], q: &[f64]| {
                let mut s = 0.0;
                for u in p.chunks_exact(d) {
                    for v in q.chunks_exact(d) {
                        s += ew(u, v);
                    }
                }
                s
            };
            let (na, nb) = ((pa.len() / d) as f64, (pb.len() / d) as f64);
            (sum(&pa, &pa) / (na * na) - 2.0 * sum(&pa, &pb) / (na * nb) + sum(&pb, &pb) / (nb * nb)).clamp(0.0, 2.0)
        } else {
            0.0
        };
        self.scratch_a = pa;
        self.scratch_b = pb;
        r
    }

    /// The embedded points of a state, if still available.
    fn points_of(&self, s: SegmentState, out: &mut Vec<f64>) -> bool {
        out.clear();
        match s {
            SegmentState::Window(f) => {
                let lag0 = self.geo.embedding_span();
                let w = self.geo.window;
                if self.t < 1 || f + 1 < w + lag0 || f >= self.t || self.t - 1 - (f + 1 - w - lag0) >= self.raw_cap {
                    return false;
                }
                for i in f + 1 - w..=f {
                    for j in 0..self.geo.embedding {
                        out.extend_from_slice(self.frame(i - j * self.geo.delay));
                    }
                }
                true
            }
            SegmentState::Known(_) | SegmentState::Seen(_) => match self.runtime(s) {
                Some(k) => {
                    out.extend_from_slice(&k.points);
                    true
                }
                None => false,
            },
            SegmentState::Unassigned => false,
        }
    }
}

impl KnownRuntime {
    /// A runtime from standardised frames of the primitive (in time order) and its channel weights;
    /// decoding state carried over from `old` (a state being rebuilt), else inactive.
    fn build(
        id: u64,
        seen: bool,
        z: &[&[f64]],
        weights: Vec<f64>,
        geo: KlGeometry,
        inv4s2: f64,
        old: Option<&KnownRuntime>,
    ) -> Self {
        let (w, lag0) = (geo.window, geo.embedding_span());
        let dim = weights.len();
        let d = geo.embedding * dim;
        // Embedded points, evenly thinned to at most W (Kulić's known states hold L points).
        let available = z.len() - lag0;
        let n = available.min(w);
        let mut points = Vec::with_capacity(n * d);
        for p in 0..n {
            let i = lag0 + (p * available) / n;
            for j in 0..geo.embedding {
                points.extend_from_slice(z[i - j * geo.delay]);
            }
        }
        let mut self_sum = 0.0;
        for a in points.chunks_exact(d) {
            for b in points.chunks_exact(d) {
                let mut e = 0.0;
                for (c, (x, y)) in a.iter().zip(b).enumerate() {
                    e += weights[c % dim] * (x - y) * (x - y);
                }
                self_sum += (-e * inv4s2).exp();
            }
        }
        let embedded_weights: Vec<f64> = (0..d).map(|c| weights[c % dim]).collect();
        Self {
            id,
            seen,
            span: (0, 0),
            embedded_weights,
            weights,
            points,
            n,
            self_term: self_sum / (n * n) as f64,
            d2w: vec![0.0; (lag0 + 1) * w],
            kw: vec![0.0; (w + 1) * w],
            window_self: 0.0,
            cross: vec![0.0; w],
            cross_terms: vec![0.0; n],
            cost: old.map_or(0.0, |o| o.cost),
            entry: old.map_or(0, |o| o.entry),
            active: old.is_some_and(|o| o.active),
        }
    }

    /// The decoder state this runtime stands for.
    fn state(&self) -> SegmentState {
        if self.seen { SegmentState::Seen(self.id) } else { SegmentState::Known(self.id) }
    }

    fn distance(&self, w: usize) -> f64 {
        let cross: f64 = self.cross.iter().sum();
        let wf = w as f64;
        let n = self.n as f64;
        (self.self_term - 2.0 * cross / (n * wf) + self.window_self / (wf * wf)).max(0.0)
    }
}

/// Kohlmorgen-Lemm on-line segmenter with known-state scaffolding; see the module docs.
#[derive(Debug, Clone)]
pub struct KlSegmenter {
    config: KlConfig,
    geo: KlGeometry,
    dim: usize,
    calibration: Option<KlCalibration>,
    /// Raw frames buffered before calibration (flat).
    warm: Vec<f64>,
    core: Option<Core>,
    known: Vec<KnownState>,
    frames: usize,
    scratch: Vec<f64>,
}

fn frames_of(seconds: f64, rate: f64, min: usize) -> usize {
    ((seconds * rate).round() as usize).max(min)
}

impl KlSegmenter {
    /// A segmenter for `dim`-channel frames; calibrates itself over the warm-up.
    pub fn new(dim: usize, config: KlConfig) -> Result<Self> {
        let bad = |what: &str| Err(SegmentError::Config(what.to_string()));
        if dim == 0 {
            return bad("frames need at least one channel");
        }
        if !(config.rate.is_finite() && config.rate > 0.0) {
            return bad("rate must be positive");
        }
        if config.embedding == 0 {
            return bad("embedding dimension must be at least 1");
        }
        for (name, v) in [("delay", config.delay), ("window", config.window), ("history", config.history)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SegmentError::Config(format!("{name} must be positive, got {v}")));
            }
        }
        for (name, v) in
            [("commit", config.commit), ("warmup", config.warmup), ("min_segment", config.min_segment.unwrap_or(0.0))]
        {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SegmentError::Config(format!("{name} must be non-negative, got {v}")));
            }
        }
        if !(config.known_switch_factor > 0.0 && config.known_switch_factor <= 1.0) {
            return bad("known_switch_factor must be in (0, 1]");
        }
        if !(config.switch_cost_quantile > 0.0 && config.switch_cost_quantile <= 1.0) {
            return bad("switch_cost_quantile must be in (0, 1]");
        }
        if !(config.switch_cost_scale.is_finite() && config.switch_cost_scale > 0.0) {
            return bad("switch_cost_scale must be positive");
        }
        if !(config.sigma_scale.is_finite() && config.sigma_scale > 0.0) {
            return bad("sigma_scale must be positive");
        }
        if let Some(s) = config.sigma
            && !(s.is_finite() && s > 0.0)
        {
            return bad("sigma must be positive");
        }
        if let Some(c) = config.switch_cost
            && !(c.is_finite() && c > 0.0)
        {
            return bad("switch_cost must be positive");
        }
        if !(config.inactive_weight.is_finite() && config.inactive_weight >= 0.0) {
            return bad("inactive_weight must be non-negative");
        }
        if !(config.verify_block.is_finite() && config.verify_block >= 0.0 && config.verify_block <= config.history) {
            return bad("verify_block must be between 0 and the history length");
        }
        if !(config.verify_threshold.is_finite() && config.verify_threshold >= 0.0) {
            return bad("verify_threshold must be non-negative");
        }
        if !(config.seen_min_length.is_finite()
            && config.seen_min_length >= 0.0
            && config.seen_max_length.is_finite()
            && config.seen_max_length >= config.seen_min_length)
        {
            return bad("need 0 <= seen_min_length <= seen_max_length");
        }
        let delay = frames_of(config.delay, config.rate, 1);
        let window = frames_of(config.window, config.rate, 2);
        let history = frames_of(config.history, config.rate, 2);
        let span = (config.embedding - 1) * delay;
        let geo = KlGeometry {
            embedding: config.embedding,
            delay,
            window,
            history,
            commit: frames_of(config.commit, config.rate, 0),
            warmup: frames_of(config.warmup, config.rate, 0).max(span + 2 * window),
            boundary_lag: config.boundary_lag.unwrap_or((span + window - 1) / 2),
            min_segment: config.min_segment.map_or(window, |m| (m * config.rate).round() as usize),
            verify_block: (config.verify_block * config.rate).round() as usize,
        };
        Ok(Self {
            config,
            geo,
            dim,
            calibration: None,
            warm: Vec::with_capacity(geo.warmup * dim),
            core: None,
            known: Vec::new(),
            frames: 0,
            scratch: vec![0.0; dim],
        })
    }

    /// A segmenter that skips the warm-up and uses `calibration` (for instance the one of an earlier
    /// run, so that successive epochs see the same scale).
    pub fn with_calibration(dim: usize, config: KlConfig, calibration: KlCalibration) -> Result<Self> {
        if calibration.standardizer.dim() != dim {
            return Err(SegmentError::Config(format!(
                "calibration has {} channels, frames have {dim}",
                calibration.standardizer.dim()
            )));
        }
        if !(calibration.sigma.is_finite()
            && calibration.sigma > 0.0
            && calibration.switch_cost.is_finite()
            && calibration.switch_cost > 0.0)
            || calibration.standardizer.scale.iter().any(|s| !(s.is_finite() && *s > 0.0))
            || calibration.standardizer.mean.iter().any(|m| !m.is_finite())
            || calibration.verify_gamma.is_some_and(|g| !(g.is_finite() && g > 0.0))
        {
            return Err(SegmentError::Config("calibration values must be finite and positive".into()));
        }
        let mut s = Self::new(dim, config)?;
        s.install(calibration)?;
        Ok(s)
    }

    /// The configuration.
    pub fn config(&self) -> &KlConfig {
        &self.config
    }

    /// Frame counts derived from the configuration.
    pub fn geometry(&self) -> KlGeometry {
        self.geo
    }

    /// The calibration in use, once the warm-up is over (or as given).
    pub fn calibration(&self) -> Option<&KlCalibration> {
        self.calibration.as_ref()
    }

    /// Bytes held by the segmenter's buffers: fixed once calibrated and the seen states are full,
    /// whatever the stream length.
    pub fn memory_bytes(&self) -> usize {
        let f = std::mem::size_of::<f64>();
        let core = self.core.as_ref().map_or(0, |c| {
            (c.raw.capacity()
                + c.d2.capacity()
                + c.k.capacity()
                + c.g.capacity()
                + c.self_sum.capacity()
                + c.cost.capacity()
                + c.cross.capacity()
                + c.optimum.capacity()
                + c.xt.capacity()
                + c.scratch_a.capacity()
                + c.scratch_b.capacity())
                * f
                + c.entry.capacity() * std::mem::size_of::<usize>()
                + c.best.capacity() * std::mem::size_of::<BestRecord>()
                + (c.candidates.capacity() + c.scratch_candidates.capacity() + c.verifying.capacity())
                    * std::mem::size_of::<Candidate>()
                + c.run_starts.capacity() * std::mem::size_of::<usize>()
                + c.known
                    .iter()
                    .map(|k| {
                        (k.weights.capacity()
                            + k.embedded_weights.capacity()
                            + k.points.capacity()
                            + k.d2w.capacity()
                            + k.kw.capacity()
                            + k.cross.capacity()
                            + k.cross_terms.capacity())
                            * f
                    })
                    .sum::<usize>()
        });
        core + (self.warm.capacity() + self.scratch.capacity()) * f
    }

    /// Seen states held now (at most `seen_states`).
    pub fn seen_count(&self) -> usize {
        self.core.as_ref().map_or(0, |c| c.known.iter().filter(|k| k.seen).count())
    }

    /// The seen states held now, oldest first: their ids (as in [`SegmentState::Seen`]) and the
    /// frames `[start, end)` each was made from, in the stream that made it (frame 0 is that
    /// stream's first). For inspecting what the segmenter remembers.
    pub fn seen_spans(&self) -> Vec<(u64, usize, usize)> {
        self.core
            .as_ref()
            .map_or_else(Vec::new, |c| c.known.iter().filter(|k| k.seen).map(|k| (k.id, k.span.0, k.span.1)).collect())
    }

    /// Switches of the path that the verification dropped since the segmenter was made (the
    /// difference between the decoder's committed switches and the reported boundaries).
    pub fn rejected_switches(&self) -> usize {
        self.core.as_ref().map_or(0, |c| c.rejected)
    }

    /// Known states as given by the caller.
    pub fn known_states(&self) -> &[KnownState] {
        &self.known
    }

    /// Standardised embedded points (`n × m·D`, row-major) and channel weights of each known state, in
    /// the order given; empty before calibration.
    pub fn known_models(&self) -> Vec<(u64, Vec<f64>, Vec<f64>)> {
        match &self.core {
            Some(core) => {
                core.known.iter().filter(|k| !k.seen).map(|k| (k.id, k.points.clone(), k.weights.clone())).collect()
            }
            None => Vec::new(),
        }
    }

    /// Replaces the known states. A state whose id was known before keeps its place in the current
    /// path (its density is rebuilt); new ones can be entered from the next frame. Checked before
    /// anything changes: on error the old states stay.
    pub fn set_known_states(&mut self, states: Vec<KnownState>) -> Result<()> {
        for (i, s) in states.iter().enumerate() {
            if states[..i].iter().any(|o| o.id == s.id) {
                return Err(SegmentError::KnownState { id: s.id, reason: "duplicate id".into() });
            }
            let need = self.geo.embedding_span() + 1;
            if s.frames.len() < need {
                return Err(SegmentError::KnownState {
                    id: s.id,
                    reason: format!("{} frames, at least {need} needed for one embedded point", s.frames.len()),
                });
            }
            for (j, f) in s.frames.iter().enumerate() {
                if let Err(e) = check_frame(f, self.dim, j) {
                    return Err(SegmentError::KnownState { id: s.id, reason: e.to_string() });
                }
            }
            if let Some(w) = &s.weights
                && (w.len() != self.dim
                    || w.iter().any(|x| !(x.is_finite() && *x >= 0.0))
                    || w.iter().all(|x| *x == 0.0))
            {
                return Err(SegmentError::KnownState {
                    id: s.id,
                    reason: format!("weights must be {} finite non-negative values, not all zero", self.dim),
                });
            }
        }
        // States given again unchanged keep their running sums as they are.
        let reuse: Vec<u64> = states.iter().filter(|s| self.known.iter().any(|o| o == *s)).map(|s| s.id).collect();
        self.known = states;
        if self.core.is_some() {
            self.rebuild_known(&reuse);
        }
        Ok(())
    }

    fn rebuild_known(&mut self, reuse: &[u64]) {
        let Some(cal) = self.calibration.clone() else { return };
        let core = self.core.as_mut().expect("calibrated");
        let geo = self.geo;
        let (dim, first) = (self.dim, geo.first_window());
        let mut fresh = Vec::with_capacity(self.known.len());
        let mut rebuilt = Vec::new();
        for ks in &self.known {
            let old = core.known.iter().find(|k| !k.seen && k.id == ks.id);
            if reuse.contains(&ks.id)
                && let Some(old) = old
            {
                fresh.push(old.clone());
                continue;
            }
            rebuilt.push(fresh.len());
            let z: Vec<Vec<f64>> = ks
                .frames
                .iter()
                .map(|f| {
                    let mut o = vec![0.0; dim];
                    cal.standardizer.apply(f, &mut o);
                    o
                })
                .collect();
            let weights = match &ks.weights {
                Some(w) => normalise_weights(w.clone()),
                None => activity_weights(&z, self.config.activity_threshold, self.config.inactive_weight),
            };
            let rows: Vec<&[f64]> = z.iter().map(Vec::as_slice).collect();
            let mut rt = KnownRuntime::build(ks.id, false, &rows, weights, geo, core.inv4s2, old);
            rt.active &= core.t > first;
            fresh.push(rt);
        }
        // Seen states stay as they are, after the caller's.
        fresh.extend(core.known.iter().filter(|k| k.seen).cloned());
        core.known = fresh;
        for kidx in rebuilt {
            core.catch_up(kidx);
        }
    }

    fn install(&mut self, calibration: KlCalibration) -> Result<()> {
        let mut core =
            Core::new(self.geo, self.dim, calibration.sigma, calibration.switch_cost, self.config.known_switch_factor);
        core.retrospective = self.config.retrospective;
        core.seen_cap = self.config.seen_states;
        core.seen_runs = self.config.seen_runs;
        core.short_heads = self.config.seen_short_heads;
        core.run_starts = Vec::with_capacity(self.config.seen_runs);
        core.seen_min = (self.config.seen_min_length * self.config.rate).round() as usize;
        core.seen_max = (self.config.seen_max_length * self.config.rate).round() as usize;
        core.activity = (self.config.activity_threshold, self.config.inactive_weight);
        if self.geo.verify_block > 0 {
            core.verify_gamma = calibration.verify_gamma.unwrap_or(0.0);
            core.verify_threshold = self.config.verify_threshold;
        }
        self.calibration = Some(calibration);
        self.core = Some(core);
        self.rebuild_known(&[]);
        Ok(())
    }

    /// Estimates the calibration from the buffered warm-up frames.
    fn calibrate(&self) -> KlCalibration {
        let dim = self.dim;
        let n = self.warm.len() / dim;
        let standardizer = Standardizer::fit(self.warm.chunks_exact(dim), dim, self.config.scaling);
        let mut z = vec![0.0; self.warm.len()];
        for (src, dst) in self.warm.chunks_exact(dim).zip(z.chunks_exact_mut(dim)) {
            standardizer.apply(src, dst);
        }
        let geo = self.geo;
        let lag0 = geo.embedding_span();
        let sigma = match self.config.sigma {
            Some(s) => s,
            None => nearest_neighbour_sigma(&z, dim, geo, self.config.rate) * self.config.sigma_scale,
        };
        let switch_cost = match self.config.switch_cost {
            Some(c) => c,
            None => {
                let inv4s2 = 1.0 / (4.0 * sigma * sigma);
                let w = geo.window;
                let first = lag0 + 2 * w - 1;
                let mut ds = Vec::new();
                if n > first {
                    let stride = ((n - first) / 64).max(1);
                    let mut t = first;
                    while t < n {
                        ds.push(window_distance(&z, dim, geo, t, t - w, inv4s2));
                        t += stride;
                    }
                }
                ds.sort_by(f64::total_cmp);
                let q = if ds.is_empty() {
                    0.0
                } else {
                    ds[((ds.len() - 1) as f64 * self.config.switch_cost_quantile).round() as usize]
                };
                (self.config.switch_cost_scale * w as f64 * q).max(1e-6 * w as f64)
            }
        };
        let verify_gamma = median_sq_distance(&z, dim, geo, self.config.rate).map(|h2| 0.5 / h2);
        KlCalibration { standardizer, sigma, switch_cost, verify_gamma }
    }

    /// Calibrates from the buffer (if needed) and replays it.
    fn finish_warmup(&mut self, decided_at: usize, out: &mut Vec<SegmentBoundary>) {
        if self.core.is_none() {
            let cal = self.calibrate();
            self.install(cal).expect("calibration from data is valid");
        }
        let warm = std::mem::take(&mut self.warm);
        let core = self.core.as_mut().expect("calibrated");
        let cal = self.calibration.as_ref().expect("calibrated");
        for f in warm.chunks_exact(self.dim) {
            cal.standardizer.apply(f, &mut self.scratch);
            core.step(&self.scratch, decided_at, out);
        }
        self.warm = warm;
        self.warm.clear();
    }
}

impl Segmenter for KlSegmenter {
    fn dim(&self) -> usize {
        self.dim
    }

    fn frames(&self) -> usize {
        self.frames
    }

    fn push(&mut self, frame: &[f64], out: &mut Vec<SegmentBoundary>) -> Result<()> {
        check_frame(frame, self.dim, self.frames)?;
        let index = self.frames;
        self.frames += 1;
        match (&mut self.core, &self.calibration) {
            (Some(core), Some(cal)) if self.warm.is_empty() => {
                cal.standardizer.apply(frame, &mut self.scratch);
                core.step(&self.scratch, index, out);
            }
            _ => {
                self.warm.extend_from_slice(frame);
                if self.warm.len() / self.dim >= self.geo.warmup {
                    self.finish_warmup(index, out);
                }
            }
        }
        Ok(())
    }

    fn flush(&mut self, out: &mut Vec<SegmentBoundary>) {
        let last = self.frames.saturating_sub(1);
        if !self.warm.is_empty() {
            self.finish_warmup(last, out);
        }
        if let Some(core) = &mut self.core {
            core.flush(last, out);
        }
        self.frames = 0;
    }
}

/// Weights scaled to mean 1.
fn normalise_weights(mut w: Vec<f64>) -> Vec<f64> {
    let mean = w.iter().sum::<f64>() / w.len() as f64;
    if mean > 0.0 {
        w.iter_mut().for_each(|x| *x /= mean);
    }
    w
}

/// Per-channel weights from activity in standardised frames: 1 for channels whose variance reaches
/// `threshold` times the mean variance, `inactive` otherwise, scaled to mean 1.
pub fn activity_weights<F: AsRef<[f64]>>(frames: &[F], threshold: f64, inactive: f64) -> Vec<f64> {
    let dim = frames.first().map_or(0, |f| f.as_ref().len());
    let n = frames.len() as f64;
    let var: Vec<f64> = (0..dim)
        .map(|c| {
            let mean = frames.iter().map(|f| f.as_ref()[c]).sum::<f64>() / n;
            frames.iter().map(|f| (f.as_ref()[c] - mean).powi(2)).sum::<f64>() / n
        })
        .collect();
    let mean_var = var.iter().sum::<f64>() / dim.max(1) as f64;
    if mean_var.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return vec![1.0; dim];
    }
    normalise_weights(var.iter().map(|&v| if v >= threshold * mean_var { 1.0 } else { inactive }).collect())
}

/// Squared distance between embedded points `i` and `j` of standardised flat frames `z`.
fn embedded_sq(z: &[f64], dim: usize, geo: KlGeometry, i: usize, j: usize) -> f64 {
    let mut e = 0.0;
    for k in 0..geo.embedding {
        let a = &z[(i - k * geo.delay) * dim..][..dim];
        let b = &z[(j - k * geo.delay) * dim..][..dim];
        for c in 0..dim {
            e += (a[c] - b[c]) * (a[c] - b[c]);
        }
    }
    e
}

/// `d(p_a, p_b)` computed directly (O(W²·d)), for calibration.
pub(crate) fn window_distance(z: &[f64], dim: usize, geo: KlGeometry, a: usize, b: usize, inv4s2: f64) -> f64 {
    let w = geo.window;
    let s = |x: usize, y: usize| {
        let mut s = 0.0;
        for i in 0..w {
            for j in 0..w {
                s += (-embedded_sq(z, dim, geo, x - i, y - j) * inv4s2).exp();
            }
        }
        s
    };
    ((s(a, a) - 2.0 * s(a, b) + s(b, b)) / (w * w) as f64).max(0.0)
}

/// Warm-up points thinned to about 20 Hz (at most 400), as frame indices of `z`.
fn thinned_points(n: usize, geo: KlGeometry, rate: f64) -> Vec<usize> {
    let lag0 = geo.embedding_span();
    if n <= lag0 + 1 {
        return Vec::new();
    }
    let mut stride = ((rate / 20.0).round() as usize).max(1);
    while (n - lag0) / stride > 400 {
        stride += 1;
    }
    (lag0..n).step_by(stride).collect()
}

/// The median squared distance between thinned warm-up embedded points (the bandwidth of the
/// verification kernel); `None` when the warm-up holds fewer than two distinct points.
fn median_sq_distance(z: &[f64], dim: usize, geo: KlGeometry, rate: f64) -> Option<f64> {
    let idx = thinned_points(z.len() / dim, geo, rate);
    let mut d: Vec<f64> = Vec::with_capacity(idx.len() * idx.len().saturating_sub(1) / 2);
    for (a, &i) in idx.iter().enumerate() {
        for &j in &idx[..a] {
            d.push(embedded_sq(z, dim, geo, i, j));
        }
    }
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    (m.is_finite() && *m > 0.0).then_some(*m)
}

/// Kohlmorgen and Lemm's σ: the mean distance of each embedded point to its `d` nearest neighbours,
/// over warm-up points thinned to about 20 Hz (at most 400).
fn nearest_neighbour_sigma(z: &[f64], dim: usize, geo: KlGeometry, rate: f64) -> f64 {
    let idx = thinned_points(z.len() / dim, geo, rate);
    if idx.len() < 2 {
        return 1.0;
    }
    let k = (geo.embedding * dim).min(idx.len() / 4).max(1);
    let mut total = 0.0;
    let mut dists = Vec::with_capacity(idx.len());
    for &i in &idx {
        dists.clear();
        dists.extend(idx.iter().filter(|&&j| j != i).map(|&j| embedded_sq(z, dim, geo, i, j).sqrt()));
        dists.select_nth_unstable_by(k - 1, f64::total_cmp);
        total += dists[..k].iter().sum::<f64>() / k as f64;
    }
    let sigma = total / idx.len() as f64;
    if sigma.is_finite() && sigma > 0.0 { sigma } else { 1.0 }
}

/// `|a - b|²`: four independent sums over groups of four channels, added as `(s₀ + s₂) + (s₁ + s₃)`,
/// then the remaining channels. In AVX2 where the processor has it (one vector holds the four sums;
/// the same operations in the same order, so the same result).
#[inline(always)]
fn sq_dist(a: &[f64], b: &[f64]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor has AVX2 (checked just above).
        return unsafe { dist_avx2::<false>(a, b, &[]) };
    }
    sq_dist_portable(a, b)
}

/// [`sq_dist`] on any processor.
#[inline(always)]
fn sq_dist_portable(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail = sq_dist_tail(ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            let d = x[k] - y[k];
            acc[k] += d * d;
        }
    }
    (acc[0] + acc[2]) + (acc[1] + acc[3]) + tail
}

/// `Σ w_c (a_c - b_c)²`, summed as in [`sq_dist`].
#[inline(always)]
fn weighted_sq_dist(a: &[f64], b: &[f64], w: &[f64]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor has AVX2 (checked just above).
        return unsafe { dist_avx2::<true>(a, b, w) };
    }
    weighted_sq_dist_portable(a, b, w)
}

/// [`weighted_sq_dist`] on any processor.
#[inline(always)]
fn weighted_sq_dist_portable(a: &[f64], b: &[f64], w: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let (ca, cb, cw) = (a.chunks_exact(4), b.chunks_exact(4), w.chunks_exact(4));
    let tail = weighted_sq_dist_tail(ca.remainder(), cb.remainder(), cw.remainder());
    for ((x, y), w) in ca.zip(cb).zip(cw) {
        for k in 0..4 {
            let d = x[k] - y[k];
            acc[k] += w[k] * d * d;
        }
    }
    (acc[0] + acc[2]) + (acc[1] + acc[3]) + tail
}

/// The channels after the last group of four, of [`sq_dist`].
#[inline(always)]
fn sq_dist_tail(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// The channels after the last group of four, of [`weighted_sq_dist`].
#[inline(always)]
fn weighted_sq_dist_tail(a: &[f64], b: &[f64], w: &[f64]) -> f64 {
    a.iter().zip(b).zip(w).map(|((x, y), w)| w * (x - y) * (x - y)).sum()
}

/// [`sq_dist`] (`WEIGHTED = false`, `w` unused) or [`weighted_sq_dist`] of `shared` against four
/// others, each summed exactly as alone; in AVX2 the four sums run side by side, so that they do
/// not wait on each other.
#[inline(always)]
fn dists4<const WEIGHTED: bool>(shared: &[f64], others: [&[f64]; 4], w: &[f64]) -> [f64; 4] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor has AVX2 (checked just above).
        return unsafe { dists4_avx2::<WEIGHTED>(shared, others, w) };
    }
    others.map(|o| if WEIGHTED { weighted_sq_dist(shared, o, w) } else { sq_dist(shared, o) })
}

/// [`sq_dist`] (`WEIGHTED = false`, `w` unused) or [`weighted_sq_dist`] of `shared` against
/// `other(i)` for every `i < out.len()`, into `out`: four at a time ([`dists4`]), the rest one by
/// one, every value summed exactly as alone.
#[inline(always)]
fn dists_to<'a, const WEIGHTED: bool>(shared: &[f64], other: impl Fn(usize) -> &'a [f64], w: &[f64], out: &mut [f64]) {
    let done = out.len() / 4 * 4;
    for (q, four) in out[..done].chunks_exact_mut(4).enumerate() {
        four.copy_from_slice(&dists4::<WEIGHTED>(shared, std::array::from_fn(|k| other(4 * q + k)), w));
    }
    for (i, d) in out.iter_mut().enumerate().skip(done) {
        *d = if WEIGHTED { weighted_sq_dist(shared, other(i), w) } else { sq_dist(shared, other(i)) };
    }
}

/// [`dists4`] in AVX2: four accumulators, lane `k` of each the portable code's `acc[k]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn dists4_avx2<const WEIGHTED: bool>(shared: &[f64], others: [&[f64]; 4], w: &[f64]) -> [f64; 4] {
    use std::arch::x86_64::*;
    let len = shared.len();
    assert!(others.iter().all(|o| o.len() >= len) && (!WEIGHTED || w.len() >= len));
    let groups = len / 4;
    let mut acc = [_mm256_setzero_pd(); 4];
    for g in 0..groups {
        // SAFETY: `4 g + 3 < len`, and every other operand is at least as long (asserted above).
        unsafe {
            let x = _mm256_loadu_pd(shared.as_ptr().add(4 * g));
            let wg = if WEIGHTED { _mm256_loadu_pd(w.as_ptr().add(4 * g)) } else { x };
            for (a, o) in acc.iter_mut().zip(&others) {
                let d = _mm256_sub_pd(x, _mm256_loadu_pd(o.as_ptr().add(4 * g)));
                let t = if WEIGHTED { _mm256_mul_pd(wg, d) } else { d };
                *a = _mm256_add_pd(*a, _mm256_mul_pd(t, d));
            }
        }
    }
    let n = 4 * groups;
    let mut out = [0.0f64; 4];
    for ((r, a), o) in out.iter_mut().zip(acc).zip(&others) {
        let tail = if WEIGHTED {
            weighted_sq_dist_tail(&shared[n..], &o[n..len], &w[n..len])
        } else {
            sq_dist_tail(&shared[n..], &o[n..len])
        };
        let pair = _mm_add_pd(_mm256_castpd256_pd128(a), _mm256_extractf128_pd::<1>(a));
        let mut lanes = [0.0f64; 2];
        // SAFETY: `lanes` holds two values.
        unsafe { _mm_storeu_pd(lanes.as_mut_ptr(), pair) };
        *r = lanes[0] + lanes[1] + tail;
    }
    out
}

/// [`sq_dist`] (`WEIGHTED = false`, `w` unused) or [`weighted_sq_dist`] in AVX2: lane `k` of the
/// accumulator is the portable code's `acc[k]`, updated by the same operations.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn dist_avx2<const WEIGHTED: bool>(a: &[f64], b: &[f64], w: &[f64]) -> f64 {
    use std::arch::x86_64::*;
    assert!(b.len() >= a.len() && (!WEIGHTED || w.len() >= a.len()));
    let groups = a.len() / 4;
    let mut acc = _mm256_setzero_pd();
    for g in 0..groups {
        // SAFETY: `4 g + 3 < a.len()`, and `b` and `w` are at least as long (asserted above).
        unsafe {
            let d = _mm256_sub_pd(_mm256_loadu_pd(a.as_ptr().add(4 * g)), _mm256_loadu_pd(b.as_ptr().add(4 * g)));
            let t = if WEIGHTED { _mm256_mul_pd(_mm256_loadu_pd(w.as_ptr().add(4 * g)), d) } else { d };
            acc = _mm256_add_pd(acc, _mm256_mul_pd(t, d));
        }
    }
    let n = 4 * groups;
    let tail = if WEIGHTED {
        weighted_sq_dist_tail(&a[n..], &b[n..a.len()], &w[n..a.len()])
    } else {
        sq_dist_tail(&a[n..], &b[n..a.len()])
    };
    // (acc₀ + acc₂, acc₁ + acc₃), then their sum.
    let pair = _mm_add_pd(_mm256_castpd256_pd128(acc), _mm256_extractf128_pd::<1>(acc));
    let mut lanes = [0.0f64; 2];
    // SAFETY: `lanes` holds two values.
    unsafe { _mm_storeu_pd(lanes.as_mut_ptr(), pair) };
    lanes[0] + lanes[1] + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX2 distances are the portable ones, bit for bit, alone and four at a time.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx2_distances_equal_the_portable_sums() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 * 6.0 - 3.0
        };
        for len in (0..14).chain([35, 36, 70, 72]) {
            let x: Vec<f64> = (0..len).map(|_| next()).collect();
            let w: Vec<f64> = (0..len).map(|_| next().abs()).collect();
            let others: Vec<Vec<f64>> = (0..4).map(|_| (0..len).map(|_| next()).collect()).collect();
            let refs: [&[f64]; 4] = std::array::from_fn(|k| &others[k][..]);
            // SAFETY: the processor has AVX2 (checked above).
            let (plain4, weighted4) =
                unsafe { (dists4_avx2::<false>(&x, refs, &[]), dists4_avx2::<true>(&x, refs, &w)) };
            for (k, o) in others.iter().enumerate() {
                let (plain, weighted) = (sq_dist_portable(&x, o), weighted_sq_dist_portable(&x, o, &w));
                // SAFETY: as above.
                let (plain1, weighted1) = unsafe { (dist_avx2::<false>(&x, o, &[]), dist_avx2::<true>(&x, o, &w)) };
                for (got, want) in
                    [(plain1, plain), (plain4[k], plain), (weighted1, weighted), (weighted4[k], weighted)]
                {
                    assert_eq!(got.to_bits(), want.to_bits(), "length {len}: {got} against {want}");
                }
            }
        }
    }
}
