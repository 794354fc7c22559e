//! Distance between HMMs: the symmetric, length-normalised log-likelihood ratio of Juang and Rabiner
//! (algorithms.md §4), each model scored on its own training sequences and on the other's.

use crate::data::Sequences;
use crate::error::Result;
use crate::gaussian::GaussianHmm;

/// A model with the sequences it stands for and their cached log-likelihood under it, so that
/// comparing it with many others costs two forward passes per pair instead of four.
#[derive(Debug, Clone)]
pub struct ScoredModel<'a> {
    /// The model.
    pub model: &'a GaussianHmm,
    /// Its own sequences (exemplars, or sequences generated from it).
    pub sequences: Sequences<'a>,
    /// ln P(sequences | model).
    pub self_log_likelihood: f64,
}

impl<'a> ScoredModel<'a> {
    /// Scores `sequences` under `model` once.
    pub fn new(model: &'a GaussianHmm, sequences: Sequences<'a>) -> Result<Self> {
        let self_log_likelihood = model.score(&sequences)?;
        Ok(Self { model, sequences, self_log_likelihood })
    }

    /// D(self, other) = (1/T_other) [ln P(O_other | λ_other) − ln P(O_other | λ_self)]: how much worse
    /// this model explains the other's sequences than the other model does.
    pub fn directed_distance(&self, other: &ScoredModel) -> Result<f64> {
        let cross = self.model.score(&other.sequences)?;
        Ok((other.self_log_likelihood - cross) / other.sequences.frames() as f64)
    }

    /// D_s = (D(a, b) + D(b, a)) / 2.
    pub fn distance(&self, other: &ScoredModel) -> Result<f64> {
        Ok(0.5 * (self.directed_distance(other)? + other.directed_distance(self)?))
    }
}

/// Symmetric HMM distance of two models given their sequences (no caching).
pub fn hmm_distance(a: &GaussianHmm, seq_a: &Sequences, b: &GaussianHmm, seq_b: &Sequences) -> Result<f64> {
    let sa = ScoredModel::new(a, seq_a.clone())?;
    let sb = ScoredModel::new(b, seq_b.clone())?;
    sa.distance(&sb)
}
