//! The early-recognition and prediction protocol of seed 003, shared by every method compared:
//! labelled trajectories are presented on-line one by one; for each, every method first sees the
//! first 20-60 % of it and reports a class and a predicted remainder, then learns from the whole
//! trajectory. A method's class becomes a label through the majority ground-truth label of the
//! trajectories it has put there so far (as Luo and Berenson score unsupervised classes); precision
//! and recall are averaged over the true labels; the prediction error is the DTW mean frame
//! distance between the predicted and the true remainder. Everything runs on standardised features
//! (the warm-up standardiser of the stream), so distances are comparable across methods.

use std::collections::BTreeMap;

use mneme_segment::{KlCalibration, Scaling, Standardizer};
use serde::{Deserialize, Serialize};

use crate::{
    GmmLibrary, Learner, LearnerConfig, LearnerError, LibraryConfig, LibraryPrior, Memory, PredictionPrior, Predictor,
    Result, TwoLayerLibrary,
};

/// One labelled trajectory (row-major raw features).
#[derive(Debug, Clone)]
pub struct LabeledTrajectory {
    /// Ground-truth label.
    pub label: usize,
    /// Frames.
    pub frames: Vec<f64>,
}

/// A method of the comparison.
#[derive(Debug, Clone, PartialEq)]
pub enum EarlyMethod {
    /// mneme's primitive tree with the incremental predictor over its primitives and the exemplars
    /// not yet in one (uniform prior: the trajectories are presented without sequence); a prefix
    /// whose novelty exceeds `novelty` (nats per frame below the best candidate's own level) is
    /// answered "unseen motion" (no class; it still gets a prediction).
    Tree {
        /// Learner (tree) settings (boxed: the other variants are small).
        config: Box<LearnerConfig>,
        /// Novelty threshold (`f64::INFINITY`: always name a class).
        novelty: f64,
    },
    /// One GMM library over all channels.
    Gmm(LibraryConfig),
    /// The two-layer GMM library (`coarse` channels recognise).
    TwoLayerGmm {
        /// Coarse channels.
        coarse: Vec<usize>,
        /// Layer-1 settings.
        coarse_config: LibraryConfig,
        /// Layer-2 settings.
        full_config: LibraryConfig,
    },
    /// Constant-velocity extrapolation of the last two frames, over the true remainder's length
    /// (no recognition).
    ConstantVelocity,
}

impl EarlyMethod {
    /// A short name for tables.
    pub fn name(&self) -> String {
        let prior = |p: LibraryPrior| match p {
            LibraryPrior::Ratio => "ratio prior",
            LibraryPrior::Uniform => "uniform prior",
            LibraryPrior::None => "no prior",
        };
        match self {
            EarlyMethod::Tree { novelty, .. } if novelty.is_finite() => format!("mneme tree, novelty {novelty}"),
            EarlyMethod::Tree { .. } => "mneme tree".into(),
            EarlyMethod::Gmm(c) => format!("GMM library, {}", prior(c.prior)),
            EarlyMethod::TwoLayerGmm { full_config, .. } => {
                format!("two-layer GMM library, {}", prior(full_config.prior))
            }
            EarlyMethod::ConstantVelocity => "constant velocity".into(),
        }
    }
}

/// Scores of one method at one observed fraction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FractionScores {
    /// Fraction observed.
    pub fraction: f64,
    /// Macro-averaged precision over the true labels that were predicted at least once.
    pub precision: f64,
    /// Macro-averaged recall over all true labels.
    pub recall: f64,
    /// Mean DTW (mean frame distance, standardised units) over the trajectories with a prediction.
    pub dtw: f64,
    /// Trajectories with a prediction.
    pub predicted: usize,
}

/// Scores of one method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodScores {
    /// The method's name.
    pub method: String,
    /// Per observed fraction.
    pub fractions: Vec<FractionScores>,
    /// Classes (primitives or GMMs) at the end.
    pub classes: usize,
}

/// Counts of true labels per class of a method, for the majority mapping.
#[derive(Default)]
struct Majority(BTreeMap<u64, BTreeMap<usize, usize>>);

impl Majority {
    fn add(&mut self, class: u64, label: usize) {
        *self.0.entry(class).or_default().entry(label).or_default() += 1;
    }
    fn label(&self, class: u64) -> Option<usize> {
        self.0.get(&class)?.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0))).map(|(l, _)| *l)
    }
}

