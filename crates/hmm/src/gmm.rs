//! Gaussian mixture models with full covariances, for the time-indexed trajectory models of seed 003
//! (Luo and Berenson; Calinon and Billard): batch EM from k-means, the direct incremental EM update
//! that folds a new trajectory into a trained mixture without its old data, log densities, and
//! Gaussian mixture regression (GMR) of the remaining dimensions on the first one (time).
//!
//! Every covariance gets `reg · I` added after each M-step, so components that collapse onto few
//! points stay positive definite; responsibilities are computed in log space.

use faer::{Mat, Side};

use crate::error::{HmmError, Result};
use crate::kmeans::kmeans;

const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// A mixture of `k` full-covariance Gaussians over `dim`-dimensional points.
#[derive(Debug, Clone, PartialEq)]
pub struct Gmm {
    k: usize,
    dim: usize,
    weights: Vec<f64>,
    means: Vec<f64>,
    covars: Vec<f64>,
    /// Points the mixture has been trained on (`Σ_k Ẽ_k`), the weight of the old data in an update.
    points: f64,
    /// Lower Cholesky factors (row-major) and log normalisers of the components.
    chol: Vec<f64>,
    log_norm: Vec<f64>,
}

impl Gmm {
    /// Fits `k` components to `data` (row-major, `dim` wide) by EM from seeded k-means, `iterations`
    /// rounds, with `reg` added to every covariance's diagonal.
    pub fn fit(data: &[f64], dim: usize, k: usize, iterations: usize, reg: f64, seed: u64) -> Result<Self> {
        check_data(data, dim)?;
        let n = data.len() / dim;
        if k == 0 || n < k {
            return Err(HmmError::InvalidConfig(format!("{k} components for {n} points")));
        }
        if !(reg.is_finite() && reg > 0.0) {
            return Err(HmmError::InvalidConfig(format!("regularisation must be positive, got {reg}")));
        }
        let (_, labels) = kmeans(data, dim, k, seed, 50);
        let mut resp = vec![0.0; n * k];
        for (i, &l) in labels.iter().enumerate() {
            resp[i * k + l] = 1.0;
        }
        let mut g = Self {
            k,
            dim,
            weights: vec![1.0 / k as f64; k],
            means: vec![0.0; k * dim],
            covars: vec![0.0; k * dim * dim],
            points: n as f64,
            chol: vec![0.0; k * dim * dim],
            log_norm: vec![0.0; k],
        };
        g.m_step(data, &resp, reg, None)?;
        for _ in 0..iterations {
            g.e_step(data, &mut resp);
            g.m_step(data, &resp, reg, None)?;
        }
        Ok(g)
    }

    /// Components.
    pub fn components(&self) -> usize {
        self.k
    }

    /// Dimension of the points.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Mixing weights (k).
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// Means (k x dim, row-major).
    pub fn means(&self) -> &[f64] {
        &self.means
    }

    /// Points trained on so far.
    pub fn points(&self) -> f64 {
        self.points
    }

    /// `ln p(x)` under the mixture.
    pub fn log_density(&self, x: &[f64]) -> f64 {
        let mut terms = [0.0f64; 64];
        let mut heap;
        let t: &mut [f64] = if self.k <= 64 {
            &mut terms[..self.k]
        } else {
            heap = vec![0.0; self.k];
            &mut heap
        };
        for (c, v) in t.iter_mut().enumerate() {
            *v = self.weights[c].ln() + self.component_log_density(c, x);
        }
        log_sum_exp(t)
    }

    /// Mean log density of the rows of `data` (the geometric-mean likelihood of seed 003, in logs).
    pub fn mean_log_density(&self, data: &[f64]) -> Result<f64> {
        check_data(data, self.dim)?;
        let n = data.len() / self.dim;
        Ok(data.chunks_exact(self.dim).map(|x| self.log_density(x)).sum::<f64>() / n as f64)
    }

    /// Folds `data` into the mixture by the direct incremental EM update of Calinon and Billard
    /// (seed 003 §IV-D): the current parameters stand for the `points` seen before, weighted by
    /// their responsibilities `Ẽ⁽⁰⁾`; `iterations` rounds of E and M steps over the new points only.
    pub fn update(&mut self, data: &[f64], iterations: usize, reg: f64) -> Result<()> {
        check_data(data, self.dim)?;
        let n = data.len() / self.dim;
        let k = self.k;
        let old =
            (self.weights.iter().map(|w| w * self.points).collect::<Vec<_>>(), self.means.clone(), self.covars.clone());
        let mut resp = vec![0.0; n * k];
        for _ in 0..iterations.max(1) {
            self.e_step(data, &mut resp);
            self.m_step(data, &resp, reg, Some(&old))?;
        }
        self.points += n as f64;
        Ok(())
    }

