//! HMMs over discrete symbols (seed 004: skills as sequences of quantised position x velocity
//! symbols). The M-step is hmmlearn's `CategoricalHMM` one (Dirichlet prior per emission row).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::core::{Chain, ForwardState, Lattice, forward_backward, forward_log_likelihood, viterbi};
use crate::data::SymbolSequences;
use crate::error::{HmmError, Result};
use crate::markov::{Topology, check_startprob, check_stochastic, check_transmat, draw, update_chain};
use crate::train::{FitReport, InitStrategy, TrainConfig, e_step, in_pool};

/// Version of the serialised form written by this build.
pub const FORMAT_VERSION: u32 = 1;

/// A hidden Markov model emitting one of `n_symbols` symbols per frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CategoricalHmmRepr", into = "CategoricalHmmRepr")]
pub struct CategoricalHmm {
    n_states: usize,
    n_symbols: usize,
    topology: Topology,
    startprob: Vec<f64>,
    transmat: Vec<f64>,
    emissionprob: Vec<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct CategoricalHmmRepr {
    version: u32,
    n_states: usize,
    n_symbols: usize,
    topology: Topology,
    startprob: Vec<f64>,
    transmat: Vec<f64>,
    emissionprob: Vec<f64>,
}

impl From<CategoricalHmm> for CategoricalHmmRepr {
    fn from(m: CategoricalHmm) -> Self {
        Self {
            version: FORMAT_VERSION,
            n_states: m.n_states,
            n_symbols: m.n_symbols,
            topology: m.topology,
            startprob: m.startprob,
            transmat: m.transmat,
            emissionprob: m.emissionprob,
        }
    }
}

impl TryFrom<CategoricalHmmRepr> for CategoricalHmm {
    type Error = HmmError;

    fn try_from(r: CategoricalHmmRepr) -> Result<Self> {
        if r.version != FORMAT_VERSION {
            return Err(HmmError::UnsupportedVersion { found: r.version, supported: FORMAT_VERSION });
        }
        let mut m = CategoricalHmm::new(r.n_states, r.n_symbols, r.topology)?;
        m.set_startprob(&r.startprob)?;
        m.set_transmat(&r.transmat)?;
        m.set_emissionprob(&r.emissionprob)?;
        Ok(m)
    }
}

impl CategoricalHmm {
    /// A model with uniform emissions and the topology's initial chain.
    pub fn new(n_states: usize, n_symbols: usize, topology: Topology) -> Result<Self> {
        if n_states == 0 || n_symbols == 0 {
            return Err(HmmError::InvalidConfig("a categorical HMM needs at least one state and one symbol".into()));
        }
        let (startprob, transmat) = topology.initial_chain(n_states, 10.0);
        Ok(Self {
            n_states,
            n_symbols,
            topology,
            startprob,
            transmat,
            emissionprob: vec![1.0 / n_symbols as f64; n_states * n_symbols],
        })
    }

    /// Number of hidden states.
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// Alphabet size.
    pub fn n_symbols(&self) -> usize {
        self.n_symbols
    }

    /// Start probabilities.
    pub fn startprob(&self) -> &[f64] {
        &self.startprob
    }

    /// Transition matrix, row-major K x K.
    pub fn transmat(&self) -> &[f64] {
        &self.transmat
    }

    /// Emission probabilities, row-major K x M.
    pub fn emissionprob(&self) -> &[f64] {
        &self.emissionprob
    }

    /// Sets the start probabilities.
    pub fn set_startprob(&mut self, p: &[f64]) -> Result<()> {
        check_startprob(p, self.n_states)?;
        self.startprob.copy_from_slice(p);
        Ok(())
    }

    /// Sets the transition matrix.
    pub fn set_transmat(&mut self, a: &[f64]) -> Result<()> {
        check_transmat(a, self.n_states)?;
        self.transmat.copy_from_slice(a);
        Ok(())
    }

