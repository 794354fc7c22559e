"""`mneme predict` (issue 10): the documented JSON, the wheel's Memory.predict computing the same
thing, DTW against the rest of the file, and clear errors."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

import mneme


def run(*args, check=True):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check)


@pytest.fixture(scope="module")
def learned(tmp_path_factory, mneme_bin, clips):
    d = tmp_path_factory.mktemp("predict")
    chosen = [c for c in clips if c.stem.removeprefix("humanoid3d_") in ("walk", "punch", "kick", "jump", "run")]
    run(mneme_bin, "stream", "--clips", *chosen, "--passes", "4", "--shuffle", "--cycles", "2:3", "--warp", "0.1",
        "--rate", "30", "--seed", "3", "--out", d / "s.csv")
    run(mneme_bin, "learn", "--input", d / "s.csv", "--epochs", "2", "--memory-out", d / "m.json", "--json", d / "r.json")
    kick = [c for c in clips if c.stem == "humanoid3d_kick"][0]
    run(mneme_bin, "stream", "--clips", kick, "--rate", "30", "--blend", "0", "--out", d / "kick.csv")
    return d


def test_predict_json_matches_the_wheel(learned, mneme_bin):
    d = learned
    out = run(mneme_bin, "predict", "--memory", d / "m.json", "--input", d / "kick.csv", "--observed", "0.3",
              "--horizon", "0.5", "--json", d / "p.json").stdout
    assert "observed" in out and "DTW to the truth" in out
    doc = json.loads((d / "p.json").read_text())
    for key in ("observed_frames", "ranking", "predicted", "next_primitives", "dtw_to_truth"):
        assert key in doc, key
    X = np.loadtxt(d / "kick.csv", delimiter=",", skiprows=1)[:, 1:]
    n = doc["observed_frames"]
    assert n == round(0.3 * len(X))
    learn = json.loads((d / "r.json").read_text())
    assert {r["primitive"] for r in doc["ranking"]} == set(learn["tree"]["primitives"])
    assert sum(r["probability"] for r in doc["ranking"]) == pytest.approx(1.0)
    predicted = np.array(doc["predicted"])
    assert predicted.shape == (15, X.shape[1])  # 0.5 s at 30 Hz
    assert np.abs(predicted[0] - X[n - 1]).max() < 1e-9
    memory = mneme.Memory.load(d / "m.json")
    ours = memory.predict(X[:n], horizon=0.5)
    assert [r["primitive"] for r in ours["ranking"]] == [r["primitive"] for r in doc["ranking"]]
    assert np.abs(ours["predicted"] - predicted).max() < 1e-9
    assert doc["dtw_to_truth"] == pytest.approx(mneme.dtw(predicted, X[n:]), rel=1e-9)
    assert ours["confidence"] == pytest.approx(doc["ranking"][0]["probability"])


def test_predict_errors(learned, mneme_bin):
    d = learned
    bad = run(mneme_bin, "predict", "--memory", d / "m.json", "--input", d / "kick.csv", "--observed", "1.5", check=False)
    assert bad.returncode != 0 and "--observed" in bad.stderr
    wrong_rate = run(mneme_bin, "predict", "--memory", d / "m.json", "--input", d / "kick.csv", "--rate", "60",
                     "--observed", "0.5", check=False)
    assert wrong_rate.returncode != 0 and "Hz" in wrong_rate.stderr
    memory = mneme.Memory.load(d / "m.json")
    with pytest.raises(ValueError, match="columns"):
        memory.predict(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="prior"):
        memory.predict(np.zeros((5, memory.dim)), prior="ratio")
    with pytest.raises(ValueError):
        mneme.dtw(np.zeros((3, 2)), np.zeros((3, 3)))
