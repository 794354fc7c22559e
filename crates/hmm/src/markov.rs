//! The hidden Markov chain: topologies, stochastic checks, and initial transition matrices.

use serde::{Deserialize, Serialize};

use crate::error::{HmmError, Result};

/// Which transitions a model may use. Baum-Welch keeps forbidden transitions exactly zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Topology {
    /// Every state may follow every state; any state may start.
    Ergodic,
    /// Left-to-right ("front-to-back"): stay or move to the next state; start in state 0.
    LeftToRight,
    /// Left-to-right that may also skip one state.
    LeftToRightSkip,
}

impl Topology {
    /// Whether the transition `i -> j` is allowed.
    pub fn allows(&self, i: usize, j: usize) -> bool {
        match self {
            Topology::Ergodic => true,
            Topology::LeftToRight => j == i || j == i + 1,
            Topology::LeftToRightSkip => j >= i && j <= i + 2,
        }
    }

    /// Whether the chain may start in state `i`.
    pub fn allows_start(&self, i: usize) -> bool {
        matches!(self, Topology::Ergodic) || i == 0
    }

    /// Initial (start, transition) probabilities for `k` states when each state is expected to last
    /// `duration` frames: self-transition `1 - 1/duration`, the rest spread over allowed successors
    /// (for skips: 80 % to the next state, 20 % to the one after).
    pub fn initial_chain(&self, k: usize, duration: f64) -> (Vec<f64>, Vec<f64>) {
        let stay = (1.0 - 1.0 / duration.max(1.0)).clamp(0.0, 0.99);
        let mut start = vec![0.0; k];
        let mut trans = vec![0.0; k * k];
        match self {
            Topology::Ergodic => {
                start.fill(1.0 / k as f64);
                for i in 0..k {
                    for j in 0..k {
                        trans[i * k + j] = if k == 1 {
                            1.0
                        } else if i == j {
                            stay
                        } else {
                            (1.0 - stay) / (k - 1) as f64
                        };
                    }
                }
            }
            Topology::LeftToRight | Topology::LeftToRightSkip => {
                start[0] = 1.0;
                for i in 0..k {
                    let next = i + 1 < k;
                    let skip = matches!(self, Topology::LeftToRightSkip) && i + 2 < k;
                    if !next {
                        trans[i * k + i] = 1.0;
                    } else if skip {
                        trans[i * k + i] = stay;
                        trans[i * k + i + 1] = 0.8 * (1.0 - stay);
                        trans[i * k + i + 2] = 0.2 * (1.0 - stay);
                    } else {
                        trans[i * k + i] = stay;
                        trans[i * k + i + 1] = 1.0 - stay;
                    }
                }
            }
        }
        (start, trans)
    }
}

/// Checks that `values` (rows of `width`) are finite, non-negative and sum to one per row.
pub fn check_stochastic(values: &[f64], width: usize, what: &'static str) -> Result<()> {
    if width == 0 || !values.len().is_multiple_of(width) {
        return Err(HmmError::Dimension { what, expected: width, got: values.len() });
    }
    for (r, row) in values.chunks(width).enumerate() {
        if let Some(c) = row.iter().position(|v| !v.is_finite() || *v < 0.0) {
            return Err(HmmError::NotStochastic { what, detail: format!("row {r} entry {c} is {}", row[c]) });
        }
        let s: f64 = row.iter().sum();
        if (s - 1.0).abs() > 1e-6 {
            return Err(HmmError::NotStochastic { what, detail: format!("row {r} sums to {s}") });
        }
    }
    Ok(())
}

/// The chain half of the M-step: the start row and every transition row from their expected
/// counts ([`update_row`]), each only if `config.update` names it.
pub(crate) fn update_chain(
    startprob: &mut [f64],
    transmat: &mut [f64],
    start_counts: &[f64],
    trans_counts: &[f64],
    config: &crate::train::TrainConfig,
) {
    let k = startprob.len();
    if config.update.start {
        update_row(startprob, start_counts, config.start_prior);
    }
    if config.update.trans {
        for i in 0..k {
            update_row(&mut transmat[i * k..(i + 1) * k], &trans_counts[i * k..(i + 1) * k], config.trans_prior);
        }
    }
}

/// Dirichlet-MAP update of a row from expected counts, as hmmlearn does: `max(prior - 1 + counts, 0)`,
/// entries that are zero in `current` stay zero (the topology), normalised. A row that receives no
/// mass keeps its current values instead of becoming zero.
pub(crate) fn update_row(current: &mut [f64], counts: &[f64], prior: f64) {
    let next: Vec<f64> =
        current.iter().zip(counts).map(|(&c, &n)| if c == 0.0 { 0.0 } else { (prior - 1.0 + n).max(0.0) }).collect();
    let sum: f64 = next.iter().sum();
    if sum > 0.0 && sum.is_finite() {
        for (c, v) in current.iter_mut().zip(&next) {
            *c = v / sum;
        }
    }
}

/// Checks a start vector for `k` states.
pub(crate) fn check_startprob(p: &[f64], k: usize) -> Result<()> {
    if p.len() != k {
        return Err(HmmError::Dimension { what: "startprob", expected: k, got: p.len() });
    }
    check_stochastic(p, k, "startprob")
}

/// Checks a row-major K x K transition matrix.
pub(crate) fn check_transmat(a: &[f64], k: usize) -> Result<()> {
    if a.len() != k * k {
        return Err(HmmError::Dimension { what: "transmat", expected: k * k, got: a.len() });
    }
    check_stochastic(a, k, "transmat")
}

/// Draws an index from the distribution `p` (the last nonzero entry absorbs rounding).
pub(crate) fn draw<R: rand::Rng>(p: &[f64], rng: &mut R) -> usize {
    let u: f64 = rng.random();
    let mut acc = 0.0;
    for (i, &v) in p.iter().enumerate() {
        acc += v;
        if u < acc {
            return i;
        }
    }
    p.iter().rposition(|&v| v > 0.0).unwrap_or(0)
}
