//! Label-agreement metrics shared by every learner compared: purity, normalised mutual information
//! (arithmetic-mean normalisation, as scikit-learn's default), adjusted Rand index, and
//! Hungarian-matched accuracy (one-to-one matching of predicted clusters to true labels that
//! maximises agreement, as in ACA/HACA). Items whose prediction is `None` count as a cluster of
//! their own for purity/NMI/ARI and as wrong for matched accuracy.

use serde::{Deserialize, Serialize};

/// Agreement between true labels and predicted clusters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClusterScores {
    /// Items scored.
    pub items: usize,
    /// Fraction of items whose cluster's majority label is their label.
    pub purity: f64,
    /// Normalised mutual information in [0, 1].
    pub nmi: f64,
    /// Adjusted Rand index (1 = identical partitions, about 0 = chance).
    pub ari: f64,
    /// Accuracy under the best one-to-one map from clusters to labels.
    pub matched_accuracy: f64,
    /// Number of distinct predicted clusters (unassigned excluded).
    pub clusters: usize,
    /// Number of distinct true labels.
    pub labels: usize,
}

/// Contingency table: rows = true labels, columns = predicted clusters (the last column holds
/// unassigned items).
fn contingency(truth: &[usize], predicted: &[Option<u64>]) -> (Vec<Vec<f64>>, usize) {
    let mut labels: Vec<usize> = truth.to_vec();
    labels.sort_unstable();
    labels.dedup();
    let mut clusters: Vec<u64> = predicted.iter().flatten().copied().collect();
    clusters.sort_unstable();
    clusters.dedup();
    let mut table = vec![vec![0.0; clusters.len() + 1]; labels.len()];
    for (t, p) in truth.iter().zip(predicted) {
        let r = labels.binary_search(t).expect("label");
        let c = match p {
            Some(p) => clusters.binary_search(p).expect("cluster"),
            None => clusters.len(),
        };
        table[r][c] += 1.0;
    }
    (table, clusters.len())
}

/// Scores `predicted` against `truth` (same length).
pub fn cluster_scores(truth: &[usize], predicted: &[Option<u64>]) -> ClusterScores {
    assert_eq!(truth.len(), predicted.len(), "one prediction per item");
    let n = truth.len() as f64;
    let (table, n_clusters) = contingency(truth, predicted);
    if truth.is_empty() {
        return ClusterScores {
            items: 0,
            purity: 1.0,
            nmi: 1.0,
            ari: 1.0,
            matched_accuracy: 1.0,
            clusters: 0,
            labels: 0,
        };
    }
    let rows: Vec<f64> = table.iter().map(|r| r.iter().sum()).collect();
    let cols: Vec<f64> = (0..=n_clusters).map(|c| table.iter().map(|r| r[c]).sum()).collect();
    // Purity: unassigned items are never "pure".
    let purity = (0..n_clusters).map(|c| table.iter().map(|r| r[c]).fold(0.0, f64::max)).sum::<f64>() / n;
    // Mutual information with unassigned items as one more cluster.
    let mut mi = 0.0;
    for (i, r) in table.iter().enumerate() {
        for (j, &v) in r.iter().enumerate() {
            if v > 0.0 {
                mi += v / n * ((v * n) / (rows[i] * cols[j])).ln();
            }
        }
    }
    let entropy = |v: &[f64]| -v.iter().filter(|&&x| x > 0.0).map(|&x| x / n * (x / n).ln()).sum::<f64>();
    let (hu, hv) = (entropy(&rows), entropy(&cols));
    let nmi = if hu + hv > 0.0 { (2.0 * mi / (hu + hv)).clamp(0.0, 1.0) } else { 1.0 };
    // ARI.
    let c2 = |x: f64| x * (x - 1.0) / 2.0;
    let index: f64 = table.iter().flatten().map(|&v| c2(v)).sum();
    let a: f64 = rows.iter().map(|&v| c2(v)).sum();
    let b: f64 = cols.iter().map(|&v| c2(v)).sum();
    let expected = a * b / c2(n);
    let max = 0.5 * (a + b);
    let ari = if (max - expected).abs() < 1e-12 { 1.0 } else { (index - expected) / (max - expected) };
    // Hungarian matching of clusters (not the unassigned column) to labels.
    let k = table.len().max(n_clusters);
    let mut cost = vec![vec![0.0; k]; k];
    for (i, r) in table.iter().enumerate() {
        for j in 0..n_clusters {
            cost[i][j] = -r[j];
        }
    }
    let assignment = hungarian(&cost);
    let matched: f64 = assignment.iter().enumerate().map(|(i, &j)| -cost[i][j]).sum();
    ClusterScores {
        items: truth.len(),
        purity,
        nmi,
        ari,
        matched_accuracy: matched / n,
        clusters: n_clusters,
        labels: table.len(),
    }
}

