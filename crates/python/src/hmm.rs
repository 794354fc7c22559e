//! The HMM core behind `mneme.GaussianHMM` and `mneme.CategoricalHMM` (whose hmmlearn-compatible
//! attribute handling lives in `mneme/hmm.py`): models built from arrays, Baum-Welch with the GIL
//! released, scoring, decoding, sampling and Inamura-style generation.

use mneme_hmm::{
    CategoricalHmm, Covariance, GaussianHmm, GaussianPrior, InitStrategy, ParamSet, Sequences, SymbolSequences,
    Tolerance, Topology, TrainConfig,
};
use numpy::{PyArray1, PyArray2, PyArrayDyn, PyArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::convert::{
    FramesAndLabels, Matrix, VectorPair, array1, array2, array3, finite, index_array, lengths, matrix, shaped,
    value_error,
};

fn topology(name: &str) -> PyResult<Topology> {
    match name {
        "ergodic" => Ok(Topology::Ergodic),
        "left-to-right" | "left_to_right" | "ltr" => Ok(Topology::LeftToRight),
        "left-to-right-skip" | "left_to_right_skip" | "ltr-skip" => Ok(Topology::LeftToRightSkip),
        other => Err(PyValueError::new_err(format!(
            "topology must be 'ergodic', 'left-to-right' or 'left-to-right-skip', got {other:?}"
        ))),
    }
}

fn topology_name(t: Topology) -> &'static str {
    match t {
        Topology::Ergodic => "ergodic",
        Topology::LeftToRight => "left-to-right",
        Topology::LeftToRightSkip => "left-to-right-skip",
    }
}

/// Training settings shared by both model kinds (hmmlearn's names).
#[allow(clippy::too_many_arguments)]
fn train_config(
    n_iter: usize,
    tol: f64,
    params: &str,
    init_params: &str,
    seed: u64,
    startprob_prior: f64,
    transmat_prior: f64,
) -> PyResult<TrainConfig> {
    Ok(TrainConfig {
        max_iter: n_iter,
        tolerance: Tolerance::Absolute(tol),
        update: ParamSet::from_letters(params).map_err(value_error)?,
        initialize: ParamSet::from_letters(init_params).map_err(value_error)?,
        init: InitStrategy::Auto,
        start_prior: startprob_prior,
        trans_prior: transmat_prior,
        seed,
        parallel: true,
    })
}

/// Observations checked against a model's dimension.
fn observations(x: &Bound<'_, PyAny>, dim: usize) -> PyResult<Matrix> {
    let m = matrix(x, "X", Some(dim))?;
    if m.rows == 0 {
        return Err(PyValueError::new_err("X has no rows"));
    }
    finite(&m, "X")?;
    Ok(m)
}

/// A Gaussian HMM (diagonal or full covariance) held by `mneme.GaussianHMM`.
#[pyclass(name = "GaussianModel", module = "mneme._mneme")]
#[derive(Clone)]
pub struct GaussianModel {
    pub(crate) inner: GaussianHmm,
}

#[pymethods]
impl GaussianModel {
    /// A model with `n_components` states over `n_features` channels.
    #[new]
    #[pyo3(signature = (n_components, n_features, covariance_type = "diag", topology = "ergodic"))]
    fn new(n_components: usize, n_features: usize, covariance_type: &str, topology: &str) -> PyResult<Self> {
        let cov = match covariance_type {
            "diag" => Covariance::Diagonal,
            "full" => Covariance::Full,
            other => {
                return Err(PyValueError::new_err(format!(
                    "covariance_type must be 'diag' or 'full' (mneme has no {other:?} models)"
                )));
            }
        };
        let inner = GaussianHmm::new(n_components, n_features, cov, self::topology(topology)?).map_err(value_error)?;
        Ok(Self { inner })
    }

