//! Dynamic time warping between two multichannel trajectories, the prediction error of early
//! prediction (seed 003): the cheapest monotone alignment of the two frame sequences under the
//! Euclidean frame distance, optionally restricted to a Sakoe-Chiba band.
//!
//! The reported value is the alignment cost divided by the number of aligned pairs on the optimal
//! path, so it reads as a mean frame distance (in the trajectories' units) and does not grow with
//! length. O(n·m) time (O(n·band) with a band) and O(m) memory.

use crate::error::{EvalError, Result};

/// DTW alignment of `a` and `b` (row-major, `dim` channels each).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DtwAlignment {
    /// Sum of the frame distances along the optimal path.
    pub cost: f64,
    /// Pairs on the optimal path (between `max(n, m)` and `n + m - 1`).
    pub steps: usize,
}

impl DtwAlignment {
    /// Mean frame distance along the path (`cost / steps`).
    pub fn mean(&self) -> f64 {
        self.cost / self.steps as f64
    }
}

/// Aligns `a` and `b`. `band = Some(w)` allows frame `i` of `a` to meet frame `j` of `b` only when
/// they lie within `w + 1` frames of the straight line from (0, 0) to (n−1, m−1), measured along
/// either axis (a Sakoe-Chiba band around the diagonal of the two lengths; `w = 0` keeps the cells
/// the line passes through, so a path always exists); `None` is unrestricted.
pub fn dtw(a: &[f64], b: &[f64], dim: usize, band: Option<usize>) -> Result<DtwAlignment> {
    if dim == 0 || !a.len().is_multiple_of(dim) || !b.len().is_multiple_of(dim) {
        return Err(EvalError::Input(format!(
            "DTW: {} and {} values are not whole {dim}-channel frames",
            a.len(),
            b.len()
        )));
    }
    let (n, m) = (a.len() / dim, b.len() / dim);
    if n == 0 || m == 0 {
        return Err(EvalError::Input("DTW of an empty trajectory".into()));
    }
    if a.iter().chain(b).any(|v| !v.is_finite()) {
        return Err(EvalError::Input("DTW: non-finite value".into()));
    }
    let dist = |i: usize, j: usize| -> f64 {
        a[i * dim..(i + 1) * dim]
            .iter()
            .zip(&b[j * dim..(j + 1) * dim])
            .map(|(x, y)| (x - y) * (x - y))
            .sum::<f64>()
            .sqrt()
    };
    let along =
        |x: usize, from: usize, to: usize| if from == 1 { 0.0 } else { x as f64 * (to - 1) as f64 / (from - 1) as f64 };
    let within = |i: usize, j: usize| {
        band.is_none_or(|w| {
            let w = w as f64 + 1.0;
            (along(i, n, m) - j as f64).abs() < w || (along(j, m, n) - i as f64).abs() < w
        })
    };
    // Rows of (cost, steps); ties prefer fewer steps.
    let inf = (f64::INFINITY, usize::MAX);
    let mut prev = vec![inf; m];
    let mut cur = vec![inf; m];
    let better = |x: (f64, usize), y: (f64, usize)| if x.0 < y.0 || (x.0 == y.0 && x.1 < y.1) { x } else { y };
    for i in 0..n {
        for j in 0..m {
            cur[j] = inf;
            if !within(i, j) {
                continue;
            }
            let d = dist(i, j);
            let best = if i == 0 && j == 0 {
                (0.0, 0)
            } else {
                let mut b = inf;
                if i > 0 {
                    b = better(b, prev[j]);
                    if j > 0 {
                        b = better(b, prev[j - 1]);
                    }
                }
                if j > 0 {
                    b = better(b, cur[j - 1]);
                }
                b
            };
            if best.0.is_finite() {
                cur[j] = (best.0 + d, best.1 + 1);
            }
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    let (cost, steps) = prev[m - 1];
    if !cost.is_finite() {
        return Err(EvalError::Input(format!("DTW: the band {band:?} admits no path between {n} and {m} frames")));
    }
    Ok(DtwAlignment { cost, steps })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn known_alignments() {
        // Identical: zero. A repeated frame aligns for free.
        let a = [0.0, 1.0, 2.0, 3.0];
        assert_eq!(dtw(&a, &a, 1, None).unwrap().cost, 0.0);
        let b = [0.0, 1.0, 1.0, 2.0, 3.0];
        let r = dtw(&a, &b, 1, None).unwrap();
        assert_eq!(r.cost, 0.0);
        assert_eq!(r.steps, 5);
        // A constant offset of 0.5 in 2-D costs 0.5·√2 per step.
        let c: Vec<f64> = [0.0, 0.0, 1.0, 1.0].iter().map(|v| v + 0.5).collect();
        let r = dtw(&[0.0, 0.0, 1.0, 1.0], &c, 2, None).unwrap();
        assert!((r.mean() - 0.5 * 2f64.sqrt()).abs() < 1e-12);
        // Hand-computed: a = (0, 2), b = (1): both frames meet b's one frame: cost 1 + 1.
        let r = dtw(&[0.0, 2.0], &[1.0], 1, None).unwrap();
        assert_eq!((r.cost, r.steps), (2.0, 2));
        // A band of 0 forces the diagonal.
        let r = dtw(&[0.0, 5.0, 0.0], &[0.0, 0.0, 5.0], 1, Some(0)).unwrap();
        assert_eq!(r.cost, 10.0);
        assert!(dtw(&[0.0, 5.0, 0.0], &[0.0, 0.0, 5.0], 1, None).unwrap().cost < 10.0);
        assert!(dtw(&[], &[1.0], 1, None).is_err());
        assert!(dtw(&[1.0, f64::NAN], &[1.0], 1, None).is_err());
        assert!(dtw(&[1.0, 2.0, 3.0], &[1.0], 2, None).is_err());
    }

    proptest! {
        #[test]
        fn symmetric_bounded_and_banded_is_never_cheaper(
            a in proptest::collection::vec(-5.0f64..5.0, 2..40),
            b in proptest::collection::vec(-5.0f64..5.0, 2..40),
            w in 0usize..6,
        ) {
            let (a, b) = (&a[..a.len() / 2 * 2], &b[..b.len() / 2 * 2]);
            let ab = dtw(a, b, 2, None).unwrap();
            let ba = dtw(b, a, 2, None).unwrap();
            prop_assert!((ab.cost - ba.cost).abs() < 1e-9);
            let (n, m) = (a.len() / 2, b.len() / 2);
            prop_assert!(ab.steps >= n.max(m) && ab.steps < n + m);
            let banded = dtw(a, b, 2, Some(w)).unwrap();
            prop_assert!(banded.cost >= ab.cost - 1e-9);
            // The diagonal-ish lock-step alignment is an upper bound when lengths are equal.
            if n == m {
                let lock: f64 = (0..n).map(|i| ((a[2*i]-b[2*i]).powi(2) + (a[2*i+1]-b[2*i+1]).powi(2)).sqrt()).sum();
                prop_assert!(ab.cost <= lock + 1e-9);
            }
        }
    }
}