/// Minimum-cost perfect assignment on a square cost matrix (Kuhn-Munkres with potentials,
/// O(n³)); returns the column of each row.
pub fn hungarian(cost: &[Vec<f64>]) -> Vec<usize> {
    let n = cost.len();
    if n == 0 {
        return Vec::new();
    }
    let inf = f64::INFINITY;
    let (mut u, mut v) = (vec![0.0; n + 1], vec![0.0; n + 1]);
    let mut p = vec![0usize; n + 1];
    let mut way = vec![0usize; n + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![inf; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = inf;
            let mut j1 = 0;
            for j in 1..=n {
                if !used[j] {
                    let cur = cost[i0 - 1][j - 1] - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut row_to_col = vec![0; n];
    for j in 1..=n {
        if p[j] > 0 {
            row_to_col[p[j] - 1] = j - 1;
        }
    }
    row_to_col
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_partitions_score_one_whatever_the_names() {
        let t = [0, 0, 1, 1, 2, 2];
        let p: Vec<Option<u64>> = [7, 7, 3, 3, 9, 9].iter().map(|&x| Some(x)).collect();
        let s = cluster_scores(&t, &p);
        assert!((s.purity - 1.0).abs() < 1e-12 && (s.nmi - 1.0).abs() < 1e-12 && (s.ari - 1.0).abs() < 1e-12);
        assert!((s.matched_accuracy - 1.0).abs() < 1e-12);
    }

    #[test]
    fn known_values() {
        // scikit-learn: adjusted_rand_score([0,0,0,1,1,1],[0,0,1,1,2,2]) = 0.24242424...,
        // normalized_mutual_info_score(...) = 0.5158037429793889.
        let t = [0, 0, 0, 1, 1, 1];
        let p: Vec<Option<u64>> = [0, 0, 1, 1, 2, 2].iter().map(|&x| Some(x)).collect();
        let s = cluster_scores(&t, &p);
        assert!((s.ari - 0.24242424242424243).abs() < 1e-12, "{}", s.ari);
        assert!((s.nmi - 0.5158037429793889).abs() < 1e-12, "{}", s.nmi);
        assert!((s.purity - 5.0 / 6.0).abs() < 1e-12);
        assert!((s.matched_accuracy - 4.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn hungarian_finds_the_optimum() {
        let c = vec![vec![4.0, 1.0, 3.0], vec![2.0, 0.0, 5.0], vec![3.0, 2.0, 2.0]];
        let a = hungarian(&c);
        let total: f64 = a.iter().enumerate().map(|(i, &j)| c[i][j]).sum();
        assert_eq!(total, 5.0);
    }

    #[test]
    fn unassigned_items_are_never_right() {
        let t = [0, 0, 1, 1];
        let p = [Some(1), None, Some(2), Some(2)];
        let s = cluster_scores(&t, &p);
        assert!((s.purity - 0.75).abs() < 1e-12 && (s.matched_accuracy - 0.75).abs() < 1e-12);
    }
}
