#!/usr/bin/env python3
"""Segmentation quality on streams built from all 15 fixture clips, ours against peers, in one run.

For every stream condition (seed x warp x noise) this script
  1. builds the stream with `mneme stream` (two shuffled passes over the 15 clips, 1-2 cycles each),
  2. runs `mneme segment` with default parameters: Kohlmorgen-Lemm without and with scaffolding (known
     states = the 15 clips, each played once), the same without its seen states (segments it closed
     itself, kept as states), with runs of up to three such segments kept too (48 states), and
     without its verification of switches, and the windowed mean-shift baseline,
  3. runs ruptures (pinned in requirements-peers.txt) on the same CSV: Pelt and KernelCPD with an RBF
     kernel and a fixed penalty rule (pen = 2 log T on per-channel standardised signals, the same for
     every stream), and KernelCPD given the true number of boundaries (oracle upper bound),
  4. scores every method's boundaries with `mneme score` (the same Rust metric code for all),
and prints a markdown table of micro-averaged precision / recall / F1 at +-0.2, 0.5 and 1.0 s, mean
detection delay and seconds per stream, then a second table at +-0.5 s by pass: the first pass,
where no motion has been seen before, and the second, where every motion has been seen once (the
pairs `mneme score` matched; a boundary belongs to the pass of the instance it starts, an
unmatched detection to the pass of the instance it falls in). Run it with the peers venv:

    make peers && .venv-peers/bin/python benches/segment_eval.py [--quick]
"""

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CLIPS = sorted(str(p) for p in (ROOT / "fixtures" / "motions").glob("humanoid3d_*.txt"))
TOLS = (0.2, 0.5, 1.0)


def mneme_bin() -> str:
    exe = os.environ.get("MNEME_BIN")
    if exe:
        return exe
    subprocess.run(["cargo", "build", "--release", "-q", "-p", "mneme-cli"], cwd=ROOT, check=True)
    return str(ROOT / "target" / "release" / "mneme")


def run(cmd):
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout


def score(exe, labels, boundaries_json, work):
    out = work / "score.json"
    run([exe, "score", "--labels", str(labels), "--boundaries", str(boundaries_json), "--json", str(out)])
    return json.loads(out.read_text())["scores"]


