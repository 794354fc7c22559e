"""Hidden Markov models with hmmlearn's API, computed by mneme's Rust core.

``GaussianHMM`` and ``CategoricalHMM`` take hmmlearn's constructor arguments and expose its
attributes (``startprob_``, ``transmat_``, ``means_``, ``covars_`` in hmmlearn's shapes,
``emissionprob_``, ``monitor_``, ``n_features``), so a script written for ``hmmlearn.hmm`` runs with
only the import changed. Initialisation follows hmmlearn's rules: a parameter is initialised when
its letter is in ``init_params`` or when it has not been set; otherwise training starts from
exactly the value set. Start and transition probabilities are drawn from hmmlearn's Dirichlet with
the same ``random_state``, covariances from the data covariance plus ``min_covar``, and categorical
emissions from the same uniform draws, so those starting points equal hmmlearn's; means are
initialised by mneme's seeded k-means++ (hmmlearn uses scikit-learn's KMeans, which mneme does not
depend on). Baum-Welch uses hmmlearn's M-step and priors and runs with the GIL released.

mneme adds ``topology`` (``"ergodic"``, ``"left-to-right"``, ``"left-to-right-skip"``: masks that
training keeps), ``generate()`` (Inamura's deterministic generation) and ``filter()`` (the
incremental forward filter used for early recognition). Covariance types ``"spherical"`` and
``"tied"`` are not implemented and raise ``ValueError``.
"""
from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from . import _mneme

__all__ = ["GaussianHMM", "CategoricalHMM", "ConvergenceMonitor", "hmm_distance"]


def _check_random_state(seed: Any) -> np.random.RandomState:
    """scikit-learn's ``check_random_state``: None -> numpy's global RandomState, int -> a new one."""
    if seed is None or seed is np.random:
        return np.random.mtrand._rand
    if isinstance(seed, (int, np.integer)):
        return np.random.RandomState(seed)
    if isinstance(seed, np.random.RandomState):
        return seed
    raise ValueError(f"{seed!r} cannot be used to seed a numpy.random.RandomState instance")


def _seed(random_state: Any) -> int:
    """A 63-bit seed for the Rust side drawn from ``random_state`` (deterministic for an int)."""
    if isinstance(random_state, (int, np.integer)):
        return int(random_state) & ((1 << 63) - 1)
    return int(_check_random_state(random_state).randint(0, 2**31 - 1))


def _float_matrix(X: Any, name: str = "X") -> np.ndarray:
    arr = np.asarray(X)
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-D (n_samples, n_features), got shape {arr.shape}")
    if arr.size and not np.isfinite(arr).all():
        r, c = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} has a non-finite value ({arr[r, c]}) at row {r}, column {c}")
    return arr


class ConvergenceMonitor:
    """hmmlearn's convergence monitor, filled in after ``fit``: ``history`` holds the
    log-likelihood of every iteration, ``iter`` the iterations run."""

    def __init__(self, tol: float, n_iter: int, verbose: bool = False):
        self.tol = tol
        self.n_iter = n_iter
        self.verbose = verbose
        self.history: deque[float] = deque()
        self.iter = 0
        self._converged = False

    def _record(self, report: dict) -> None:
        self.history = deque(report["history"])
        self.iter = int(report["iterations"])
        self._converged = bool(report["converged"])

    @property
    def converged(self) -> bool:
        """Whether training stopped because the gain fell below ``tol`` (or ran all iterations,
        as hmmlearn counts it)."""
        return self._converged or self.iter == self.n_iter

    def __repr__(self) -> str:
        return f"ConvergenceMonitor(tol={self.tol}, n_iter={self.n_iter}, iter={self.iter}, converged={self.converged})"


