#!/usr/bin/env python3
"""Continuous protocol (Kulić, ICRA 2008): the on-line learner against an off-line pipeline a user
could assemble from peers, in one harness, scored by the same Rust code (`mneme score`).

For each seed: one stream of all 15 fixture clips (two shuffled passes, 1-2 cycles, ±10 % warp,
noise 0.01, 30 Hz) is
  - presented to `mneme learn` for 3 epochs (boundaries and frame labels of the last epoch), and
  - segmented by ruptures KernelCPD (rbf, pen = 2 log T), each segment fitted with an hmmlearn
    GaussianHMM (left-to-right, diagonal, as many states as ours), the segments clustered by
    complete-linkage agglomerative clustering (scipy) on the symmetric log-likelihood-ratio distance
    with the same cut rule as the tree's root (mean - 1.0 sd of the pairwise distances), clusters
    of one segment left unlabelled.
Prints boundary F1 at ±0.5 s, Hungarian-matched frame accuracy, NMI and the number of clusters.

    make peers && .venv-peers/bin/python benches/learn_eval.py [--seeds 1 2 3]
"""

import argparse
import json
import math
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CLIPS = sorted(str(p) for p in (ROOT / "fixtures" / "motions").glob("humanoid3d_*.txt"))


def run(cmd):
    return subprocess.run([str(c) for c in cmd], check=True, capture_output=True, text=True).stdout


def baseline(x, rate, n_types):
    import ruptures as rpt
    from hmmlearn import hmm
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    z = (x - x.mean(0)) / np.maximum(x.std(0), 1e-9)
    n = len(z)
    bk = rpt.KernelCPD(kernel="rbf", min_size=int(0.5 * rate)).fit(z).predict(pen=2.0 * math.log(n))
    edges = [0] + bk
    segs = [(a, b) for a, b in zip(edges[:-1], edges[1:])]
    models = []
    for a, b in segs:
        k = int(np.clip(round((b - a) / (0.2 * rate)), 4, 12))
        k = min(k, max(1, (b - a) // 2))
        t = np.zeros((k, k))
        for i in range(k):
            t[i, i] = 0.9 if i < k - 1 else 1.0
            if i < k - 1:
                t[i, i + 1] = 0.1
        for params in ("stmc", "mc"):
            # A state no frame reaches leaves an all-zero transition row in hmmlearn's M-step; the
            # fallback keeps the left-to-right chain fixed.
            m = hmm.GaussianHMM(n_components=k, covariance_type="diag", n_iter=15, init_params="mc",
                                params=params, min_covar=1e-2, random_state=0)
            m.startprob_ = np.eye(k)[0]
            m.transmat_ = t.copy()
            try:
                m.fit(z[a:b])
                m.score(z[a:b])
                break
            except ValueError:
                continue
        models.append(m)
    s = len(segs)
    ll = np.array([[models[i].score(z[a:b]) for (a, b) in segs] for i in range(s)])
    d = np.zeros((s, s))
    for i in range(s):
        for j in range(i + 1, s):
            li, lj = segs[i][1] - segs[i][0], segs[j][1] - segs[j][0]
            dij = (ll[j, j] - ll[i, j]) / lj
            dji = (ll[i, i] - ll[j, i]) / li
            d[i, j] = d[j, i] = 0.5 * (dij + dji)
    # A segment a model cannot explain at all (log-likelihood -inf) is as far as the farthest pair;
    # the cut rule uses the finite distances only.
    finite_mask = np.isfinite(d)
    finite = squareform(np.where(finite_mask, d, 0.0), checks=False)[squareform(finite_mask, checks=False)]
    d[~finite_mask] = 2.0 * (finite.max() if finite.size else 1.0)
    tri = squareform(d, checks=False)
    tree = linkage(tri, method="complete")
    out = {}
    for name, labels in (
        ("rule", fcluster(tree, t=finite.mean() - 1.0 * finite.std(), criterion="distance")),
        ("oracle", fcluster(tree, t=n_types, criterion="maxclust")),
    ):
        counts = {c: int((labels == c).sum()) for c in set(labels)}
        frame = np.full(n, -1, dtype=int)
        for (a, b), c in zip(segs, labels):
            if counts[c] > 1 or name == "oracle":
                frame[a:b] = c
        out[name] = frame.tolist()
    return bk[:-1], out


def score(exe, labels, boundaries, frame_labels, work):
    path = work / "det.json"
    path.write_text(json.dumps({"boundaries": [{"frame": int(b)} for b in boundaries], "frame_labels": frame_labels}))
    out = work / "score.json"
    run([exe, "score", "--labels", labels, "--boundaries", path, "--json", out])
    doc = json.loads(out.read_text())
    f1 = next(s for s in doc["scores"] if s["tolerance"] == 0.5)["f1"]
    fl = doc["frame_labels"]
    return f1, fl["matched_accuracy"], fl["nmi"], fl["clusters"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    args = ap.parse_args()
    exe = os.environ.get("MNEME_BIN") or str(ROOT / "target/release/mneme")
    if not os.environ.get("MNEME_BIN"):
        subprocess.run(["cargo", "build", "--release", "-q", "-p", "mneme-cli"], cwd=ROOT, check=True)
    rows = {
        "mneme learn (on-line, 3 epochs)": [],
        "ruptures + hmmlearn + agglomerative, cut mean - 1 sd (off-line)": [],
        "ruptures + hmmlearn + agglomerative, true cluster count (off-line oracle)": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for seed in args.seeds:
            csv, labels = work / "s.csv", work / "s.json"
            run([exe, "stream", "--clips", *CLIPS, "--out", csv, "--labels", labels, "--shuffle", "--passes", "2",
                 "--cycles", "1:2", "--warp", "0.1", "--noise", "0.01", "--rate", "30", "--seed", seed])
            truth = json.loads(labels.read_text())
            t = time.perf_counter()
            run([exe, "learn", "--input", csv, "--epochs", "3", "--json", work / "l.json"])
            secs = time.perf_counter() - t
            doc = json.loads((work / "l.json").read_text())
            starts = [s["start"] for s in doc["segments"] if s["start"] > 0]
            rows["mneme learn (on-line, 3 epochs)"].append((*score(exe, labels, starts, doc["frame_labels"], work), secs))
            x = np.loadtxt(csv, delimiter=",", skiprows=1)[:, 1:]
            t = time.perf_counter()
            bk, frames = baseline(x, truth["rate"], len(truth["label_names"]))
            secs = time.perf_counter() - t
            rows["ruptures + hmmlearn + agglomerative, cut mean - 1 sd (off-line)"].append(
                (*score(exe, labels, bk, frames["rule"], work), secs))
            rows["ruptures + hmmlearn + agglomerative, true cluster count (off-line oracle)"].append(
                (*score(exe, labels, bk, frames["oracle"], work), secs))
    print("| method | boundary F1 ±0.5 s | frame accuracy (Hungarian) | frame NMI | clusters (15 types) | s per stream |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        a = np.array(r, dtype=float)
        print(f"| {name} | {a[:, 0].mean():.2f} | {a[:, 1].mean():.2f} | {a[:, 2].mean():.2f} | "
              f"{a[:, 3].mean():.0f} | {a[:, 4].mean():.1f} |")
    print(f"\nmean over seeds {args.seeds}")


if __name__ == "__main__":
    main()