    /// Sets any of the parameters (hmmlearn's shapes; covars (K, D) for diag, (K, D, D) for full).
    #[pyo3(signature = (startprob = None, transmat = None, means = None, covars = None))]
    fn set(
        &mut self,
        startprob: Option<&Bound<'_, PyAny>>,
        transmat: Option<&Bound<'_, PyAny>>,
        means: Option<&Bound<'_, PyAny>>,
        covars: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        let (k, d) = (self.inner.n_states(), self.inner.dim());
        if let Some(s) = startprob {
            self.inner.set_startprob(&shaped(s, "startprob_", &[k])?).map_err(value_error)?;
        }
        if let Some(t) = transmat {
            self.inner.set_transmat(&shaped(t, "transmat_", &[k, k])?).map_err(value_error)?;
        }
        if let Some(m) = means {
            self.inner.set_means(&shaped(m, "means_", &[k, d])?).map_err(value_error)?;
        }
        if let Some(c) = covars {
            let shape: Vec<usize> = match self.inner.covariance() {
                Covariance::Diagonal => vec![k, d],
                Covariance::Full => vec![k, d, d],
            };
            self.inner.set_covars(&shaped(c, "covars_", &shape)?).map_err(value_error)?;
        }
        Ok(())
    }

    /// Number of states.
    #[getter]
    fn n_components(&self) -> usize {
        self.inner.n_states()
    }

    /// Number of channels.
    #[getter]
    fn n_features(&self) -> usize {
        self.inner.dim()
    }