class _BaseHMM:
    """What both model kinds share: the hmmlearn methods in terms of the Rust model."""

    _model_letters = "stmc"

    def _model(self):  # pragma: no cover - overridden
        raise NotImplementedError

    def _lengths(self, lengths):
        return None if lengths is None else [int(v) for v in np.asarray(lengths).ravel()]

    def score(self, X, lengths=None) -> float:
        """Log-likelihood of ``X`` (sequences stacked; ``lengths`` their lengths)."""
        return self._model().score(self._prepare(X), self._lengths(lengths))

    def score_samples(self, X, lengths=None):
        """Log-likelihood and state posteriors, shape (n_samples, n_components)."""
        return self._model().score_samples(self._prepare(X), self._lengths(lengths))

    def predict_proba(self, X, lengths=None) -> np.ndarray:
        """State posteriors, shape (n_samples, n_components)."""
        return self.score_samples(X, lengths)[1]

    def decode(self, X, lengths=None, algorithm=None):
        """Most likely states: ``(log_prob, state_sequence)`` by Viterbi, or by posterior maxima
        when ``algorithm="map"`` (as hmmlearn)."""
        algorithm = algorithm or self.algorithm
        if algorithm == "viterbi":
            return self._model().decode(self._prepare(X), self._lengths(lengths))
        if algorithm == "map":
            _, posteriors = self.score_samples(X, lengths)
            return float(np.max(posteriors, axis=1).sum()), np.argmax(posteriors, axis=1)
        raise ValueError(f"algorithm must be 'viterbi' or 'map', got {algorithm!r}")

    def predict(self, X, lengths=None) -> np.ndarray:
        """Most likely state of each sample (``decode``'s sequence)."""
        return self.decode(X, lengths)[1]

    def get_stationary_distribution(self) -> np.ndarray:
        """Stationary distribution of the transition matrix."""
        eigvals, eigvecs = np.linalg.eig(self.transmat_.T)
        eigvec = np.real_if_close(eigvecs[:, np.argmax(eigvals)])
        return eigvec / eigvec.sum()

    def _n_fit_scalars(self) -> int:
        per = self._get_n_fit_scalars_per_param()
        return sum(per[p] for p in self.params if p in per)

    def aic(self, X, lengths=None) -> float:
        """Akaike information criterion of the fitted model on ``X``."""
        return -2 * self.score(X, lengths) + 2 * self._n_fit_scalars()

    def bic(self, X, lengths=None) -> float:
        """Bayesian information criterion of the fitted model on ``X``."""
        return -2 * self.score(X, lengths) + self._n_fit_scalars() * np.log(len(np.asarray(X)))

    def _needs_init(self, code: str, name: str) -> bool:
        return code in self.init_params or not hasattr(self, name)

    def _chain_init(self, random_state: np.random.RandomState) -> None:
        """hmmlearn's start/transition initialisation (Dirichlet draws) for ergodic models."""
        init = 1.0 / self.n_components
        if self._needs_init("s", "startprob_"):
            self.startprob_ = random_state.dirichlet(np.full(self.n_components, init))
        if self._needs_init("t", "transmat_"):
            self.transmat_ = random_state.dirichlet(np.full(self.n_components, init), size=self.n_components)

    def _draw(self, n_samples, random_state, currstate):
        """Samples from the native model; ``currstate`` fixes the first state (a one-hot start)."""
        model = self._model()
        if currstate is not None:
            start = np.zeros(self.n_components)
            start[int(currstate)] = 1.0
            model.set(startprob=start)
        rs = self.random_state if random_state is None else random_state
        return model.sample(int(n_samples), _seed(rs))

    def _finish_fit(self, model, report) -> None:
        self.monitor_ = ConvergenceMonitor(self.tol, self.n_iter, self.verbose)
        self.monitor_._record(report)
        self._take(model)


