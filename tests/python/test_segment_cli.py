"""`mneme segment` and `mneme score` as a user runs them: file formats, the JSON they write, scores,
bad input, and a generic (non-humanoid) stream at another rate."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest


def run(*args, check=True):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check)


@pytest.fixture(scope="module")
def stream(tmp_path_factory, mneme_bin, clips):
    d = tmp_path_factory.mktemp("seg")
    picked = [c for c in clips if any(n in c.name for n in ("walk", "punch", "jump", "kick"))]
    run(mneme_bin, "stream", "--clips", *picked, "--out", d / "s.csv", "--labels", d / "s.json",
        "--shuffle", "--passes", "2", "--rate", "30", "--seed", "4")
    return d


def test_segment_writes_boundaries_and_scores(mneme_bin, stream):
    out = stream / "b.json"
    res = run(mneme_bin, "segment", "--input", stream / "s.csv", "--labels", stream / "s.json", "--json", out)
    doc = json.loads(out.read_text())
    labels = json.loads((stream / "s.json").read_text())
    assert doc["frames"] == labels["frames"] and doc["rate"] == pytest.approx(30.0)
    assert doc["boundaries"], res.stdout
    frames = [b["frame"] for b in doc["boundaries"]]
    assert frames == sorted(frames)
    for b in doc["boundaries"]:
        assert b["decided_at"] >= b["frame"]
        assert b["time"] == pytest.approx(b["frame"] / 30.0)
    assert [s["tolerance"] for s in doc["scores"]] == [0.2, 0.5, 1.0]
    assert "±0.5 s: precision" in res.stdout
    # `mneme score` on the written boundaries reproduces the scores.
    again = stream / "again.json"
    run(mneme_bin, "score", "--labels", stream / "s.json", "--boundaries", out, "--json", again)
    assert json.loads(again.read_text())["scores"] == doc["scores"]


def test_npy_input_needs_a_rate_and_matches_csv(mneme_bin, stream, tmp_path):
    rows = np.loadtxt(stream / "s.csv", delimiter=",", skiprows=1)[:, 1:]
    np.save(tmp_path / "s.npy", rows.astype(np.float64))
    res = run(mneme_bin, "segment", "--input", tmp_path / "s.npy", check=False)
    assert res.returncode != 0 and "--rate" in res.stderr
    run(mneme_bin, "segment", "--input", tmp_path / "s.npy", "--rate", "30", "--json", tmp_path / "n.json")
    run(mneme_bin, "segment", "--input", stream / "s.csv", "--json", tmp_path / "c.json")
    n = json.loads((tmp_path / "n.json").read_text())["boundaries"]
    c = json.loads((tmp_path / "c.json").read_text())["boundaries"]
    assert [b["frame"] for b in n] == [b["frame"] for b in c]


def test_bad_rows_are_counted_and_skipped(mneme_bin, stream, tmp_path):
    lines = (stream / "s.csv").read_text().splitlines()
    fields = lines[200].split(",")
    fields[3] = "nan"
    lines[200] = ",".join(fields)
    (tmp_path / "bad.csv").write_text("\n".join(lines) + "\n")
    run(mneme_bin, "segment", "--input", tmp_path / "bad.csv", "--json", tmp_path / "b.json")
    assert json.loads((tmp_path / "b.json").read_text())["skipped_rows"] == 1
    res = run(mneme_bin, "segment", "--input", tmp_path / "missing.csv", check=False)
    assert res.returncode != 0 and "missing.csv" in res.stderr


def test_generic_stream_at_another_rate(mneme_bin, tmp_path):
    # Eight channels of a non-humanoid signal at 100 Hz: three regimes of different oscillations.
    rate, rng = 100.0, np.random.default_rng(0)
    t = np.arange(0, 24, 1 / rate)
    regime = np.minimum((t // 8).astype(int), 2)
    freq = np.array([1.5, 3.0, 2.2])[regime]
    amp = np.array([[1, 0.2, 0.5, 1, 0, 0.3, 0.8, 0.1], [0.1, 1, 0.2, 0.3, 1, 0.9, 0.1, 0.6],
                    [0.7, 0.7, 1.2, 0, 0.4, 0.1, 1, 1]])[regime]
    x = amp * np.sin(2 * np.pi * freq[:, None] * t[:, None] + np.arange(8)) * 40.0 + rng.normal(0, 0.5, (len(t), 8))
    header = "time," + ",".join(f"ch{i}" for i in range(8))
    np.savetxt(tmp_path / "g.csv", np.column_stack([t, x]), delimiter=",", header=header, comments="")
    run(mneme_bin, "segment", "--input", tmp_path / "g.csv", "--json", tmp_path / "g.json")
    doc = json.loads((tmp_path / "g.json").read_text())
    assert doc["rate"] == pytest.approx(rate)
    found = [b["time"] for b in doc["boundaries"]]
    assert len(found) == 2 and abs(found[0] - 8) < 0.6 and abs(found[1] - 16) < 0.6, found


def test_score_json_lists_its_matches_and_the_harness_splits_them_by_pass(mneme_bin, stream, root, tmp_path):
    """`mneme score --json` lists the pairs it matched (one-to-one, within the tolerance, as many as
    its counts say); benches/segment_eval.py splits them by pass, and its counts per pass add up to
    `mneme score`'s and put each boundary in its own pass."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("segment_eval", root / "benches/segment_eval.py")
    harness = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(harness)
    labels = json.loads((stream / "s.json").read_text())
    truth, rate, clips = labels["boundaries"], labels["rate"], len(labels["label_names"])
    out = tmp_path / "b.json"
    run(mneme_bin, "segment", "--input", stream / "s.csv", "--json", out)
    rng = np.random.default_rng(7)
    second = truth[clips - 1:]
    candidates = {
        "segmenter": [b["frame"] for b in json.loads(out.read_text())["boundaries"]],
        "truth": list(truth),
        "second pass only, and one cut inside the first instance": [0] + second,
        "jittered": sorted(int(b + rng.integers(-25, 26)) for b in truth),
        "random": sorted(int(f) for f in rng.choice(labels["frames"], size=3 * len(truth), replace=False)),
    }
    split = {}
    for name, frames in candidates.items():
        path = tmp_path / "d.json"
        path.write_text(json.dumps({"boundaries": [{"frame": f} for f in frames]}))
        run(mneme_bin, "score", "--labels", stream / "s.json", "--boundaries", path, "--json", tmp_path / "sc.json")
        for entry in json.loads((tmp_path / "sc.json").read_text())["scores"]:
            pairs, c = entry["matches"], entry["counts"]
            assert len(pairs) == c["matched"], name
            assert len({t for t, _ in pairs}) == len(pairs) and all(t in truth for t, _ in pairs), name
            for d in {d for _, d in pairs}:
                assert sum(1 for _, x in pairs if x == d) <= frames.count(d), name
            assert all(abs(t - d) <= entry["tolerance"] * rate for t, d in pairs), name
            if entry["tolerance"] == 0.5:
                by_pass = harness.counts_by_pass(truth, frames, clips, pairs)
                assert len(by_pass) == 2, name
                assert [sum(p[n] for p in by_pass) for n in range(3)] == [c["truth"], c["detected"], c["matched"]], name
                split[name] = by_pass
    n1, n2 = clips - 1, len(truth) - clips + 1
    assert split["truth"] == [[n1, n1, n1], [n2, n2, n2]]
    assert split["second pass only, and one cut inside the first instance"] == [[n1, 1, 0], [n2, n2, n2]]
    # By hand: 3 clips a pass, boundaries at 10-50 (instances 0-2 in the first pass, 3-5 in the
    # second); a cut at 25 (the last instance of the first pass) matches nothing, 41 matches 40.
    assert harness.counts_by_pass([10, 20, 30, 40, 50], [25, 41], 3, [[40, 41]]) == [[2, 1, 0], [3, 1, 1]]
