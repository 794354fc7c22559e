//! Boundary metrics shared by every segmenter compared (ours, the baseline and the ruptures peers):
//! one-to-one matching of detected to true boundaries within a tolerance, precision / recall / F1,
//! mean detection delay, and over- / under-segmentation counts.
//!
//! Matching: a detected boundary matches a true one when they are at most `tolerance` apart; each is
//! used at most once. Scanning both sorted lists and matching the earliest compatible pair gives a
//! maximum-cardinality matching (the intervals are all of one width), so the counts do not depend on
//! the order of ties.

use serde::{Deserialize, Serialize};

/// A detected boundary: where the change was placed and when the detector committed to it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Estimated change frame.
    pub frame: usize,
    /// Frame at which the detector committed (equals `frame` for off-line methods).
    pub decided_at: usize,
}

/// Counts that add across streams (micro-averaging).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BoundaryCounts {
    /// True boundaries.
    pub truth: usize,
    /// Detected boundaries.
    pub detected: usize,
    /// Matched pairs.
    pub matched: usize,
    /// Sum of detection delays of matched pairs (s): `decided_at` minus the true frame.
    pub delay_sum: f64,
    /// Sum of the absolute placement errors of matched pairs (s).
    pub offset_sum: f64,
    /// True segments cut by at least one unmatched detection.
    pub over_segmented: usize,
    /// Detected segments that contain at least one unmatched true boundary.
    pub under_segmented: usize,
}

impl std::ops::AddAssign for BoundaryCounts {
    fn add_assign(&mut self, o: Self) {
        self.truth += o.truth;
        self.detected += o.detected;
        self.matched += o.matched;
        self.delay_sum += o.delay_sum;
        self.offset_sum += o.offset_sum;
        self.over_segmented += o.over_segmented;
        self.under_segmented += o.under_segmented;
    }
}

/// Scores derived from [`BoundaryCounts`] at one tolerance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoundaryScores {
    /// Tolerance (s).
    pub tolerance: f64,
    /// The counts.
    pub counts: BoundaryCounts,
    /// Matched / detected (1 when nothing was detected and nothing was there).
    pub precision: f64,
    /// Matched / true (1 when there was nothing to find).
    pub recall: f64,
    /// Harmonic mean of precision and recall.
    pub f1: f64,
    /// Mean detection delay of matched boundaries (s); `None` without matches.
    pub mean_delay: Option<f64>,
    /// Mean absolute placement error of matched boundaries (s); `None` without matches.
    pub mean_offset: Option<f64>,
}

impl BoundaryCounts {
    /// Precision, recall, F1 and means at `tolerance`.
    pub fn scores(&self, tolerance: f64) -> BoundaryScores {
        let ratio = |a: usize, b: usize| if b == 0 { if a == 0 { 1.0 } else { 0.0 } } else { a as f64 / b as f64 };
        let precision = if self.detected == 0 && self.truth > 0 { 0.0 } else { ratio(self.matched, self.detected) };
        let recall = ratio(self.matched, self.truth);
        let f1 = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
        let mean = |s: f64| (self.matched > 0).then(|| s / self.matched as f64);
        BoundaryScores {
            tolerance,
            counts: *self,
            precision,
            recall,
            f1,
            mean_delay: mean(self.delay_sum),
            mean_offset: mean(self.offset_sum),
        }
    }
}

/// The one-to-one matching every score here uses: `(truth index, detection index)` pairs into the
/// slices as given (any order), in time order, each within `tolerance` seconds at `rate` Hz. Both
/// lists are scanned sorted (detections by frame, then decision frame; ties keep their order) and
/// the earliest compatible pair matches, which gives a matching of maximum cardinality. Exposed so
/// that a caller can split the matches, by pass of a stream for example, without matching again.
pub fn match_boundaries(truth: &[usize], detected: &[Detection], rate: f64, tolerance: f64) -> Vec<(usize, usize)> {
    let mut t: Vec<usize> = (0..truth.len()).collect();
    t.sort_by_key(|&i| truth[i]);
    let mut d: Vec<usize> = (0..detected.len()).collect();
    d.sort_by_key(|&j| (detected[j].frame, detected[j].decided_at));
    let tol = tolerance * rate;
    let mut pairs = Vec::with_capacity(t.len().min(d.len()));
    let (mut i, mut j) = (0, 0);
    while i < t.len() && j < d.len() {
        let (tf, df) = (truth[t[i]] as f64, detected[d[j]].frame as f64);
        if (tf - df).abs() <= tol {
            pairs.push((t[i], d[j]));
            i += 1;
            j += 1;
        } else if df < tf {
            j += 1;
        } else {
            i += 1;
        }
    }
    pairs
}