    /// Sets the emission probabilities (row-major K x M, rows stochastic).
    pub fn set_emissionprob(&mut self, b: &[f64]) -> Result<()> {
        let n = self.n_states * self.n_symbols;
        if b.len() != n {
            return Err(HmmError::Dimension { what: "emissionprob", expected: n, got: b.len() });
        }
        check_stochastic(b, self.n_symbols, "emissionprob")?;
        self.emissionprob.copy_from_slice(b);
        Ok(())
    }

    fn check(&self, seqs: &SymbolSequences) -> Result<()> {
        if let Some((i, &s)) = seqs.all().iter().enumerate().find(|(_, s)| **s >= self.n_symbols) {
            return Err(HmmError::SymbolOutOfRange { symbol: s, index: i, alphabet: self.n_symbols });
        }
        Ok(())
    }

    fn log_emissions_into(&self, x: &[usize], log_b: &[f64], out: &mut Vec<f64>) {
        let (k, m) = (self.n_states, self.n_symbols);
        out.clear();
        out.reserve(x.len() * k);
        for &o in x {
            out.extend((0..k).map(|s| log_b[s * m + o]));
        }
    }

    fn log_b(&self) -> Vec<f64> {
        self.emissionprob.iter().map(|p| p.ln()).collect()
    }

    /// Total log-likelihood (−∞ if a sequence is impossible under the model).
    pub fn score(&self, seqs: &SymbolSequences) -> Result<f64> {
        self.check(seqs)?;
        let chain = Chain::new(&self.startprob, &self.transmat);
        let log_b = self.log_b();
        let (mut state, mut lattice, mut logb, mut total) =
            (ForwardState::new(self.n_states), Lattice::default(), Vec::new(), 0.0);
        for i in 0..seqs.len() {
            self.log_emissions_into(seqs.get(i), &log_b, &mut logb);
            total += forward_log_likelihood(&chain, &logb, &mut state, &mut lattice);
        }
        Ok(total)
    }

    /// Log-likelihood and stacked posteriors (T x K).
    pub fn score_samples(&self, seqs: &SymbolSequences) -> Result<(f64, Vec<f64>)> {
        self.check(seqs)?;
        let chain = Chain::new(&self.startprob, &self.transmat);
        let log_b = self.log_b();
        let (mut lattice, mut logb, mut total) = (Lattice::default(), Vec::new(), 0.0);
        let mut post = Vec::with_capacity(seqs.frames() * self.n_states);
        for i in 0..seqs.len() {
            self.log_emissions_into(seqs.get(i), &log_b, &mut logb);
            let mut gamma = vec![0.0; logb.len()];
            total += forward_backward(&chain, &logb, &mut lattice, &mut gamma, None, false);
            post.extend_from_slice(&gamma);
        }
        Ok((total, post))
    }

    /// Viterbi paths (stacked) and their total joint log-probability: the plan of seed 004.
    pub fn decode(&self, seqs: &SymbolSequences) -> Result<(f64, Vec<usize>)> {
        self.check(seqs)?;
        let chain = Chain::new(&self.startprob, &self.transmat);
        let log_b = self.log_b();
        let (mut logb, mut path, mut all, mut total) = (Vec::new(), Vec::new(), Vec::new(), 0.0);
        let mut lattice = Lattice::default();
        for i in 0..seqs.len() {
            self.log_emissions_into(seqs.get(i), &log_b, &mut logb);
            total += viterbi(&chain, &logb, &mut path, &mut lattice);
            all.extend_from_slice(&path);
        }
        Ok((total, all))
    }

    /// Baum-Welch training. `emission_prior` is hmmlearn's `emissionprob_prior` (1 = none); symbols a
    /// state never emits get probability zero unless the prior is above one.
    pub fn fit(&mut self, seqs: &SymbolSequences, config: &TrainConfig, emission_prior: f64) -> Result<FitReport> {
        self.check(seqs)?;
        config.validate()?;
        self.initialize(seqs, config);
        // (On the pool only when the E-step will use it: several sequences.)
        in_pool(config.parallel && seqs.len() > 1, || self.iterate(seqs, config, emission_prior))
    }