/// Runs the protocol: `trajectories` in presentation order, `rate` Hz, the standardiser fitted on
/// the first `warmup` seconds of the stream; every method at every fraction.
pub fn early_protocol(
    trajectories: &[LabeledTrajectory],
    dim: usize,
    rate: f64,
    warmup: f64,
    fractions: &[f64],
    methods: &[EarlyMethod],
) -> Result<Vec<MethodScores>> {
    if trajectories.is_empty() || dim == 0 {
        return Err(LearnerError::Input("no trajectories".into()));
    }
    let warm: Vec<&[f64]> = trajectories
        .iter()
        .flat_map(|t| t.frames.chunks_exact(dim))
        .take(((warmup * rate).round() as usize).max(2))
        .collect();
    let standardizer = Standardizer::fit(warm.iter().copied(), dim, Scaling::default());
    let standardized: Vec<Vec<f64>> = trajectories
        .iter()
        .map(|t| {
            let mut out = vec![0.0; t.frames.len()];
            for (o, f) in out.chunks_exact_mut(dim).zip(t.frames.chunks_exact(dim)) {
                standardizer.apply(f, o);
            }
            out
        })
        .collect();
    let labels = trajectories.iter().map(|t| t.label).max().unwrap_or(0) + 1;
    methods
        .iter()
        .map(|m| run_method(m, trajectories, &standardized, &standardizer, dim, rate, labels, fractions))
        .collect()
}

/// What a method reports for one prefix: its class and its predicted remainder (standardised,
/// first frame = the last observed one).
type Guess = Option<(Option<u64>, Vec<f64>)>;