    /// GMR: the expected value of dimensions `1..dim` given dimension 0 (time) `= t`, into `out`
    /// (`dim − 1` values).
    pub fn regress(&self, t: f64, out: &mut [f64]) {
        let (k, d) = (self.k, self.dim);
        let mut h = [0.0f64; 64];
        let mut heap;
        let h: &mut [f64] = if k <= 64 {
            &mut h[..k]
        } else {
            heap = vec![0.0; k];
            &mut heap
        };
        for c in 0..k {
            let var = self.covars[c * d * d].max(1e-300);
            let mu = self.means[c * d];
            h[c] = self.weights[c].ln() - 0.5 * ((t - mu).powi(2) / var + var.ln() + LN_2PI);
        }
        let lse = log_sum_exp(h);
        out.iter_mut().for_each(|o| *o = 0.0);
        for c in 0..k {
            let w = (h[c] - lse).exp();
            if w == 0.0 {
                continue;
            }
            let var = self.covars[c * d * d].max(1e-300);
            let dt = t - self.means[c * d];
            for j in 1..d {
                let cov_jt = self.covars[c * d * d + j * d];
                out[j - 1] += w * (self.means[c * d + j] + cov_jt / var * dt);
            }
        }
    }

    fn component_log_density(&self, c: usize, x: &[f64]) -> f64 {
        let d = self.dim;
        let l = &self.chol[c * d * d..(c + 1) * d * d];
        let mu = &self.means[c * d..(c + 1) * d];
        // Forward substitution L y = x − μ; the quadratic form is |y|².
        let mut y = [0.0f64; 128];
        let mut heap;
        let y: &mut [f64] = if d <= 128 {
            &mut y[..d]
        } else {
            heap = vec![0.0; d];
            &mut heap
        };
        let mut quad = 0.0;
        for i in 0..d {
            let mut s = x[i] - mu[i];
            for j in 0..i {
                s -= l[i * d + j] * y[j];
            }
            y[i] = s / l[i * d + i];
            quad += y[i] * y[i];
        }
        self.log_norm[c] - 0.5 * quad
    }

    fn e_step(&self, data: &[f64], resp: &mut [f64]) {
        let k = self.k;
        for (x, r) in data.chunks_exact(self.dim).zip(resp.chunks_exact_mut(k)) {
            for (c, v) in r.iter_mut().enumerate() {
                *v = self.weights[c].ln() + self.component_log_density(c, x);
            }
            let lse = log_sum_exp(r);
            for v in r.iter_mut() {
                *v = (*v - lse).exp();
            }
        }
    }

    /// M-step from responsibilities; with `old = (Ẽ⁽⁰⁾, μ⁽⁰⁾, Σ⁽⁰⁾)` the incremental update.
    fn m_step(
        &mut self,
        data: &[f64],
        resp: &[f64],
        reg: f64,
        old: Option<&(Vec<f64>, Vec<f64>, Vec<f64>)>,
    ) -> Result<()> {
        let (k, d) = (self.k, self.dim);
        let n = data.len() / d;
        let old_total: f64 = old.map_or(0.0, |o| o.0.iter().sum());
        for c in 0..k {
            let e_new: f64 = (0..n).map(|i| resp[i * k + c]).sum();
            let e_old = old.map_or(0.0, |o| o.0[c]);
            let e = e_old + e_new;
            let mut mean = vec![0.0; d];
            if let Some(o) = old {
                for j in 0..d {
                    mean[j] = e_old * o.1[c * d + j];
                }
            }
            for (i, x) in data.chunks_exact(d).enumerate() {
                let r = resp[i * k + c];
                if r != 0.0 {
                    for j in 0..d {
                        mean[j] += r * x[j];
                    }
                }
            }
            if e <= 1e-12 {
                // A component that lost every point keeps its place with a tiny weight.
                self.weights[c] = 1e-12;
                continue;
            }
            mean.iter_mut().for_each(|m| *m /= e);
            let mut cov = vec![0.0; d * d];
            if let Some(o) = old {
                for a in 0..d {
                    let da = o.1[c * d + a] - mean[a];
                    for b in 0..d {
                        let db = o.1[c * d + b] - mean[b];
                        cov[a * d + b] = e_old * (o.2[c * d * d + a * d + b] + da * db);
                    }
                }
            }
            for (i, x) in data.chunks_exact(d).enumerate() {
                let r = resp[i * k + c];
                if r == 0.0 {
                    continue;
                }
                for a in 0..d {
                    let da = r * (x[a] - mean[a]);
                    for b in 0..=a {
                        cov[a * d + b] += da * (x[b] - mean[b]);
                    }
                }
            }
            for a in 0..d {
                for b in 0..a {
                    cov[b * d + a] = cov[a * d + b];
                }
            }
            for v in cov.iter_mut() {
                *v /= e;
            }
            for a in 0..d {
                cov[a * d + a] += reg;
            }
            self.weights[c] = e / (old_total + n as f64);
            self.means[c * d..(c + 1) * d].copy_from_slice(&mean);
            self.covars[c * d * d..(c + 1) * d * d].copy_from_slice(&cov);
        }
        let s: f64 = self.weights.iter().sum();
        self.weights.iter_mut().for_each(|w| *w /= s);
        self.refresh()
    }