def counts_by_pass(truth, detected, clips, matches):
    """[truth, detected, matched] per pass, from `mneme score`'s matched [true frame, detected
    frame] pairs. Instance k (0-based) is in pass k // clips; true boundary j starts instance
    j + 1; an unmatched detection counts in the pass of the instance it falls in."""
    truth = sorted(truth)
    passes = (len(truth) + 1 + clips - 1) // clips
    out = [[0, 0, 0] for _ in range(passes)]
    for j in range(len(truth)):
        out[(j + 1) // clips][0] += 1
    unmatched = list(detected)
    for t, d in matches:
        k = truth.index(t) + 1
        out[k // clips][1] += 1
        out[k // clips][2] += 1
        unmatched.remove(d)
    for frame in unmatched:
        k = sum(1 for b in truth if b <= frame)
        out[min(k // clips, passes - 1)][1] += 1
    return out


def ruptures_methods(signal, n_true):
    import ruptures as rpt

    x = (signal - signal.mean(0)) / np.maximum(signal.std(0), 1e-9)
    n = len(x)
    pen = 2.0 * math.log(n)
    out = {}
    t = time.perf_counter()
    # Pelt scans every 5th frame (ruptures' default jump) with segments of at least 0.5 s.
    bk = rpt.Pelt(model="rbf", min_size=30, jump=5).fit(x).predict(pen=pen)
    out["ruptures Pelt rbf (pen 2 log T)"] = (bk[:-1], time.perf_counter() - t)
    t = time.perf_counter()
    bk = rpt.KernelCPD(kernel="rbf", min_size=30).fit(x).predict(pen=pen)
    out["ruptures KernelCPD rbf (pen 2 log T)"] = (bk[:-1], time.perf_counter() - t)
    t = time.perf_counter()
    bk = rpt.KernelCPD(kernel="rbf", min_size=30).fit(x).predict(n_bkps=n_true)
    out["ruptures KernelCPD rbf (oracle count)"] = (bk[:-1], time.perf_counter() - t)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="two streams instead of six")
    ap.add_argument("--json", type=Path, help="write the aggregated table as JSON")
    ap.add_argument("--seeds", default="1,2,3", help="stream seeds (comma-separated); 4-8 were held out")
    args = ap.parse_args()
    exe = mneme_bin()
    conditions = [(seed, warp, noise) for seed in map(int, args.seeds.split(",")) for (warp, noise) in ((0.1, 0.0), (0.2, 0.02))]
    if args.quick:
        conditions = conditions[:2]
    totals = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for seed, warp, noise in conditions:
            csv, labels = work / "s.csv", work / "s.json"
            run([exe, "stream", "--clips", *CLIPS, "--out", str(csv), "--labels", str(labels), "--shuffle",
                 "--passes", "2", "--cycles", "1:2", "--warp", str(warp), "--noise", str(noise),
                 "--seed", str(seed)])
            truth = json.loads(labels.read_text())
            frames, rate = truth["frames"], truth["rate"]
            results = {}
            unverified = work / "unverified.toml"
            unverified.write_text("verify_block = 0.0\n")
            unseen = work / "unseen.toml"
            unseen.write_text("seen_states = 0\n")
            runs = work / "runs.toml"
            runs.write_text("seen_states = 48\nseen_runs = 2\n")
            for k, (name, extra) in enumerate((
                ("mneme KL", []),
                ("mneme KL without seen states", ["--config", str(unseen)]),
                ("mneme KL, runs of seen segments (48 states, seen_runs = 2)", ["--config", str(runs)]),
                ("mneme KL without the verification", ["--config", str(unverified)]),
                ("mneme KL + scaffolding (15 known clips)", ["--known", *CLIPS]),
                ("mneme windowed mean shift (baseline)", ["--method", "window"]),
            )):
                out = work / f"mneme{k}.json"
                t = time.perf_counter()
                run([exe, "segment", "--input", str(csv), "--json", str(out), *extra])
                results[name] = (out, time.perf_counter() - t)
            signal = np.loadtxt(csv, delimiter=",", skiprows=1)[:, 1:]
            for k, (name, (bk, secs)) in enumerate(ruptures_methods(signal, len(truth["boundaries"])).items()):
                out = work / f"ruptures{k}.json"
                out.write_text(json.dumps({"boundaries": [{"frame": int(b)} for b in bk]}))
                results[name] = (out, secs)
            for name, (path, secs) in results.items():
                s = score(exe, labels, path, work)
                agg = totals.setdefault(name, {"secs": 0.0, "streams": 0, "seconds_of_motion": 0.0, "tol": {}})
                agg["secs"] += secs
                agg["streams"] += 1
                agg["seconds_of_motion"] += frames / rate
                frames_found = [b["frame"] for b in json.loads(path.read_text())["boundaries"]]
                half = next(e for e in s if e["tolerance"] == 0.5)
                by_pass = counts_by_pass(truth["boundaries"], frames_found, len(truth["label_names"]), half["matches"])
                for k, c in enumerate(by_pass):
                    acc = agg.setdefault("by_pass", {}).setdefault(k, [0, 0, 0])
                    for n in range(3):
                        acc[n] += c[n]
                for entry in s:
                    c = entry["counts"]
                    t = agg["tol"].setdefault(entry["tolerance"], {"truth": 0, "detected": 0, "matched": 0, "delay": 0.0})
                    t["truth"] += c["truth"]
                    t["detected"] += c["detected"]
                    t["matched"] += c["matched"]
                    t["delay"] += (entry["mean_delay"] or 0.0) * c["matched"]
            print(f"stream seed {seed} warp {warp} noise {noise}: {frames} frames, "
                  f"{len(truth['boundaries'])} boundaries", file=sys.stderr)
    rows = []
    header = "| method | " + " | ".join(f"P / R / F1 ±{t} s" for t in TOLS) + " | delay (s) | s per stream |"
    print(header)
    print("|" + "---|" * (len(TOLS) + 3))
    for name, agg in totals.items():
        cells = []
        for tol in TOLS:
            t = agg["tol"][tol]
            p = t["matched"] / t["detected"] if t["detected"] else 0.0
            r = t["matched"] / t["truth"] if t["truth"] else 1.0
            f = 2 * p * r / (p + r) if p + r > 0 else 0.0
            cells.append(f"{p:.2f} / {r:.2f} / **{f:.2f}**")
        t = agg["tol"][0.5]
        delay = f"{t['delay'] / t['matched']:.2f}" if t["matched"] and "ruptures" not in name else "off-line"
        print(f"| {name} | " + " | ".join(cells) + f" | {delay} | {agg['secs'] / agg['streams']:.2f} |")
        rows.append({"method": name, **agg})
    passes = sorted(next(iter(totals.values()))["by_pass"])
    print("\n| method | " + " | ".join(f"pass {k + 1}: P / R / F1 ±0.5 s" for k in passes) + " |")
    print("|" + "---|" * (len(passes) + 1))
    for name, agg in totals.items():
        cells = []
        for k in passes:
            truth_n, det_n, match_n = agg["by_pass"][k]
            p = match_n / det_n if det_n else 0.0
            r = match_n / truth_n if truth_n else 1.0
            f = 2 * p * r / (p + r) if p + r > 0 else 0.0
            cells.append(f"{p:.2f} / {r:.2f} / **{f:.2f}**")
        print(f"| {name} | " + " | ".join(cells) + " |")
    streams = next(iter(totals.values()))["streams"]
    print(f"\n{streams} streams, {sum(a['seconds_of_motion'] for a in [next(iter(totals.values()))]):.0f} s of motion "
          f"in all; mneme timings include process start and file reading.")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