    /// The EM iterations of [`Self::fit`] from the current parameters.
    fn iterate(&mut self, seqs: &SymbolSequences, config: &TrainConfig, emission_prior: f64) -> Result<FitReport> {
        let (k, m) = (self.n_states, self.n_symbols);
        let mut report = FitReport::new();
        loop {
            let chain = Chain::new(&self.startprob, &self.transmat);
            let log_b = self.log_b();
            let stats = e_step(
                seqs.len(),
                &chain,
                config.parallel,
                |i, out| self.log_emissions_into(seqs.get(i), &log_b, out),
                |i, gamma| {
                    let mut counts = vec![0.0; k * m];
                    for (t, &o) in seqs.get(i).iter().enumerate() {
                        for s in 0..k {
                            counts[s * m + o] += gamma[t * k + s];
                        }
                    }
                    counts
                },
            )?;
            update_chain(&mut self.startprob, &mut self.transmat, &stats.start, &stats.trans, config);
            if config.update.means {
                let mut counts = vec![0.0; k * m];
                for c in &stats.emission {
                    for (a, b) in counts.iter_mut().zip(c) {
                        *a += b;
                    }
                }
                // hmmlearn: max(prior - 1 + counts, 0), normalised (every symbol allowed).
                for s in 0..k {
                    let row = &mut self.emissionprob[s * m..(s + 1) * m];
                    let next: Vec<f64> =
                        counts[s * m..(s + 1) * m].iter().map(|c| (emission_prior - 1.0 + c).max(0.0)).collect();
                    let sum: f64 = next.iter().sum();
                    if sum > 0.0 {
                        for (r, v) in row.iter_mut().zip(&next) {
                            *r = v / sum;
                        }
                    }
                }
            }
            if report.record(stats.log_likelihood, config) {
                break;
            }
        }
        Ok(report)
    }

    fn initialize(&mut self, seqs: &SymbolSequences, config: &TrainConfig) {
        let init = config.initialize;
        let (k, m) = (self.n_states, self.n_symbols);
        let mean_len = seqs.frames() as f64 / seqs.len() as f64;
        let (s, t) = self.topology.initial_chain(k, (mean_len / k as f64).max(1.0));
        if init.start {
            self.startprob = s;
        }
        if init.trans {
            self.transmat = t;
        }
        if !init.means {
            return;
        }
        let partition = match config.init {
            InitStrategy::TimePartition => true,
            InitStrategy::KMeans => false,
            InitStrategy::Auto => self.topology != Topology::Ergodic,
        };
        if partition {
            // Symbol counts per time part, one pseudo-count each so no symbol is impossible.
            let mut counts = vec![1.0; k * m];
            for i in 0..seqs.len() {
                let x = seqs.get(i);
                for (t, &o) in x.iter().enumerate() {
                    counts[(t * k / x.len()).min(k - 1) * m + o] += 1.0;
                }
            }
            for s in 0..k {
                let sum: f64 = counts[s * m..(s + 1) * m].iter().sum();
                for o in 0..m {
                    self.emissionprob[s * m + o] = counts[s * m + o] / sum;
                }
            }
        } else {
            // Random rows (seeded), as hmmlearn's default initialisation.
            let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
            for s in 0..k {
                let row: Vec<f64> = (0..m).map(|_| rng.random::<f64>() + 1e-3).collect();
                let sum: f64 = row.iter().sum();
                for o in 0..m {
                    self.emissionprob[s * m + o] = row[o] / sum;
                }
            }
        }
    }

    /// Draws `n` symbols and their states, seeded.
    pub fn sample(&self, n: usize, seed: u64) -> (Vec<usize>, Vec<usize>) {
        let (k, m) = (self.n_states, self.n_symbols);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut states = Vec::with_capacity(n);
        let mut symbols = Vec::with_capacity(n);
        for t in 0..n {
            let s = if t == 0 {
                draw(&self.startprob, &mut rng)
            } else {
                draw(&self.transmat[states[t - 1] * k..(states[t - 1] + 1) * k], &mut rng)
            };
            states.push(s);
            symbols.push(draw(&self.emissionprob[s * m..(s + 1) * m], &mut rng));
        }
        (symbols, states)
    }
}