class GaussianHMM(_BaseHMM):
    """Hidden Markov model with Gaussian emissions (hmmlearn's ``GaussianHMM``; see the module
    docs for what differs)."""

    def __init__(self, n_components=1, covariance_type="diag", min_covar=1e-3, startprob_prior=1.0,
                 transmat_prior=1.0, means_prior=0, means_weight=0, covars_prior=1e-2, covars_weight=1,
                 algorithm="viterbi", random_state=None, n_iter=10, tol=1e-2, verbose=False, params="stmc",
                 init_params="stmc", implementation="log", topology="ergodic"):
        self.n_components = n_components
        self.covariance_type = covariance_type
        self.min_covar = min_covar
        self.startprob_prior = startprob_prior
        self.transmat_prior = transmat_prior
        self.means_prior = means_prior
        self.means_weight = means_weight
        self.covars_prior = covars_prior
        self.covars_weight = covars_weight
        self.algorithm = algorithm
        self.random_state = random_state
        self.n_iter = n_iter
        self.tol = tol
        self.verbose = verbose
        self.params = params
        self.init_params = init_params
        self.implementation = implementation
        self.topology = topology

    # hmmlearn stores covariances in the type's own shape and shows them as full matrices.
    @property
    def covars_(self) -> np.ndarray:
        """Covariances as full matrices, shape (n_components, n_features, n_features)."""
        c = self._covars_
        if self.covariance_type == "diag":
            return np.array([np.diag(row) for row in c])
        return c.copy()

    @covars_.setter
    def covars_(self, covars) -> None:
        c = np.array(covars, dtype=float, copy=True)
        expected = {"diag": 2, "full": 3}.get(self.covariance_type)
        if expected is None:
            raise ValueError(f"covariance_type must be 'diag' or 'full' (mneme has no {self.covariance_type!r} models)")
        if c.ndim != expected:
            raise ValueError(f"covars for covariance_type {self.covariance_type!r} must be {expected}-D, got shape {c.shape}")
        self._covars_ = c

    def _scalar(self, value, name):
        v = np.asarray(value, dtype=float)
        if v.size > 1 and not np.all(v == v.ravel()[0]):
            raise ValueError(f"mneme takes a scalar {name} (the same for every state and channel)")
        return float(v.ravel()[0]) if v.size else 0.0

    def _prepare(self, X) -> np.ndarray:
        X = _float_matrix(X)
        if hasattr(self, "n_features") and X.shape[1] != self.n_features:
            raise ValueError(f"Unexpected number of dimensions, got {X.shape[1]} but expected {self.n_features}")
        return X

    def _get_n_fit_scalars_per_param(self):
        nc, nf = self.n_components, self.n_features
        return {
            "s": nc - 1,
            "t": nc * (nc - 1),
            "m": nc * nf,
            "c": {"diag": nc * nf, "full": nc * nf * (nf + 1) // 2}[self.covariance_type],
        }

    def _model(self, n_features=None):
        n_features = n_features if n_features is not None else getattr(self, "n_features", None)
        if n_features is None:
            if not hasattr(self, "means_"):
                raise ValueError("the model is not fitted (no means_): call fit first")
            n_features = np.asarray(self.means_).shape[1]
        model = _mneme.GaussianModel(self.n_components, n_features, self.covariance_type, self.topology)
        model.set(
            startprob=getattr(self, "startprob_", None),
            transmat=getattr(self, "transmat_", None),
            means=getattr(self, "means_", None),
            covars=getattr(self, "_covars_", None),
        )
        return model

    def _take(self, model) -> None:
        self.startprob_ = model.startprob
        self.transmat_ = model.transmat
        self.means_ = model.means
        self._covars_ = model.covars
        self.n_features = model.n_features

    def fit(self, X, lengths=None):
        """Estimates the parameters by Baum-Welch (hmmlearn's ``fit``); returns ``self``."""
        X = _float_matrix(X)
        if self.covariance_type not in ("diag", "full"):
            raise ValueError(f"covariance_type must be 'diag' or 'full' (mneme has no {self.covariance_type!r} models)")
        n, d = X.shape
        if hasattr(self, "n_features") and self.n_features != d:
            raise ValueError(f"Unexpected number of dimensions, got {d} but expected {self.n_features}")
        rust_init = ""
        if self.topology == "ergodic":
            self._chain_init(_check_random_state(self.random_state))
        else:
            # Left-to-right chains start from mneme's topology initialisation.
            rust_init += "".join(c for c in "st" if self._needs_init(c, {"s": "startprob_", "t": "transmat_"}[c]))
        if self._needs_init("m", "means_"):
            rust_init += "m"
        if self._needs_init("c", "_covars_") and not (self.topology != "ergodic" and "m" in rust_init):
            cv = np.cov(X.T) + self.min_covar * np.eye(d) if n > 1 else np.eye(d) * (1.0 + self.min_covar)
            cv = np.atleast_2d(cv)
            self._covars_ = np.tile(np.diag(cv), (self.n_components, 1)) if self.covariance_type == "diag" \
                else np.tile(cv, (self.n_components, 1, 1))
        elif self._needs_init("c", "_covars_"):
            rust_init += "c"
        model = _mneme.GaussianModel(self.n_components, d, self.covariance_type, self.topology)
        model.set(
            startprob=None if "s" in rust_init else self.startprob_,
            transmat=None if "t" in rust_init else self.transmat_,
            means=None if "m" in rust_init else self.means_,
            covars=None if "c" in rust_init else self._covars_,
        )
        report = model.fit(
            X, self._lengths(lengths), n_iter=int(self.n_iter), tol=float(self.tol), params=self.params,
            init_params=rust_init, random_state=_seed(self.random_state),
            startprob_prior=self._scalar(self.startprob_prior, "startprob_prior"),
            transmat_prior=self._scalar(self.transmat_prior, "transmat_prior"),
            means_prior=self._scalar(self.means_prior, "means_prior"),
            means_weight=self._scalar(self.means_weight, "means_weight"),
            covars_prior=self._scalar(self.covars_prior, "covars_prior"),
            covars_weight=self._scalar(self.covars_weight, "covars_weight"),
        )
        self._finish_fit(model, report)
        return self

    def sample(self, n_samples=1, random_state=None, currstate=None):
        """Draws ``n_samples`` observations: ``(X, state_sequence)``; ``currstate`` fixes the first
        state, as in hmmlearn."""
        return self._draw(n_samples, random_state, currstate)

    def generate(self, length=None) -> np.ndarray:
        """Deterministic generation (Inamura et al. 2004): each state held for its expected
        duration, emitting its mean, smoothed; the natural length unless ``length`` is given."""
        return self._model().generate(None if length is None else int(length))

    def filter(self, X):
        """Incremental forward filter over ``X``: the length-normalised log-likelihood after each
        frame (n_samples,) and the final state posterior (n_components,)."""
        return self._model().filter(self._prepare(X))

    def to_json(self) -> str:
        """The fitted model in mneme's versioned JSON format (what ``mneme hmm`` reads)."""
        return self._model().to_json()

    @classmethod
    def from_json(cls, text: str) -> GaussianHMM:
        """A model from mneme's JSON format."""
        model = _mneme.GaussianModel.from_json(text)
        hmm = cls(n_components=model.n_components, covariance_type=model.covariance_type, topology=model.topology)
        hmm._take(model)
        return hmm

    def __repr__(self) -> str:
        return (f"GaussianHMM(n_components={self.n_components}, covariance_type={self.covariance_type!r}, "
                f"topology={self.topology!r}, n_iter={self.n_iter}, tol={self.tol})")


class CategoricalHMM(_BaseHMM):
    """Hidden Markov model with categorical emissions (hmmlearn's ``CategoricalHMM``: ``X`` is an
    (n_samples, 1) array of integer symbols)."""

    def __init__(self, n_components=1, startprob_prior=1.0, transmat_prior=1.0, *, emissionprob_prior=1.0,
                 n_features=None, algorithm="viterbi", random_state=None, n_iter=10, tol=1e-2, verbose=False,
                 params="ste", init_params="ste", implementation="log", topology="ergodic"):
        self.n_components = n_components
        self.startprob_prior = startprob_prior
        self.transmat_prior = transmat_prior
        self.emissionprob_prior = emissionprob_prior
        self.n_features = n_features
        self.algorithm = algorithm
        self.random_state = random_state
        self.n_iter = n_iter
        self.tol = tol
        self.verbose = verbose
        self.params = params
        self.init_params = init_params
        self.implementation = implementation
        self.topology = topology

    def _prepare(self, X) -> np.ndarray:
        X = np.asarray(X)
        if X.dtype.kind not in "iub":
            raise ValueError("Symbols should be integers")
        if X.ndim == 1:
            X = X[:, None]
        if X.ndim != 2 or X.shape[1] != 1:
            raise ValueError(f"X must have shape (n_samples, 1), got {X.shape}")
        return X

    def _get_n_fit_scalars_per_param(self):
        nc, nf = self.n_components, self.n_features
        return {"s": nc - 1, "t": nc * (nc - 1), "e": nc * (nf - 1)}

    def _model(self):
        if self.n_features is None:
            if not hasattr(self, "emissionprob_"):
                raise ValueError("the model is not fitted (no emissionprob_): call fit first")
            self.n_features = np.asarray(self.emissionprob_).shape[1]
        model = _mneme.CategoricalModel(self.n_components, int(self.n_features), self.topology)
        model.set(
            startprob=getattr(self, "startprob_", None),
            transmat=getattr(self, "transmat_", None),
            emissionprob=getattr(self, "emissionprob_", None),
        )
        return model

    def _take(self, model) -> None:
        self.startprob_ = model.startprob
        self.transmat_ = model.transmat
        self.emissionprob_ = model.emissionprob

    def fit(self, X, lengths=None):
        """Estimates the parameters by Baum-Welch; returns ``self``."""
        X = self._prepare(X)
        if X.size == 0:
            raise ValueError("X has no rows")
        if X.min() < 0:
            raise ValueError("Symbols should be nonnegative")
        if self.n_features is None:
            self.n_features = int(X.max()) + 1
        elif self.n_features - 1 < X.max():
            raise ValueError(f"Largest symbol is {X.max()} but the model only emits symbols up to {self.n_features - 1}")
        rust_init = ""
        if self.topology == "ergodic":
            self._chain_init(_check_random_state(self.random_state))
        else:
            rust_init += "".join(c for c in "st" if self._needs_init(c, {"s": "startprob_", "t": "transmat_"}[c]))
        # As hmmlearn: a fresh RandomState from the same seed draws the emissions.
        self.random_state = _check_random_state(self.random_state)
        if self._needs_init("e", "emissionprob_"):
            e = self.random_state.rand(self.n_components, self.n_features)
            self.emissionprob_ = e / e.sum(axis=1, keepdims=True)
        model = _mneme.CategoricalModel(self.n_components, int(self.n_features), self.topology)
        model.set(
            startprob=None if "s" in rust_init else self.startprob_,
            transmat=None if "t" in rust_init else self.transmat_,
            emissionprob=self.emissionprob_,
        )
        report = model.fit(
            X, self._lengths(lengths), n_iter=int(self.n_iter), tol=float(self.tol), params=self.params,
            init_params=rust_init, random_state=_seed(self.random_state),
            startprob_prior=float(self.startprob_prior), transmat_prior=float(self.transmat_prior),
            emissionprob_prior=float(np.asarray(self.emissionprob_prior, dtype=float).ravel()[0]),
        )
        self._finish_fit(model, report)
        return self

    def sample(self, n_samples=1, random_state=None, currstate=None):
        """Draws ``n_samples`` symbols: ``(X (n_samples, 1), state_sequence)``."""
        x, states = self._draw(n_samples, random_state, currstate)
        return x[:, None], states

    def __repr__(self) -> str:
        return f"CategoricalHMM(n_components={self.n_components}, n_features={self.n_features}, topology={self.topology!r})"


def hmm_distance(a: GaussianHMM, b: GaussianHMM, Xa, Xb, lengths_a=None, lengths_b=None) -> float:
    """The symmetric, length-normalised log-likelihood-ratio distance between ``a`` (trained on
    ``Xa``) and ``b`` (trained on ``Xb``), as mneme's primitive tree measures it."""
    la = None if lengths_a is None else [int(v) for v in np.asarray(lengths_a).ravel()]
    lb = None if lengths_b is None else [int(v) for v in np.asarray(lengths_b).ravel()]
    return _mneme.hmm_distance(a._model(), b._model(), _float_matrix(Xa, "Xa"), _float_matrix(Xb, "Xb"), la, lb)