    fn refresh(&mut self) -> Result<()> {
        let d = self.dim;
        for c in 0..self.k {
            let m = Mat::<f64>::from_fn(d, d, |i, j| self.covars[c * d * d + i * d + j]);
            let llt = m.llt(Side::Lower).map_err(|_| HmmError::NotPositiveDefinite { state: c })?;
            let l = llt.L();
            let mut logdet = 0.0;
            for i in 0..d {
                for j in 0..d {
                    self.chol[c * d * d + i * d + j] = if j <= i { l[(i, j)] } else { 0.0 };
                }
                logdet += 2.0 * l[(i, i)].ln();
            }
            self.log_norm[c] = -0.5 * (d as f64 * LN_2PI + logdet);
        }
        Ok(())
    }
}

fn check_data(data: &[f64], dim: usize) -> Result<()> {
    if dim == 0 || data.is_empty() || !data.len().is_multiple_of(dim) {
        return Err(HmmError::Dimension { what: "GMM data", expected: dim, got: data.len() });
    }
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(HmmError::NonFinite { what: "GMM data", index: i });
    }
    Ok(())
}

fn log_sum_exp(v: &[f64]) -> f64 {
    let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs(n: usize) -> Vec<f64> {
        // Two 2-D blobs on a line through time: (t, x) with x = 2t + noise for t < 0.5, 5 - t after.
        let mut v = Vec::new();
        let mut s = 1u64;
        for i in 0..n {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let noise = ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.02;
            let t = i as f64 / n as f64;
            v.extend_from_slice(&[t, if t < 0.5 { 2.0 * t } else { 1.0 } + noise]);
        }
        v
    }

    #[test]
    fn fits_regresses_and_updates() {
        let data = blobs(400);
        let g = Gmm::fit(&data, 2, 4, 30, 1e-6, 3).unwrap();
        assert!((g.weights().iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let mut out = [0.0];
        g.regress(0.2, &mut out);
        assert!((out[0] - 0.4).abs() < 0.05, "{out:?}");
        g.regress(0.8, &mut out);
        assert!((out[0] - 1.0).abs() < 0.05, "{out:?}");
        // The fitted mixture explains its data better than a shifted copy.
        let shifted: Vec<f64> = data.iter().enumerate().map(|(i, v)| if i % 2 == 1 { v + 0.5 } else { *v }).collect();
        assert!(g.mean_log_density(&data).unwrap() > g.mean_log_density(&shifted).unwrap() + 1.0);
        // The incremental update on the same distribution keeps the regression, and counts points.
        let mut u = g.clone();
        u.update(&blobs(200), 10, 1e-6).unwrap();
        assert_eq!(u.points(), 600.0);
        u.regress(0.2, &mut out);
        assert!((out[0] - 0.4).abs() < 0.05, "{out:?}");
        // Updating with data from elsewhere moves the mixture towards it.
        let mut moved = g.clone();
        moved.update(&shifted, 10, 1e-6).unwrap();
        assert!(moved.mean_log_density(&shifted).unwrap() > g.mean_log_density(&shifted).unwrap());
        assert!(Gmm::fit(&data[..3], 2, 4, 3, 1e-6, 0).is_err());
        assert!(Gmm::fit(&[f64::NAN, 1.0], 2, 1, 3, 1e-6, 0).is_err());
    }
}
