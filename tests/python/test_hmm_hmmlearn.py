"""Live cross-check: `mneme hmm fit/score` against hmmlearn 0.3.3 on real motion features.

Same data, same initial parameters (hmmlearn `init_params=""`, mneme `--init-from` with
`--init-params ""`), hmmlearn's M-step on both sides: per-iteration log-likelihoods and final
parameters agree to 1e-8 relative and Viterbi paths are identical, for diagonal and full covariance
and several sequences.
"""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from hmmlearn import hmm


def features(mneme_bin, clips, tmp_path, channels):
    out = tmp_path / "s.csv"
    chosen = [c for c in clips if any(n in c.name for n in ("walk", "punch", "kick", "jump"))]
    subprocess.run([str(mneme_bin), "stream", "--clips", *map(str, chosen), "--out", str(out), "--rate", "30",
                    "--seed", "4", "--cycles", "2", "--warp", "0.1"], check=True, capture_output=True)
    X = np.loadtxt(out, delimiter=",", skiprows=1)[:, 1:]
    keep = np.sort(np.argsort(X.var(axis=0))[::-1][:channels])
    return np.ascontiguousarray(X[:, keep])


def rel(a, b):
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    scale = max(np.abs(b).max(), 1e-300)
    return float(np.max(np.abs(a - b) / np.maximum(np.maximum(np.abs(a), np.abs(b)), 1e-12 * scale)))


@pytest.mark.parametrize("covariance,channels,k", [("diag", 8, 4), ("full", 5, 3)])
def test_fit_and_decode_match_hmmlearn(mneme_bin, clips, tmp_path, covariance, channels, k):
    X = features(mneme_bin, clips, tmp_path, channels)
    n, d = X.shape
    lengths = [n // 2, n // 4, n - n // 2 - n // 4]
    rng = np.random.default_rng(1)
    start = np.full(k, 1 / k)
    trans = np.full((k, k), 0.15 / (k - 1)) + np.eye(k) * (0.85 - 0.15 / (k - 1))
    means = X[rng.choice(n, k, replace=False)]
    if covariance == "diag":
        covars = np.tile(X.var(axis=0), (k, 1))
    else:
        covars = np.tile(np.cov(X.T) + 1e-3 * np.eye(d), (k, 1, 1))
    iters = 8

    ref = hmm.GaussianHMM(k, covariance_type=covariance, n_iter=iters, tol=-np.inf, init_params="", params="stmc")
    ref.startprob_, ref.transmat_, ref.means_, ref.covars_ = start, trans, means, covars
    ref.fit(X, lengths)

    init = {"version": 1, "n_states": k, "dim": d, "covariance": "Diagonal" if covariance == "diag" else "Full",
            "topology": "Ergodic", "startprob": start.tolist(), "transmat": trans.ravel().tolist(),
            "means": means.ravel().tolist(), "covars": covars.ravel().tolist()}
    (tmp_path / "init.json").write_text(json.dumps(init))
    np.save(tmp_path / "x.npy", X)
    lens = ",".join(map(str, lengths))
    subprocess.run([str(mneme_bin), "hmm", "fit", "--input", str(tmp_path / "x.npy"), "--lengths", lens,
                    "--init-from", str(tmp_path / "init.json"), "--init-params", "", "--iterations", str(iters),
                    "--tol", "-1", "--hmmlearn-priors", "--out", str(tmp_path / "m.json"), "--json", str(tmp_path / "r.json")],
                   check=True, capture_output=True)
    report = json.loads((tmp_path / "r.json").read_text())
    model = json.loads((tmp_path / "m.json").read_text())
    assert rel(report["history"], ref.monitor_.history) < 1e-8
    assert rel(model["startprob"], ref.startprob_) < 1e-8
    assert rel(model["transmat"], ref.transmat_) < 1e-8
    assert rel(model["means"], ref.means_) < 1e-8
    assert rel(model["covars"], ref._covars_) < 1e-8

    subprocess.run([str(mneme_bin), "hmm", "score", "--model", str(tmp_path / "m.json"), "--input", str(tmp_path / "x.npy"),
                    "--lengths", lens, "--json", str(tmp_path / "s.json")], check=True, capture_output=True)
    scored = json.loads((tmp_path / "s.json").read_text())
    logprob, path = ref.decode(X, lengths)
    assert scored["viterbi_path"] == path.tolist()
    assert rel(scored["viterbi_logprob"], logprob) < 1e-8
    assert rel(scored["log_likelihood"], ref.score(X, lengths)) < 1e-8


def test_bad_model_files_fail_clearly(mneme_bin, tmp_path):
    np.save(tmp_path / "x.npy", np.zeros((10, 2)))
    (tmp_path / "m.json").write_text(json.dumps({"version": 7, "n_states": 1, "dim": 2, "covariance": "Diagonal",
                                                 "topology": "Ergodic", "startprob": [1.0], "transmat": [1.0],
                                                 "means": [0, 0], "covars": [1, 1]}))
    r = subprocess.run([str(mneme_bin), "hmm", "score", "--model", str(tmp_path / "m.json"), "--input", str(tmp_path / "x.npy")],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "version 7" in r.stderr
    bad = np.zeros((10, 2))
    bad[3, 1] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    r = subprocess.run([str(mneme_bin), "hmm", "fit", "--input", str(tmp_path / "nan.npy"), "--out", str(tmp_path / "o.json")],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "non-finite" in r.stderr
