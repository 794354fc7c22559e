//! A simple baseline segmenter: the standardised mean shift between two adjacent windows, with a
//! boundary at every local maximum above a calibrated threshold. It is what a practitioner would try
//! first, and it shares the [`Segmenter`] trait so that one harness scores both methods.
//!
//! At split point `p` the statistic is `z(p) = |mean(y[p-W..p]) - mean(y[p..p+W])|² / D` on
//! standardised channels. A boundary at `p` is reported when `z(p)` is the maximum of
//! `z[p-W..=p+W]`, exceeds the threshold, and lies at least `W` after the previous boundary; it is
//! known `2W - 1` frames after `p`. The threshold is `threshold_scale` (default 1) times the median of `z` over the
//! warm-up unless given.

use serde::{Deserialize, Serialize};

use crate::standardize::{Scaling, Standardizer};
use crate::{Result, SegmentBoundary, SegmentError, SegmentState, Segmenter, check_frame};

/// Parameters of [`WindowChangeDetector`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WindowChangeConfig {
    /// Frame rate (Hz).
    pub rate: f64,
    /// Length of each of the two windows (s).
    pub window: f64,
    /// Warm-up (s) for standardisation and threshold.
    pub warmup: f64,
    /// Channel standardisation.
    pub scaling: Scaling,
    /// Threshold on `z`; calibrated when `None`.
    pub threshold: Option<f64>,
    /// Calibrated threshold = this times the warm-up median of `z`.
    pub threshold_scale: f64,
}

impl Default for WindowChangeConfig {
    fn default() -> Self {
        Self {
            rate: 60.0,
            window: 0.5,
            warmup: 10.0,
            scaling: Scaling::default(),
            threshold: None,
            threshold_scale: 1.0,
        }
    }
}

/// The windowed mean-shift detector; see the module docs.
#[derive(Debug, Clone)]
pub struct WindowChangeDetector {
    config: WindowChangeConfig,
    dim: usize,
    w: usize,
    warmup: usize,
    standardizer: Option<Standardizer>,
    threshold: Option<f64>,
    warm: Vec<f64>,
    /// Ring of `2W` standardised frames.
    ring: Vec<f64>,
    /// Ring of `2W + 1` statistic values, by split point.
    z: Vec<f64>,
    sum_a: Vec<f64>,
    sum_b: Vec<f64>,
    t: usize,
    frames: usize,
    last: Option<usize>,
    scratch: Vec<f64>,
}

impl WindowChangeDetector {
    /// A detector for `dim`-channel frames.
    pub fn new(dim: usize, config: WindowChangeConfig) -> Result<Self> {
        if dim == 0 {
            return Err(SegmentError::Config("frames need at least one channel".into()));
        }
        if !(config.rate.is_finite() && config.rate > 0.0 && config.window.is_finite() && config.window > 0.0) {
            return Err(SegmentError::Config("rate and window must be positive".into()));
        }
        if !(config.warmup.is_finite() && config.warmup >= 0.0) {
            return Err(SegmentError::Config("warmup must be non-negative".into()));
        }
        if !(config.threshold_scale.is_finite() && config.threshold_scale > 0.0) {
            return Err(SegmentError::Config("threshold_scale must be positive".into()));
        }
        if let Some(t) = config.threshold
            && !(t.is_finite() && t > 0.0)
        {
            return Err(SegmentError::Config("threshold must be positive".into()));
        }
        let w = ((config.window * config.rate).round() as usize).max(1);
        let warmup = ((config.warmup * config.rate).round() as usize).max(4 * w + 1);
        Ok(Self {
            config,
            dim,
            w,
            warmup,
            standardizer: None,
            threshold: None,
            warm: Vec::with_capacity(warmup * dim),
            ring: vec![0.0; 2 * w * dim],
            z: vec![0.0; 2 * w + 1],
            sum_a: vec![0.0; dim],
            sum_b: vec![0.0; dim],
            t: 0,
            frames: 0,
            last: None,
            scratch: vec![0.0; dim],
        })
    }

    /// The threshold in use, once calibrated.
    pub fn threshold(&self) -> Option<f64> {
        self.threshold
    }