    /// `"diag"` or `"full"`.
    #[getter]
    fn covariance_type(&self) -> &'static str {
        match self.inner.covariance() {
            Covariance::Diagonal => "diag",
            Covariance::Full => "full",
        }
    }

    /// The topology's name.
    #[getter]
    fn topology(&self) -> &'static str {
        topology_name(self.inner.topology())
    }

    /// Start probabilities (K,).
    #[getter]
    fn startprob<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array1(py, self.inner.startprob().to_vec())
    }

    /// Transition matrix (K, K).
    #[getter]
    fn transmat<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let k = self.inner.n_states();
        array2(py, self.inner.transmat().to_vec(), k, k)
    }

    /// Means (K, D).
    #[getter]
    fn means<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        array2(py, self.inner.means().to_vec(), self.inner.n_states(), self.inner.dim())
    }

    /// Covariances as stored: (K, D) variances for diag, (K, D, D) for full.
    #[getter]
    fn covars<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let (k, d) = (self.inner.n_states(), self.inner.dim());
        Ok(match self.inner.covariance() {
            Covariance::Diagonal => array2(py, self.inner.covars().to_vec(), k, d)?.to_dyn().clone(),
            Covariance::Full => array3(py, self.inner.covars().to_vec(), (k, d, d))?.to_dyn().clone(),
        })
    }

    /// Baum-Welch on `X` (stacked sequences of `lengths`); returns a dict with `history`,
    /// `iterations` and `converged`. The GIL is released while it runs.
    #[pyo3(signature = (X, lengths = None, *, n_iter = 10, tol = 1e-2, params = "stmc", init_params = "stmc",
        random_state = 0, startprob_prior = 1.0, transmat_prior = 1.0, means_prior = 0.0, means_weight = 0.0,
        covars_prior = 1e-2, covars_weight = 1.0, min_variance = 0.0))]
    #[allow(non_snake_case, clippy::too_many_arguments)]
    fn fit<'py>(
        &mut self,
        py: Python<'py>,
        X: &Bound<'py, PyAny>,
        lengths: Option<Vec<i64>>,
        n_iter: usize,
        tol: f64,
        params: &str,
        init_params: &str,
        random_state: u64,
        startprob_prior: f64,
        transmat_prior: f64,
        means_prior: f64,
        means_weight: f64,
        covars_prior: f64,
        covars_weight: f64,
        min_variance: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let x = observations(X, self.inner.dim())?;
        let lens = self::lengths(lengths, x.rows)?;
        let config = train_config(n_iter, tol, params, init_params, random_state, startprob_prior, transmat_prior)?;
        let prior = GaussianPrior {
            means_prior,
            means_weight,
            covars_prior,
            covars_weight,
            min_variance,
            relative_variance_floor: 0.0,
        };
        let model = &mut self.inner;
        let report = py
            .detach(|| {
                let seqs = Sequences::new(&x.data, x.cols, &lens)?;
                model.fit(&seqs, &config, &prior)
            })
            .map_err(value_error)?;
        let out = PyDict::new(py);
        out.set_item("history", report.history)?;
        out.set_item("iterations", report.iterations)?;
        out.set_item("converged", report.converged)?;
        Ok(out)
    }

    /// Log-likelihood of `X` (sum over sequences).
    #[pyo3(signature = (X, lengths = None))]
    #[allow(non_snake_case)]
    fn score(&self, py: Python<'_>, X: &Bound<'_, PyAny>, lengths: Option<Vec<i64>>) -> PyResult<f64> {
        let x = observations(X, self.inner.dim())?;
        let lens = self::lengths(lengths, x.rows)?;
        let model = &self.inner;
        py.detach(|| model.score(&Sequences::new(&x.data, x.cols, &lens)?)).map_err(value_error)
    }

    /// Log-likelihood and state posteriors (T, K).
    #[pyo3(signature = (X, lengths = None))]
    #[allow(non_snake_case)]
    fn score_samples<'py>(
        &self,
        py: Python<'py>,
        X: &Bound<'py, PyAny>,
        lengths: Option<Vec<i64>>,
    ) -> PyResult<(f64, Bound<'py, PyArray2<f64>>)> {
        let x = observations(X, self.inner.dim())?;
        let lens = self::lengths(lengths, x.rows)?;
        let model = &self.inner;
        let (ll, post) =
            py.detach(|| model.score_samples(&Sequences::new(&x.data, x.cols, &lens)?)).map_err(value_error)?;
        Ok((ll, array2(py, post, x.rows, self.inner.n_states())?))
    }

    /// Viterbi: joint log-probability of the best paths and the stacked state sequence.
    #[pyo3(signature = (X, lengths = None))]
    #[allow(non_snake_case)]
    fn decode<'py>(
        &self,
        py: Python<'py>,
        X: &Bound<'py, PyAny>,
        lengths: Option<Vec<i64>>,
    ) -> PyResult<(f64, Bound<'py, PyArray1<i64>>)> {
        let x = observations(X, self.inner.dim())?;
        let lens = self::lengths(lengths, x.rows)?;
        let model = &self.inner;
        let (lp, path) = py.detach(|| model.decode(&Sequences::new(&x.data, x.cols, &lens)?)).map_err(value_error)?;
        Ok((lp, index_array(py, path)))
    }

    /// `n` frames drawn from the model, and their states.
    #[pyo3(signature = (n, seed = 0))]
    fn sample<'py>(&self, py: Python<'py>, n: usize, seed: u64) -> PyResult<FramesAndLabels<'py>> {
        let (x, states) = self.inner.sample(n, seed).map_err(value_error)?;
        Ok((array2(py, x, n, self.inner.dim())?, index_array(py, states)))
    }

    /// Deterministic generation (Inamura): expected durations, state means, smoothing; the model's
    /// natural length unless `length` is given.
    #[pyo3(signature = (length = None))]
    fn generate<'py>(&self, py: Python<'py>, length: Option<usize>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let x = self.inner.generate(length).map_err(value_error)?;
        let rows = x.len() / self.inner.dim().max(1);
        array2(py, x, rows, self.inner.dim())
    }

    /// Running length-normalised log-likelihood after each frame of `X` (the incremental forward
    /// filter used for early recognition), and the final state posterior.
    #[allow(non_snake_case)]
    fn filter<'py>(&self, py: Python<'py>, X: &Bound<'py, PyAny>) -> PyResult<VectorPair<'py>> {
        let x = observations(X, self.inner.dim())?;
        let mut f = self.inner.filter().map_err(value_error)?;
        let mut running = Vec::with_capacity(x.rows);
        for i in 0..x.rows {
            f.push(x.row(i)).map_err(value_error)?;
            running.push(f.normalized_log_likelihood());
        }
        Ok((array1(py, running), array1(py, f.state_posterior().to_vec())))
    }

    /// The model as JSON (mneme's versioned format, also read by `mneme hmm`).
    fn to_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.inner).map_err(value_error)
    }

    /// A model from [`GaussianModel::to_json`]'s output.
    #[staticmethod]
    fn from_json(text: &str) -> PyResult<Self> {
        Ok(Self { inner: serde_json::from_str(text).map_err(value_error)? })
    }
}

/// A categorical (discrete-symbol) HMM held by `mneme.CategoricalHMM`.
#[pyclass(name = "CategoricalModel", module = "mneme._mneme")]
#[derive(Clone)]
pub struct CategoricalModel {
    inner: CategoricalHmm,
}

