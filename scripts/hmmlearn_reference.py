#!/usr/bin/env python3
"""Reference Baum-Welch runs of hmmlearn 0.3.3 (the peer) on real motion features, stored as a fixture.

Builds a stream of real DeepMimic clips with the mneme CLI (walk, punch, kick, run; 30 Hz, seed 2),
keeps a few high-variance channels, cuts it into sequences of different lengths, and trains
hmmlearn models from fixed initial parameters (`init_params=""`, every parameter updated, `tol=-inf`
so every iteration is recorded). For each case it stores the data, the initial parameters, the
per-iteration log-likelihoods (`monitor_.history`), the final parameters, the Viterbi path and its
log-probability, and the score. The Rust test `crates/hmm/tests/hmmlearn.rs` replays them.

    make peers && cargo build --release -p mneme-cli
    .venv-peers/bin/python scripts/hmmlearn_reference.py
"""
from __future__ import annotations

import json
import pathlib
import subprocess
import tempfile

import hmmlearn
import numpy as np
from hmmlearn import hmm

ROOT = pathlib.Path(__file__).resolve().parent.parent


def stream_features() -> np.ndarray:
    clips = [ROOT / f"fixtures/motions/humanoid3d_{c}.txt" for c in ("walk", "punch", "kick", "run")]
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "s.csv"
        subprocess.run([str(ROOT / "target/release/mneme"), "stream", "--clips", *map(str, clips), "--out", str(out),
                        "--rate", "30", "--seed", "2", "--cycles", "2"], check=True, capture_output=True)
        return np.loadtxt(out, delimiter=",", skiprows=1)[:, 1:]


def case(name, model, X, lengths, init):
    model.fit(X, lengths)
    logprob, path = model.decode(X, lengths, algorithm="viterbi")
    out = {
        "name": name,
        "lengths": [int(v) for v in lengths],
        "dim": int(X.shape[1]) if X.ndim == 2 else 1,
        "data": X.ravel().tolist(),
        "init": init,
        "history": [float(v) for v in model.monitor_.history],
        "startprob": model.startprob_.tolist(),
        "transmat": model.transmat_.ravel().tolist(),
        "viterbi_logprob": float(logprob),
        "viterbi_path": [int(v) for v in path],
        "score": float(model.score(X, lengths)),
        "posteriors_head": model.predict_proba(X, lengths)[:20].ravel().tolist(),
    }
    if isinstance(model, hmm.GaussianHMM):
        out["covariance_type"] = model.covariance_type
        out["means"] = model.means_.ravel().tolist()
        out["covars"] = model._covars_.ravel().tolist()
    else:
        out["n_symbols"] = int(model.n_features)
        out["emissionprob"] = model.emissionprob_.ravel().tolist()
    return out