    fn calibrate(&mut self) {
        let dim = self.dim;
        let st = Standardizer::fit(self.warm.chunks_exact(dim), dim, self.config.scaling);
        let threshold = match self.config.threshold {
            Some(t) => t,
            None => {
                let n = self.warm.len() / dim;
                let w = self.w;
                let mut z = vec![0.0; dim];
                let mut stats = Vec::new();
                let mut a = vec![0.0; dim];
                let mut b = vec![0.0; dim];
                for p in w..=n.saturating_sub(w) {
                    a.iter_mut().for_each(|x| *x = 0.0);
                    b.iter_mut().for_each(|x| *x = 0.0);
                    for i in p - w..p {
                        st.apply(&self.warm[i * dim..(i + 1) * dim], &mut z);
                        a.iter_mut().zip(&z).for_each(|(x, y)| *x += y);
                    }
                    for i in p..p + w {
                        st.apply(&self.warm[i * dim..(i + 1) * dim], &mut z);
                        b.iter_mut().zip(&z).for_each(|(x, y)| *x += y);
                    }
                    stats.push(a.iter().zip(&b).map(|(x, y)| ((x - y) / w as f64).powi(2)).sum::<f64>() / dim as f64);
                }
                stats.sort_by(f64::total_cmp);
                let median = stats.get(stats.len() / 2).copied().unwrap_or(0.0);
                (self.config.threshold_scale * median).max(1e-9)
            }
        };
        self.standardizer = Some(st);
        self.threshold = Some(threshold);
    }

    fn step(&mut self, decided_at: usize, out: &mut Vec<SegmentBoundary>) {
        let (dim, w) = (self.dim, self.w);
        let t = self.t;
        self.t += 1;
        let slot = (t % (2 * w)) * dim;
        // Frame t enters B; frame t-W moves from B to A; frame t-2W leaves A.
        if t >= 2 * w {
            for c in 0..dim {
                self.sum_a[c] -= self.ring[slot + c];
            }
        }
        if t >= w {
            let mid = ((t - w) % (2 * w)) * dim;
            for c in 0..dim {
                let v = self.ring[mid + c];
                self.sum_b[c] -= v;
                self.sum_a[c] += v;
            }
        }
        self.ring[slot..slot + dim].copy_from_slice(&self.scratch);
        for c in 0..dim {
            self.sum_b[c] += self.scratch[c];
        }
        if t + 1 < 2 * w {
            return;
        }
        // Split point p = t - W + 1 now has both windows full.
        let p = t + 1 - w;
        let wf = w as f64;
        let z = self.sum_a.iter().zip(&self.sum_b).map(|(a, b)| ((a - b) / wf).powi(2)).sum::<f64>() / dim as f64;
        let len = self.z.len();
        self.z[p % len] = z;
        // Candidate c = p - W: its neighbourhood [c - W, c + W] is known when c - W >= W.
        if p < 3 * w {
            return;
        }
        let c = p - w;
        let zc = self.z[c % len];
        let threshold = self.threshold.expect("calibrated");
        let is_peak = (c - w..=p).all(|q| q == c || (if q < c { self.z[q % len] < zc } else { self.z[q % len] <= zc }));
        if is_peak && zc > threshold && self.last.is_none_or(|l| c >= l + w) {
            self.last = Some(c);
            out.push(SegmentBoundary {
                frame: c,
                switch_frame: c,
                decided_at,
                strength: zc / threshold,
                previous: SegmentState::Unassigned,
                next: SegmentState::Unassigned,
            });
        }
    }

    fn drain_warm(&mut self, decided_at: usize, out: &mut Vec<SegmentBoundary>) {
        if self.standardizer.is_none() {
            self.calibrate();
        }
        let warm = std::mem::take(&mut self.warm);
        for f in warm.chunks_exact(self.dim) {
            self.standardizer.as_ref().expect("calibrated").apply(f, &mut self.scratch);
            self.step(decided_at, out);
        }
        self.warm = warm;
        self.warm.clear();
    }
}

impl Segmenter for WindowChangeDetector {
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
        if let Some(st) = &self.standardizer
            && self.warm.is_empty()
        {
            st.apply(frame, &mut self.scratch);
            self.step(index, out);
        } else {
            self.warm.extend_from_slice(frame);
            if self.warm.len() / self.dim >= self.warmup {
                self.drain_warm(index, out);
            }
        }
        Ok(())
    }

    fn flush(&mut self, out: &mut Vec<SegmentBoundary>) {
        let last = self.frames.saturating_sub(1);
        if !self.warm.is_empty() {
            self.drain_warm(last, out);
        }
        self.t = 0;
        self.frames = 0;
        self.last = None;
        self.sum_a.iter_mut().for_each(|x| *x = 0.0);
        self.sum_b.iter_mut().for_each(|x| *x = 0.0);
    }
}
