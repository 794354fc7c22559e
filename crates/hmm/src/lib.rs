//! Hidden Markov models for mneme: one per motion segment, one per primitive of the tree.
//!
//! [`GaussianHmm`] (diagonal or full covariance) and [`CategoricalHmm`] share one inference core
//! (scaled forward-backward for dense chains, an extended-range pass for banded ones, exact over
//! the whole double range; log-space Viterbi) and one Baum-Welch driver
//! that trains on many sequences of different lengths at once, in parallel across sequences and
//! deterministically. Topologies ([`Topology`]) are masks that training preserves. The API follows
//! hmmlearn's vocabulary (`fit`, `score`, `score_samples`, `decode`, `sample`) and its M-step, so
//! results can be checked against hmmlearn on the same data; [`GaussianHmm::generate`] adds
//! Inamura-style deterministic generation, [`ForwardFilter`] incremental scoring for early
//! recognition, and [`ScoredModel`] the HMM distance the clustering tree uses.
//!
//! Degenerate input (constant channels, states with no mass, sequences shorter than the number of
//! states, impossible observations) never produces NaN or a panic; invalid input is a typed
//! [`HmmError`].

// Numerical kernels index several parallel arrays by state and channel; index loops read better
// there than zipped iterators.
#![allow(clippy::needless_range_loop)]

mod banded;
pub mod categorical;
mod core;
pub mod data;
pub mod distance;
pub mod error;
pub mod gaussian;
pub mod gmm;
mod kmeans;
pub mod markov;
#[path = "packed.rs"]
pub mod packed_f64;
pub mod train;

pub use crate::core::exp_in_place;
pub use categorical::CategoricalHmm;
pub use data::{Sequences, SymbolSequences};
pub use distance::{ScoredModel, hmm_distance};
pub use error::{HmmError, Result};
pub use gaussian::{Covariance, ForwardFilter, GaussianHmm, GaussianPrior};
pub use gmm::Gmm;
pub use markov::Topology;
pub use train::{FitReport, InitStrategy, ParamSet, Tolerance, TrainConfig};
