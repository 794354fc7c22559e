"""`mneme learn` as a user runs it: the JSON report, epochs, memory out and back in, TOML
configuration, and a generic (non-humanoid) stream."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest


def run(*args, check=True):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check)


@pytest.fixture(scope="module")
def stream(tmp_path_factory, mneme_bin, clips):
    d = tmp_path_factory.mktemp("learn")
    picked = [c for c in clips if any(n in c.name for n in ("walk", "punch", "jump", "kick"))]
    run(mneme_bin, "stream", "--clips", *picked, "--out", d / "s.csv", "--labels", d / "s.json",
        "--shuffle", "--passes", "3", "--rate", "30", "--seed", "2")
    return d


def test_learn_reports_segments_labels_tree_and_graph(mneme_bin, stream):
    out = stream / "l.json"
    res = run(mneme_bin, "learn", "--input", stream / "s.csv", "--epochs", "2", "--json", out,
              "--memory-out", stream / "m.json")
    doc = json.loads(out.read_text())
    frames = json.loads((stream / "s.json").read_text())["frames"]
    assert doc["frames"] == frames and doc["epochs"] == 2 and doc["rate"] == pytest.approx(30.0)
    assert len(doc["frame_labels"]) == frames
    prims = set(doc["tree"]["primitives"])
    assert prims, res.stdout
    assert set(doc["frame_labels"]) <= prims | {-1}
    # Segments tile the last epoch in order and carry the labels.
    segs = doc["segments"]
    assert segs[0]["start"] == 0 and segs[-1]["end"] == frames
    assert all(a["end"] == b["start"] for a, b in zip(segs, segs[1:]))
    for s in segs:
        want = -1 if s["primitive"] is None else s["primitive"]
        assert set(doc["frame_labels"][s["start"]:s["end"]]) == {want}
    nodes = {n["id"]: n for n in doc["tree"]["nodes"]}
    for n in nodes.values():
        for c in n["children"]:
            assert nodes[c]["parent"] == n["id"] and nodes[c]["depth"] == n["depth"] + 1
    for e in doc["graph"]["edges"]:
        assert e["from"] in prims and e["to"] in prims and 0 < e["probability"] <= 1
    assert doc["timing"]["real_time_factor"] > 0
    assert "primitive" in res.stdout


def test_memory_round_trip_and_resume(mneme_bin, stream, tmp_path):
    mem = stream / "m.json"
    run(mneme_bin, "learn", "--input", stream / "s.csv", "--memory-out", mem)
    # Resuming for one epoch from the stored memory equals two epochs in one run.
    run(mneme_bin, "learn", "--input", stream / "s.csv", "--memory-in", mem, "--memory-out", tmp_path / "r.json",
        "--json", tmp_path / "r.out.json")
    run(mneme_bin, "learn", "--input", stream / "s.csv", "--epochs", "2", "--memory-out", tmp_path / "two.json",
        "--json", tmp_path / "two.out.json")
    assert (tmp_path / "r.json").read_text() == (tmp_path / "two.json").read_text()
    a = json.loads((tmp_path / "r.out.json").read_text())
    b = json.loads((tmp_path / "two.out.json").read_text())
    assert a["frame_labels"] == b["frame_labels"] and a["graph"] == b["graph"]
    # A memory of another dimension or rate is refused with a clear message.
    rows = np.loadtxt(stream / "s.csv", delimiter=",", skiprows=1)[:, 1:5]
    np.save(tmp_path / "four.npy", rows)
    res = run(mneme_bin, "learn", "--input", tmp_path / "four.npy", "--rate", "30", "--memory-in", mem, check=False)
    assert res.returncode != 0 and "channels" in res.stderr
    (tmp_path / "bad.json").write_text("{\"version\": 1")
    res = run(mneme_bin, "learn", "--input", stream / "s.csv", "--memory-in", tmp_path / "bad.json", check=False)
    assert res.returncode != 0 and "bad.json" in res.stderr


def test_toml_configuration(mneme_bin, stream, tmp_path):
    cfg = tmp_path / "learner.toml"
    cfg.write_text("consolidate_every = 0\nscaffold = false\n[tree]\nmin_cluster = 4\n")
    run(mneme_bin, "learn", "--input", stream / "s.csv", "--config", cfg, "--memory-out", tmp_path / "m.json")
    mem = json.loads((tmp_path / "m.json").read_text())
    assert mem["config"]["tree"]["min_cluster"] == 4 and mem["config"]["scaffold"] is False
    assert mem["tree"]["counters"]["consolidations"] == 0
    cfg.write_text("rate = \"fast\"\n")
    res = run(mneme_bin, "learn", "--input", stream / "s.csv", "--config", cfg, check=False)
    assert res.returncode != 0 and "learner.toml" in res.stderr


def test_generic_stream(mneme_bin, tmp_path):
    # Twelve channels of a non-humanoid signal at 100 Hz, three recurring regimes.
    rate, rng = 100.0, np.random.default_rng(1)
    t = np.arange(0, 60, 1 / rate)
    regime = ((t // 4).astype(int)) % 3
    freq = np.array([1.5, 3.0, 2.2])[regime]
    amp = rng.uniform(0.2, 1.5, (3, 12))[regime]
    x = 5.0 * amp * np.sin(2 * np.pi * freq[:, None] * t[:, None] + np.arange(12)) + rng.normal(0, 0.05, (len(t), 12))
    header = "time," + ",".join(f"s{i}" for i in range(12))
    np.savetxt(tmp_path / "g.csv", np.column_stack([t, x]), delimiter=",", header=header, comments="")
    run(mneme_bin, "learn", "--input", tmp_path / "g.csv", "--epochs", "2", "--json", tmp_path / "g.json")
    doc = json.loads((tmp_path / "g.json").read_text())
    labels = np.array(doc["frame_labels"])
    assert len(doc["tree"]["primitives"]) >= 2
    # Frames of the same regime mostly share a label: majority label per regime covers most frames.
    covered = sum(np.bincount(labels[(regime == r) & (labels >= 0)]).max(initial=0) for r in range(3))
    assert covered > 0.5 * len(labels), covered