/// Matches `detected` to `truth` (frame indices, any order) within `tolerance` seconds at `rate` Hz
/// over a stream of `len` frames ([`match_boundaries`]), and counts.
pub fn count_boundaries(
    truth: &[usize],
    detected: &[Detection],
    rate: f64,
    tolerance: f64,
    len: usize,
) -> BoundaryCounts {
    let mut truth_matched = vec![false; truth.len()];
    let mut det_matched = vec![false; detected.len()];
    let mut counts = BoundaryCounts { truth: truth.len(), detected: detected.len(), ..Default::default() };
    for (i, j) in match_boundaries(truth, detected, rate, tolerance) {
        let (tf, d) = (truth[i] as f64, detected[j]);
        truth_matched[i] = true;
        det_matched[j] = true;
        counts.matched += 1;
        counts.delay_sum += (d.decided_at as f64 - tf) / rate;
        counts.offset_sum += (d.frame as f64 - tf).abs() / rate;
    }
    // Over-segmentation: true segments [t_k, t_{k+1}) holding an unmatched detection.
    let mut t: Vec<usize> = truth.to_vec();
    t.sort_unstable();
    let mut edges = Vec::with_capacity(t.len() + 2);
    edges.push(0);
    edges.extend(t.iter().copied());
    edges.push(len.max(t.last().map_or(0, |x| x + 1)));
    for seg in edges.windows(2) {
        if detected.iter().zip(&det_matched).any(|(x, &m)| !m && x.frame >= seg[0] && x.frame < seg[1]) {
            counts.over_segmented += 1;
        }
    }
    // Under-segmentation: detected segments holding an unmatched true boundary.
    let mut d: Vec<usize> = detected.iter().map(|x| x.frame).collect();
    d.sort_unstable();
    let mut dedges = Vec::with_capacity(d.len() + 2);
    dedges.push(0);
    dedges.extend(d.iter().copied());
    dedges.push(len.max(d.last().map_or(0, |x| x + 1)));
    for seg in dedges.windows(2) {
        if truth.iter().zip(&truth_matched).any(|(&x, &m)| !m && x >= seg[0] && x < seg[1]) {
            counts.under_segmented += 1;
        }
    }
    counts
}

/// The three tolerances every report uses (s).
pub const TOLERANCES: [f64; 3] = [0.2, 0.5, 1.0];

#[cfg(test)]
mod tests {
    use super::*;

    fn det(frames: &[usize]) -> Vec<Detection> {
        frames.iter().map(|&f| Detection { frame: f, decided_at: f + 6 }).collect()
    }

    #[test]
    fn matching_is_one_to_one_and_within_tolerance() {
        let c = count_boundaries(&[100, 200, 300], &det(&[95, 101, 260, 305]), 10.0, 1.0, 400);
        // 95 matches 100 (101 is then a spare), 260 is too far from 200 and 300, 305 matches 300.
        assert_eq!((c.matched, c.truth, c.detected), (2, 3, 4));
        let s = c.scores(1.0);
        assert!((s.precision - 0.5).abs() < 1e-12 && (s.recall - 2.0 / 3.0).abs() < 1e-12);
        assert!((s.mean_delay.unwrap() - (0.1 + 1.1) / 2.0).abs() < 1e-12);
        assert_eq!(c.over_segmented, 2, "101 cuts [100,200), 260 cuts [200,300)");
        assert_eq!(c.under_segmented, 1, "the detected segment [101,260) hides the missed 200");
    }

    #[test]
    fn empty_cases() {
        let s = count_boundaries(&[], &[], 60.0, 0.5, 100).scores(0.5);
        assert_eq!((s.precision, s.recall, s.f1), (1.0, 1.0, 1.0));
        let s = count_boundaries(&[50], &[], 60.0, 0.5, 100).scores(0.5);
        assert_eq!((s.precision, s.recall, s.f1), (0.0, 0.0, 0.0));
        let s = count_boundaries(&[], &det(&[3]), 60.0, 0.5, 100).scores(0.5);
        assert_eq!((s.precision, s.recall), (0.0, 1.0));
    }

    #[test]
    fn matches_index_the_slices_as_given() {
        // Out of order on both sides: the pairs name the caller's indices, in time order.
        let truth = [300, 100, 200];
        let found = det(&[305, 260, 101, 95]);
        let pairs = match_boundaries(&truth, &found, 10.0, 1.0);
        assert_eq!(pairs, vec![(1, 3), (0, 0)], "95 with 100, 305 with 300");
        let c = count_boundaries(&truth, &found, 10.0, 1.0, 400);
        let sorted = count_boundaries(&[100, 200, 300], &det(&[95, 101, 260, 305]), 10.0, 1.0, 400);
        assert_eq!(c, sorted);
        assert_eq!(c.matched, pairs.len());
    }

    #[test]
    fn greedy_matching_is_maximal_where_a_naive_nearest_match_is_not() {
        // Pairing each detection with its nearest truth would pair 9 with 10 and leave 0 and 19
        // unmatched; the scan pairs 0-9 and 10-19.
        let c = count_boundaries(&[0, 10], &det(&[9, 19]), 1.0, 10.0, 30);
        assert_eq!(c.matched, 2);
    }
}