/// Symbols of `X` ((n, 1) or (n,) integers in `0..n_symbols`).
fn symbols(x: &Bound<'_, PyAny>, n_symbols: usize) -> PyResult<Vec<usize>> {
    let np = x.py().import("numpy")?;
    let arr = np.call_method1("asarray", (x,))?;
    let kind: String = arr.getattr("dtype")?.getattr("kind")?.extract()?;
    if !matches!(kind.as_str(), "i" | "u" | "b") {
        let dtype = arr.getattr("dtype")?.str()?.to_string();
        return Err(pyo3::exceptions::PyTypeError::new_err(format!(
            "X of a CategoricalHMM must hold integer symbols, got dtype {dtype}"
        )));
    }
    let shape: Vec<usize> = arr.getattr("shape")?.extract()?;
    if !(shape.len() == 1 || (shape.len() == 2 && shape[1] == 1)) {
        return Err(PyValueError::new_err(format!("X must have shape (n_samples, 1), got {shape:?}")));
    }
    let flat = arr.call_method1("reshape", (-1,))?.call_method1("astype", ("int64",))?;
    let v: Vec<i64> = flat.cast::<PyArray1<i64>>()?.readonly().as_array().to_vec();
    if v.is_empty() {
        return Err(PyValueError::new_err("X has no rows"));
    }
    v.into_iter()
        .enumerate()
        .map(|(i, s)| {
            if s < 0 || s as usize >= n_symbols {
                Err(PyValueError::new_err(format!("symbol {s} at row {i} is outside 0..{n_symbols}")))
            } else {
                Ok(s as usize)
            }
        })
        .collect()
}

#[pymethods]
impl CategoricalModel {
    /// A model with `n_components` states over `n_features` symbols.
    #[new]
    #[pyo3(signature = (n_components, n_features, topology = "ergodic"))]
    fn new(n_components: usize, n_features: usize, topology: &str) -> PyResult<Self> {
        let inner = CategoricalHmm::new(n_components, n_features, self::topology(topology)?).map_err(value_error)?;
        Ok(Self { inner })
    }

    /// Sets any of the parameters.
    #[pyo3(signature = (startprob = None, transmat = None, emissionprob = None))]
    fn set(
        &mut self,
        startprob: Option<&Bound<'_, PyAny>>,
        transmat: Option<&Bound<'_, PyAny>>,
        emissionprob: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        let (k, m) = (self.inner.n_states(), self.inner.n_symbols());
        if let Some(s) = startprob {
            self.inner.set_startprob(&shaped(s, "startprob_", &[k])?).map_err(value_error)?;
        }
        if let Some(t) = transmat {
            self.inner.set_transmat(&shaped(t, "transmat_", &[k, k])?).map_err(value_error)?;
        }
        if let Some(e) = emissionprob {
            self.inner.set_emissionprob(&shaped(e, "emissionprob_", &[k, m])?).map_err(value_error)?;
        }
        Ok(())
    }

