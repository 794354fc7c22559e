//! Observation sequences: hmmlearn's `(X, lengths)` as validated borrowed views.

use crate::error::{HmmError, Result};

/// Frame ranges of consecutive sequences of the given lengths (none may be empty).
fn bounds(lengths: &[usize]) -> Result<Vec<(usize, usize)>> {
    let mut out = Vec::with_capacity(lengths.len());
    let mut start = 0;
    for (i, &len) in lengths.iter().enumerate() {
        if len == 0 {
            return Err(HmmError::EmptySequence { index: i });
        }
        out.push((start, start + len));
        start += len;
    }
    Ok(out)
}

/// Several sequences of `dim`-dimensional frames, stored row-major one after the other.
#[derive(Debug, Clone)]
pub struct Sequences<'a> {
    data: &'a [f64],
    dim: usize,
    bounds: Vec<(usize, usize)>,
}

impl<'a> Sequences<'a> {
    /// Views `data` (row-major, `dim` values per frame) as sequences of the given lengths.
    ///
    /// Checks that the lengths add up, that no sequence is empty and that every value is finite.
    pub fn new(data: &'a [f64], dim: usize, lengths: &[usize]) -> Result<Self> {
        if dim == 0 {
            return Err(HmmError::InvalidConfig("observations need at least one dimension".into()));
        }
        if lengths.is_empty() {
            return Err(HmmError::InvalidConfig("no sequences given".into()));
        }
        let total: usize = lengths.iter().sum();
        if total * dim != data.len() {
            return Err(HmmError::Dimension {
                what: "observation values (sum of lengths x dim)",
                expected: total * dim,
                got: data.len(),
            });
        }
        if let Some(i) = first_non_finite(data) {
            return Err(HmmError::NonFinite { what: "observations", index: i });
        }
        Ok(Self { data, dim, bounds: bounds(lengths)? })
    }

    /// One sequence of `data.len() / dim` frames.
    pub fn single(data: &'a [f64], dim: usize) -> Result<Self> {
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(HmmError::Dimension {
                what: "observation values (multiple of dim)",
                expected: dim,
                got: data.len(),
            });
        }
        Self::new(data, dim, &[data.len() / dim])
    }

    /// Number of sequences.
    pub fn len(&self) -> usize {
        self.bounds.len()
    }

    /// Whether there are no sequences (never true for a constructed value).
    pub fn is_empty(&self) -> bool {
        self.bounds.is_empty()
    }

    /// Frame dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Total number of frames.
    pub fn frames(&self) -> usize {
        self.bounds.last().map_or(0, |b| b.1)
    }

    /// Frames of sequence `i`, row-major.
    pub fn get(&self, i: usize) -> &'a [f64] {
        let (a, b) = self.bounds[i];
        &self.data[a * self.dim..b * self.dim]
    }

    /// Length of sequence `i` in frames.
    pub fn length(&self, i: usize) -> usize {
        self.bounds[i].1 - self.bounds[i].0
    }

    /// All frames, row-major.
    pub fn all(&self) -> &'a [f64] {
        self.data
    }

    /// First and one-past-last frame of every sequence.
    pub(crate) fn bounds(&self) -> &[(usize, usize)] {
        &self.bounds
    }
}

/// Several sequences of discrete symbols, one after the other.
#[derive(Debug, Clone)]
pub struct SymbolSequences<'a> {
    data: &'a [usize],
    bounds: Vec<(usize, usize)>,
}

impl<'a> SymbolSequences<'a> {
    /// Views `data` as sequences of the given lengths (no sequence may be empty).
    pub fn new(data: &'a [usize], lengths: &[usize]) -> Result<Self> {
        if lengths.is_empty() {
            return Err(HmmError::InvalidConfig("no sequences given".into()));
        }
        let total: usize = lengths.iter().sum();
        if total != data.len() {
            return Err(HmmError::Dimension { what: "symbols (sum of lengths)", expected: total, got: data.len() });
        }
        Ok(Self { data, bounds: bounds(lengths)? })
    }

    /// One sequence.
    pub fn single(data: &'a [usize]) -> Result<Self> {
        Self::new(data, &[data.len()])
    }

    /// Number of sequences.
    pub fn len(&self) -> usize {
        self.bounds.len()
    }

    /// Whether there are no sequences.
    pub fn is_empty(&self) -> bool {
        self.bounds.is_empty()
    }

    /// Symbols of sequence `i`.
    pub fn get(&self, i: usize) -> &'a [usize] {
        let (a, b) = self.bounds[i];
        &self.data[a..b]
    }

    /// Total number of symbols.
    pub fn frames(&self) -> usize {
        self.data.len()
    }

    /// All symbols.
    pub fn all(&self) -> &'a [usize] {
        self.data
    }
}

/// Index of the first NaN or infinity in `values`: blocks of 64 are tested without branches
/// (the test vectorises), and only a block that fails is searched.
pub fn first_non_finite(values: &[f64]) -> Option<usize> {
    let mut at = 0;
    for block in values.chunks(64) {
        if !block.iter().fold(true, |ok, v| ok & v.is_finite()) {
            return block.iter().position(|v| !v.is_finite()).map(|i| at + i);
        }
        at += block.len();
    }
    None
}

#[cfg(test)]
mod tests {
    use super::first_non_finite;

    #[test]
    fn first_non_finite_finds_the_first_bad_value_across_blocks() {
        assert_eq!(first_non_finite(&[]), None);
        assert_eq!(first_non_finite(&vec![1.0; 200]), None);
        for (at, bad) in [(0, f64::NAN), (63, f64::INFINITY), (64, f64::NEG_INFINITY), (130, f64::NAN), (199, f64::NAN)]
        {
            let mut v = vec![0.5; 200];
            v[at] = bad;
            v[199.min(at + 5)] = f64::NAN;
            assert_eq!(first_non_finite(&v), Some(at), "bad value at {at}");
        }
    }
}