#[allow(clippy::too_many_arguments)]
fn run_method(
    method: &EarlyMethod,
    raw: &[LabeledTrajectory],
    z: &[Vec<f64>],
    standardizer: &Standardizer,
    dim: usize,
    rate: f64,
    labels: usize,
    fractions: &[f64],
) -> Result<MethodScores> {
    // (true label, predicted label) and DTW per fraction.
    let mut outcomes: Vec<Vec<(usize, Option<usize>)>> = vec![Vec::new(); fractions.len()];
    let mut dtws: Vec<Vec<f64>> = vec![Vec::new(); fractions.len()];
    let mut majority = Majority::default();
    let mut memory: Option<Memory> = None;
    let mut exemplar_labels: BTreeMap<u64, usize> = BTreeMap::new();
    let mut library = match method {
        EarlyMethod::Gmm(c) => Some(GmmLibrary::new(dim, c.clone())?),
        _ => None,
    };
    let mut two_layer = match method {
        EarlyMethod::TwoLayerGmm { coarse, coarse_config, full_config } => {
            Some(TwoLayerLibrary::new(dim, coarse.clone(), coarse_config.clone(), full_config.clone())?)
        }
        _ => None,
    };
    if let EarlyMethod::Tree { config, .. } = method {
        let mut m = Learner::new(dim, Vec::new(), LearnerConfig { rate, ..(**config).clone() })?.into_memory();
        m.calibration = Some(KlCalibration {
            standardizer: standardizer.clone(),
            sigma: 1.0,
            switch_cost: 1.0,
            verify_gamma: None,
        });
        memory = Some(m);
    }
    for (j, traj) in raw.iter().enumerate() {
        let n = traj.frames.len() / dim;
        for (fi, &f) in fractions.iter().enumerate() {
            let seen = ((f * n as f64).round() as usize).clamp(2, n - 1);
            let guess: Guess = match method {
                EarlyMethod::Tree { novelty, .. } => {
                    let m = memory.as_ref().expect("tree memory");
                    match Predictor::with_unclustered(m, None, PredictionPrior::Uniform) {
                        Ok(mut p) => {
                            for row in traj.frames[..seen * dim].chunks_exact(dim) {
                                p.push(row)?;
                            }
                            let pred = p.predict(None)?;
                            let mut zp = vec![0.0; pred.predicted.len()];
                            for (o, r) in zp.chunks_exact_mut(dim).zip(pred.predicted.chunks_exact(dim)) {
                                standardizer.apply(r, o);
                            }
                            // The tree's class is its best primitive; its label, the majority of
                            // the trajectories now under that primitive.
                            let ids = match pred.ranking[0].exemplar {
                                Some(e) => vec![e],
                                None => m.tree.subtree_exemplar_ids(pred.ranking[0].primitive),
                            };
                            let mut counts = BTreeMap::new();
                            for e in ids {
                                if let Some(l) = exemplar_labels.get(&e) {
                                    *counts.entry(*l).or_insert(0usize) += 1;
                                }
                            }
                            let label =
                                counts.into_iter().max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0))).map(|x| x.0);
                            let label = if pred.novelty > *novelty { None } else { label };
                            Some((label.map(|l| l as u64), zp))
                        }
                        Err(LearnerError::Input(_)) => None,
                        Err(e) => return Err(e),
                    }
                }
                EarlyMethod::Gmm(_) => library
                    .as_ref()
                    .expect("library")
                    .predict(&z[j][..seen * dim], None)?
                    .map(|p| (Some(p.ranking[0].0 as u64), p.predicted)),
                EarlyMethod::TwoLayerGmm { .. } => two_layer
                    .as_ref()
                    .expect("library")
                    .predict(&z[j][..seen * dim], None)?
                    .map(|p| (Some(p.ranking[0].0 as u64), p.predicted)),
                EarlyMethod::ConstantVelocity => {
                    let (a, b) = (&z[j][(seen - 2) * dim..(seen - 1) * dim], &z[j][(seen - 1) * dim..seen * dim]);
                    let mut out = Vec::with_capacity((n - seen + 1) * dim);
                    for k in 0..=(n - seen) {
                        for c in 0..dim {
                            out.push(b[c] + k as f64 * (b[c] - a[c]));
                        }
                    }
                    Some((None, out))
                }
            };
            let truth = traj.label;
            match guess {
                Some((class, predicted)) => {
                    let label = match method {
                        EarlyMethod::Tree { .. } => class.map(|c| c as usize),
                        _ => class.and_then(|c| majority.label(c)),
                    };
                    outcomes[fi].push((truth, label));
                    // Compare what follows the anchor frame with the true remainder.
                    let ahead = if predicted.len() > dim { &predicted[dim..] } else { &predicted[..] };
                    let rest = &z[j][seen * dim..];
                    dtws[fi].push(
                        mneme_eval::dtw(ahead, rest, dim, None).map_err(|e| LearnerError::Input(e.to_string()))?.mean(),
                    );
                }
                None => outcomes[fi].push((truth, None)),
            }
        }
        // Learn from the whole trajectory.
        match method {
            EarlyMethod::Tree { .. } => {
                let m = memory.as_mut().expect("tree memory");
                let ins = m.insert_segment(&traj.frames)?;
                exemplar_labels.insert(ins.exemplar, traj.label);
            }
            EarlyMethod::Gmm(_) => {
                let a = library.as_mut().expect("library").observe(&z[j])?;
                majority.add(a.class as u64, traj.label);
            }
            EarlyMethod::TwoLayerGmm { .. } => {
                let a = two_layer.as_mut().expect("library").observe(&z[j])?;
                majority.add(a.class as u64, traj.label);
            }
            EarlyMethod::ConstantVelocity => {}
        }
    }
    let classes = match method {
        EarlyMethod::Tree { .. } => memory.as_ref().map_or(0, |m| m.tree.primitives().len()),
        EarlyMethod::Gmm(_) => library.as_ref().map_or(0, |l| l.classes().len()),
        EarlyMethod::TwoLayerGmm { .. } => two_layer.as_ref().map_or(0, |l| l.coarse_library().classes().len()),
        EarlyMethod::ConstantVelocity => 0,
    };
    let fractions = fractions
        .iter()
        .enumerate()
        .map(|(fi, &fraction)| {
            let (precision, recall) = macro_scores(&outcomes[fi], labels);
            let d = &dtws[fi];
            FractionScores {
                fraction,
                precision,
                recall,
                dtw: if d.is_empty() { f64::NAN } else { d.iter().sum::<f64>() / d.len() as f64 },
                predicted: d.len(),
            }
        })
        .collect();
    Ok(MethodScores { method: method.name(), fractions, classes })
}

/// Macro precision (over labels predicted at least once) and recall (over labels that occur).
fn macro_scores(outcomes: &[(usize, Option<usize>)], labels: usize) -> (f64, f64) {
    let (mut p_sum, mut p_n, mut r_sum, mut r_n) = (0.0, 0, 0.0, 0);
    for l in 0..labels {
        let truth = outcomes.iter().filter(|(t, _)| *t == l).count();
        let predicted = outcomes.iter().filter(|(_, p)| *p == Some(l)).count();
        let hit = outcomes.iter().filter(|(t, p)| *t == l && *p == Some(l)).count();
        if predicted > 0 {
            p_sum += hit as f64 / predicted as f64;
            p_n += 1;
        }
        if truth > 0 {
            r_sum += hit as f64 / truth as f64;
            r_n += 1;
        }
    }
    (if p_n > 0 { p_sum / p_n as f64 } else { 0.0 }, if r_n > 0 { r_sum / r_n as f64 } else { 0.0 })
}
