"""`mneme stream` writes files that numpy and json read as documented (CSV, NPY, labels)."""
from __future__ import annotations

import json
import re
import subprocess

import numpy as np


def run(mneme_bin, *args, check=True):
    return subprocess.run([str(mneme_bin), *map(str, args)], capture_output=True, text=True, check=check)


def test_csv_and_labels_read_by_numpy(mneme_bin, clips, tmp_path):
    out = tmp_path / "s.csv"
    run(mneme_bin, "stream", "--clips", *clips[:5], "--out", out, "--shuffle", "--passes", "2",
        "--warp", "0.2", "--cycles", "1:2", "--noise", "0.01", "--seed", "3")
    labels = json.loads((tmp_path / "s.labels.json").read_text())
    header = out.read_text().splitlines()[0].split(",")
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert header[0] == "time"
    assert header[1:] == labels["channels"]
    assert data.shape == (labels["frames"], len(header))
    np.testing.assert_allclose(data[:, 0], np.arange(labels["frames"]) / labels["rate"], rtol=0, atol=1e-12)
    assert np.isfinite(data).all()
    lab = np.array(labels["labels"])
    changes = np.flatnonzero(np.diff(lab) != 0) + 1
    assert changes.tolist() == labels["boundaries"]
    assert len(labels["boundaries"]) == 2 * 5 - 1
    assert sorted(set(labels["label_names"])) == sorted(p.stem.removeprefix("humanoid3d_") for p in clips[:5])
    np.testing.assert_allclose(labels["boundary_times"], np.array(labels["boundaries"]) / labels["rate"])


def test_npy_matches_csv(mneme_bin, clips, tmp_path):
    common = ["stream", "--clips", *clips[:3], "--seed", "5", "--warp", "0.1"]
    run(mneme_bin, *common, "--out", tmp_path / "a.csv")
    run(mneme_bin, *common, "--out", tmp_path / "a.npy")
    csv = np.loadtxt(tmp_path / "a.csv", delimiter=",", skiprows=1)
    arr = np.load(tmp_path / "a.npy")
    assert arr.dtype == np.float64 and arr.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(arr, csv[:, 1:])


def test_marker_features_share_the_ground_truth_and_take_noise_in_metres(mneme_bin, clips, tmp_path):
    common = ["stream", "--clips", *clips[:3], "--seed", "4", "--warp", "0.1"]
    run(mneme_bin, *common, "--out", tmp_path / "h.csv")
    run(mneme_bin, *common, "--features", "markers", "--out", tmp_path / "m.csv")
    run(mneme_bin, *common, "--features", "markers", "--noise", "0.005", "--out", tmp_path / "n.csv")
    heading = json.loads((tmp_path / "h.labels.json").read_text())
    markers = json.loads((tmp_path / "m.labels.json").read_text())
    assert markers["labels"] == heading["labels"] and markers["boundaries"] == heading["boundaries"]
    assert len(markers["channels"]) == 141 and markers["channels"][:3] == ["root_0_x", "root_0_y", "root_0_z"]
    clean = np.loadtxt(tmp_path / "m.csv", delimiter=",", skiprows=1)[:, 1:]
    noisy = np.loadtxt(tmp_path / "n.csv", delimiter=",", skiprows=1)[:, 1:]
    assert np.isfinite(clean).all()
    # Heights (the humanoid's up is y) are world heights: the lowest marker touches the ground in a
    # typical frame (the mocap's feet dip into it at times), and nothing is above 2.5 m.
    heights = clean[:, 1::3]
    assert abs(np.median(heights.min(1))) < 0.05 and heights.min() > -0.3 and heights.max() < 2.5
    assert abs((noisy - clean).std() - 0.005) < 0.0005


def test_bad_arguments_fail_clearly(mneme_bin, clips, tmp_path):
    r = run(mneme_bin, "stream", "--clips", tmp_path / "missing.txt", "--out", tmp_path / "x.csv", check=False)
    assert r.returncode == 1 and "missing.txt" in r.stderr
    r = run(mneme_bin, "stream", "--clips", clips[0], "--out", tmp_path / "x.txt", check=False)
    assert r.returncode == 1 and ".csv or .npy" in r.stderr
    r = run(mneme_bin, "stream", "--clips", clips[0], "--out", tmp_path / "x.csv", "--warp", "3", check=False)
    assert r.returncode == 1 and "warp" in r.stderr
    bad = tmp_path / "bad.txt"
    bad.write_text('{"Loop": "wrap", "Frames": [[0.1, 1, 2]]}')
    r = run(mneme_bin, "stream", "--clips", bad, "--out", tmp_path / "x.csv", check=False)
    assert r.returncode == 1 and "frame 0" in r.stderr
    r = run(mneme_bin, "stream", "--out", tmp_path / "x.csv", check=False)
    assert r.returncode == 2  # usage error from the argument parser


def test_demo_runs_on_bundled_data(mneme_bin, root, tmp_path):
    r = run(mneme_bin, "demo", "--fixtures", root / "fixtures", "--out", tmp_path)
    assert "stream: 30 clips" in r.stdout
    recognised = re.search(r"(\d+)/15 correct", r.stdout)
    assert recognised, r.stdout  # the HMM stage ran and reported its recognition count
    assert (tmp_path / "stream.csv").exists() and (tmp_path / "stream.labels.json").exists()
    assert "marker RMS" in r.stdout
