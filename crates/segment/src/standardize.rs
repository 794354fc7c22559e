//! Channel standardisation: per-channel mean and scale estimated over a warm-up, then frozen, so that
//! kernel distances weigh channels by their spread rather than by their units.

use serde::{Deserialize, Serialize};

/// How channels are scaled before distances are taken.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Scaling {
    /// Each channel divided by its own standard deviation, floored at `floor` times the root mean
    /// square of all channels' deviations, so that a channel that barely moved during the warm-up
    /// (noise only) is not blown up to unit variance.
    PerChannel {
        /// Relative floor (0 disables it).
        floor: f64,
    },
    /// Every channel divided by one scale (root mean square of the channels' deviations): keeps the
    /// relative sizes of channels that share a unit, such as joint angles.
    Pooled,
    /// Centring only; the caller's units are used as they are.
    Identity,
}

impl Default for Scaling {
    fn default() -> Self {
        Scaling::PerChannel { floor: 0.2 }
    }
}

/// A frozen affine map `(y - mean) / scale` per channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Standardizer {
    /// Channel means.
    pub mean: Vec<f64>,
    /// Channel scales (strictly positive).
    pub scale: Vec<f64>,
}

impl Standardizer {
    /// The identity map on `dim` channels.
    pub fn identity(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], scale: vec![1.0; dim] }
    }

    /// Estimates the map from `frames` (all of one dimension, finite). With fewer than two frames the
    /// scale is 1. A channel that is constant everywhere gets the floor (or 1 if everything is
    /// constant), never a zero scale.
    pub fn fit<'a>(frames: impl IntoIterator<Item = &'a [f64]>, dim: usize, scaling: Scaling) -> Self {
        // Welford per channel.
        let mut n = 0usize;
        let mut mean = vec![0.0; dim];
        let mut m2 = vec![0.0; dim];
        for f in frames {
            n += 1;
            for c in 0..dim {
                let delta = f[c] - mean[c];
                mean[c] += delta / n as f64;
                m2[c] += delta * (f[c] - mean[c]);
            }
        }
        let std: Vec<f64> =
            m2.iter().map(|&v| if n > 1 { (v / (n - 1) as f64).max(0.0).sqrt() } else { 0.0 }).collect();
        let rms = if dim > 0 { (std.iter().map(|s| s * s).sum::<f64>() / dim as f64).sqrt() } else { 0.0 };
        let pooled = if rms > 0.0 && rms.is_finite() { rms } else { 1.0 };
        if !(rms > 0.0 && rms.is_finite()) {
            return Self { mean, scale: vec![1.0; dim] };
        }
        let scale = match scaling {
            Scaling::PerChannel { floor } => std
                .iter()
                .map(|&s| {
                    let s = s.max(floor * pooled);
                    if s > 0.0 && s.is_finite() { s } else { pooled }
                })
                .collect(),
            Scaling::Pooled => vec![pooled; dim],
            Scaling::Identity => vec![1.0; dim],
        };
        Self { mean, scale }
    }

    /// Number of channels.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Adds the standardised `frame` to `acc` (for block means without a scratch row).
    pub fn accumulate(&self, frame: &[f64], acc: &mut [f64]) {
        for ((a, &y), (&m, &s)) in acc.iter_mut().zip(frame).zip(self.mean.iter().zip(&self.scale)) {
            *a += (y - m) / s;
        }
    }

    /// Writes the standardised `frame` into `out`.
    pub fn apply(&self, frame: &[f64], out: &mut [f64]) {
        for ((o, &y), (&m, &s)) in out.iter_mut().zip(frame).zip(self.mean.iter().zip(&self.scale)) {
            *o = (y - m) / s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_channels_get_a_positive_scale() {
        let frames: Vec<Vec<f64>> = (0..50).map(|i| vec![1.0, i as f64 * 0.1, 3.0]).collect();
        let s = Standardizer::fit(frames.iter().map(|f| f.as_slice()), 3, Scaling::default());
        assert!(s.scale.iter().all(|&x| x > 0.0 && x.is_finite()));
        let all_const: Vec<Vec<f64>> = (0..5).map(|_| vec![2.0, 2.0]).collect();
        let s = Standardizer::fit(all_const.iter().map(|f| f.as_slice()), 2, Scaling::default());
        assert_eq!(s.scale, vec![1.0, 1.0]);
        let mut out = [0.0; 2];
        s.apply(&[2.0, 3.0], &mut out);
        assert_eq!(out, [0.0, 1.0]);
    }

    #[test]
    fn floor_limits_amplification_of_quiet_channels() {
        let frames: Vec<Vec<f64>> = (0..100).map(|i| vec![(i as f64).sin(), 1e-6 * (i as f64).cos()]).collect();
        let s = Standardizer::fit(frames.iter().map(|f| f.as_slice()), 2, Scaling::PerChannel { floor: 0.2 });
        assert!(s.scale[1] > 0.1 * s.scale[0]);
        let p = Standardizer::fit(frames.iter().map(|f| f.as_slice()), 2, Scaling::Pooled);
        assert_eq!(p.scale[0], p.scale[1]);
    }
}