    /// Start probabilities (K,).
    #[getter]
    fn startprob<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array1(py, self.inner.startprob().to_vec())
    }

    /// Transition matrix (K, K).
    #[getter]
    fn transmat<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let k = self.inner.n_states();
        array2(py, self.inner.transmat().to_vec(), k, k)
    }

    /// Emission probabilities (K, n_features).
    #[getter]
    fn emissionprob<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        array2(py, self.inner.emissionprob().to_vec(), self.inner.n_states(), self.inner.n_symbols())
    }

    /// Baum-Welch (GIL released); returns `history`, `iterations`, `converged`.
    #[pyo3(signature = (X, lengths = None, *, n_iter = 10, tol = 1e-2, params = "ste", init_params = "ste",
        random_state = 0, startprob_prior = 1.0, transmat_prior = 1.0, emissionprob_prior = 1.0))]
    #[allow(non_snake_case, clippy::too_many_arguments)]
    fn fit<'py>(
        &mut self,
        py: Python<'py>,
        X: &Bound<'py, PyAny>,
        lengths: Option<Vec<i64>>,
        n_iter: usize,
        tol: f64,
        params: &str,
        init_params: &str,
        random_state: u64,
        startprob_prior: f64,
        transmat_prior: f64,
        emissionprob_prior: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let x = symbols(X, self.inner.n_symbols())?;
        let lens = self::lengths(lengths, x.len())?;
        let config = train_config(n_iter, tol, params, init_params, random_state, startprob_prior, transmat_prior)?;
        let model = &mut self.inner;
        let report = py
            .detach(|| model.fit(&SymbolSequences::new(&x, &lens)?, &config, emissionprob_prior))
            .map_err(value_error)?;
        let out = PyDict::new(py);
        out.set_item("history", report.history)?;
        out.set_item("iterations", report.iterations)?;
        out.set_item("converged", report.converged)?;
        Ok(out)
    }

    /// Log-likelihood of `X`.
    #[pyo3(signature = (X, lengths = None))]
    #[allow(non_snake_case)]
    fn score(&self, X: &Bound<'_, PyAny>, lengths: Option<Vec<i64>>) -> PyResult<f64> {
        let x = symbols(X, self.inner.n_symbols())?;
        let lens = self::lengths(lengths, x.len())?;
        self.inner.score(&SymbolSequences::new(&x, &lens).map_err(value_error)?).map_err(value_error)
    }

    /// Log-likelihood and posteriors (T, K).
    #[pyo3(signature = (X, lengths = None))]
    #[allow(non_snake_case)]
    fn score_samples<'py>(
        &self,
        py: Python<'py>,
        X: &Bound<'py, PyAny>,
        lengths: Option<Vec<i64>>,
    ) -> PyResult<(f64, Bound<'py, PyArray2<f64>>)> {
        let x = symbols(X, self.inner.n_symbols())?;
        let lens = self::lengths(lengths, x.len())?;
        let (ll, post) =
            self.inner.score_samples(&SymbolSequences::new(&x, &lens).map_err(value_error)?).map_err(value_error)?;
        Ok((ll, array2(py, post, x.len(), self.inner.n_states())?))
    }

    /// Viterbi log-probability and path.
    #[pyo3(signature = (X, lengths = None))]
    #[allow(non_snake_case)]
    fn decode<'py>(
        &self,
        py: Python<'py>,
        X: &Bound<'py, PyAny>,
        lengths: Option<Vec<i64>>,
    ) -> PyResult<(f64, Bound<'py, PyArray1<i64>>)> {
        let x = symbols(X, self.inner.n_symbols())?;
        let lens = self::lengths(lengths, x.len())?;
        let (lp, path) =
            self.inner.decode(&SymbolSequences::new(&x, &lens).map_err(value_error)?).map_err(value_error)?;
        Ok((lp, index_array(py, path)))
    }

    /// `n` symbols drawn from the model, and their states.
    #[pyo3(signature = (n, seed = 0))]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        n: usize,
        seed: u64,
    ) -> (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>) {
        let (x, states) = self.inner.sample(n, seed);
        (index_array(py, x), index_array(py, states))
    }

    /// The model as JSON.
    fn to_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.inner).map_err(value_error)
    }

    /// A model from [`CategoricalModel::to_json`]'s output.
    #[staticmethod]
    fn from_json(text: &str) -> PyResult<Self> {
        Ok(Self { inner: serde_json::from_str(text).map_err(value_error)? })
    }
}

/// The symmetric, length-normalised HMM distance of algorithms.md §4 between `a` (trained on
/// `Xa`) and `b` (trained on `Xb`).
#[pyfunction]
#[pyo3(signature = (a, b, Xa, Xb, lengths_a = None, lengths_b = None))]
#[allow(non_snake_case)]
pub fn hmm_distance(
    a: &GaussianModel,
    b: &GaussianModel,
    Xa: &Bound<'_, PyAny>,
    Xb: &Bound<'_, PyAny>,
    lengths_a: Option<Vec<i64>>,
    lengths_b: Option<Vec<i64>>,
) -> PyResult<f64> {
    let xa = observations(Xa, a.inner.dim())?;
    let xb = observations(Xb, b.inner.dim())?;
    let la = lengths(lengths_a, xa.rows)?;
    let lb = lengths(lengths_b, xb.rows)?;
    let sa = Sequences::new(&xa.data, xa.cols, &la).map_err(value_error)?;
    let sb = Sequences::new(&xb.data, xb.cols, &lb).map_err(value_error)?;
    mneme_hmm::hmm_distance(&a.inner, &sa, &b.inner, &sb).map_err(value_error)
}