def main() -> None:
    feats = stream_features()
    order = np.argsort(feats.var(axis=0))[::-1]
    X8 = np.ascontiguousarray(feats[:, np.sort(order[:8])])
    X5 = np.ascontiguousarray(feats[:, np.sort(order[:5])])
    n = len(X8)
    lengths = [n // 2, n // 3, n - n // 2 - n // 3]
    rng = np.random.default_rng(0)
    cases = []

    # Ergodic, diagonal, 4 states, 3 sequences.
    k, d = 4, X8.shape[1]
    init = {
        "startprob": [0.25] * k,
        "transmat": (np.full((k, k), 0.1 / (k - 1)) + np.eye(k) * (0.9 - 0.1 / (k - 1))).ravel().tolist(),
        "means": X8[rng.choice(n, k, replace=False)].ravel().tolist(),
        "covars": np.tile(X8.var(axis=0), (k, 1)).ravel().tolist(),
    }
    m = hmm.GaussianHMM(k, covariance_type="diag", n_iter=12, tol=-np.inf, init_params="", params="stmc")
    m.startprob_, m.transmat_ = np.array(init["startprob"]), np.array(init["transmat"]).reshape(k, k)
    m.means_, m.covars_ = np.array(init["means"]).reshape(k, d), np.array(init["covars"]).reshape(k, d)
    cases.append(case("diag_ergodic", m, X8, lengths, init))

    # Left-to-right, diagonal, 5 states (zeros in transmat and startprob must stay zero).
    k = 5
    trans = np.zeros((k, k))
    for i in range(k):
        trans[i, i] = 0.8 if i < k - 1 else 1.0
        if i < k - 1:
            trans[i, i + 1] = 0.2
    parts = np.array_split(np.arange(lengths[0]), k)
    init = {
        "startprob": [1.0] + [0.0] * (k - 1),
        "transmat": trans.ravel().tolist(),
        "means": np.array([X8[p].mean(axis=0) for p in parts]).ravel().tolist(),
        "covars": np.tile(X8.var(axis=0), (k, 1)).ravel().tolist(),
    }
    m = hmm.GaussianHMM(k, covariance_type="diag", n_iter=10, tol=-np.inf, init_params="", params="stmc")
    m.startprob_, m.transmat_ = np.array(init["startprob"]), trans
    m.means_, m.covars_ = np.array(init["means"]).reshape(k, d), np.array(init["covars"]).reshape(k, d)
    lr_lengths = [lengths[0] // 2, lengths[0] - lengths[0] // 2, lengths[1]]
    Xlr = X8[: sum(lr_lengths)]
    cases.append(case("diag_left_to_right", m, Xlr, lr_lengths, init))

    # Ergodic, full covariance, 3 states, 5 channels.
    k, d = 3, X5.shape[1]
    cov = np.cov(X5.T) + 1e-3 * np.eye(d)
    init = {
        "startprob": [0.5, 0.3, 0.2],
        "transmat": [0.8, 0.1, 0.1, 0.1, 0.8, 0.1, 0.05, 0.15, 0.8],
        "means": X5[rng.choice(n, k, replace=False)].ravel().tolist(),
        "covars": np.tile(cov, (k, 1, 1)).ravel().tolist(),
    }
    m = hmm.GaussianHMM(k, covariance_type="full", n_iter=12, tol=-np.inf, init_params="", params="stmc")
    m.startprob_, m.transmat_ = np.array(init["startprob"]), np.array(init["transmat"]).reshape(k, k)
    m.means_, m.covars_ = np.array(init["means"]).reshape(k, d), np.array(init["covars"]).reshape(k, d, d)
    cases.append(case("full_ergodic", m, X5, lengths, init))

    # Categorical (seed 004): symbols = quantised position x velocity of the highest-variance channel.
    ch = X8[:, 0]
    vel = np.gradient(ch)
    pos_bins = np.quantile(ch, [1 / 3, 2 / 3])
    vel_bins = np.quantile(vel, [1 / 3, 2 / 3])
    symbols = (np.digitize(ch, pos_bins) * 3 + np.digitize(vel, vel_bins)).astype(int)
    k, msym = 3, 9
    em = rng.random((k, msym)) + 0.1
    em /= em.sum(axis=1, keepdims=True)
    init = {"startprob": [0.4, 0.3, 0.3], "transmat": [0.7, 0.2, 0.1, 0.1, 0.7, 0.2, 0.2, 0.1, 0.7], "emissionprob": em.ravel().tolist()}
    m = hmm.CategoricalHMM(k, n_iter=15, tol=-np.inf, init_params="", params="ste", n_features=msym)
    m.startprob_, m.transmat_ = np.array(init["startprob"]), np.array(init["transmat"]).reshape(k, k)
    m.emissionprob_ = em
    cases.append(case("categorical", m, symbols.reshape(-1, 1), lengths, init))

    path = ROOT / "fixtures/reference/hmmlearn_fits.json"
    doc = {"generator": "scripts/hmmlearn_reference.py", "peer": f"hmmlearn {hmmlearn.__version__}", "cases": cases}
    path.write_text(json.dumps(doc) + "\n")
    print(f"wrote {len(cases)} cases to {path} ({path.stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main()
