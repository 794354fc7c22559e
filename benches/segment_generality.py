#!/usr/bin/env python3
"""Do the segmenter's defaults hold on streams unlike the ones they were chosen on?

Issue 4 asks that `mneme segment` work without tuning from 10 to 240 Hz and from 6 to 100 channels.
The defaults were chosen on 60 Hz streams of the 36 heading-invariant channels. This script builds
the same shuffled streams of all 15 fixture clips (two passes, 1-2 cycles, seeds given, warp +-10 %
without noise and +-20 % with noise) in other forms, and scores `mneme segment` with its defaults
(verified and unverified, and with runs of seen segments: 48 states, `seen_runs = 2`) by
`mneme score`:

  - rates 10, 30, 60, 120 and 240 Hz of the heading-invariant channels (36);
  - channel sets at 60 Hz: 6 channels (pelvis height and tilt, both knees: a pelvis IMU and two
    goniometers), 16 (adds the root velocities, yaw rate and both hips), joints only (28), the
    heading-invariant set (36), and the 47 virtual markers in the heading frame (141 channels,
    `mneme stream --features markers`, noise in metres: 0 and 5 mm).

It prints one markdown table (P / R / F1 at +-0.5 s, micro-averaged over the streams, and the
mean detection delay). No peers needed; numpy only (the peers venv has it):

    .venv-peers/bin/python benches/segment_generality.py [--seeds 1,2,3]
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from segment_eval import CLIPS, mneme_bin, run  # same directory: one way to find and call the CLI

SIX = ["root_height", "root_up_x", "root_up_y", "root_up_z", "right_knee", "left_knee"]
SIXTEEN = SIX + ["root_vel_x", "root_vel_y", "root_vel_z", "root_yaw_rate",
                 "right_hip_rx", "right_hip_ry", "right_hip_rz", "left_hip_rx", "left_hip_ry", "left_hip_rz"]


def select(csv: Path, names, out: Path):
    """Writes the `time` column and the named channels of a stream CSV to `out`."""
    header = csv.read_text().split("\n", 1)[0].split(",")
    missing = [n for n in names if n not in header]
    if missing:
        raise SystemExit(f"{csv} has no channels {missing} (it has {header[:12]}...)")
    cols = [0] + [header.index(n) for n in names]
    data = np.loadtxt(csv, delimiter=",", skiprows=1)[:, cols]
    np.savetxt(out, data, delimiter=",", header=",".join(["time", *names]), comments="", fmt="%.9g")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="1,2,3")
    args = ap.parse_args()
    exe = mneme_bin()
    seeds = [int(s) for s in args.seeds.split(",")]
    conditions = []  # (row name, rate, features, channel subset or None, noise override)
    for rate in (10, 30, 60, 120, 240):
        conditions.append((f"{rate} Hz, 36 heading-invariant channels", rate, "heading", None, None))
    conditions.append(("60 Hz, 6 channels (pelvis height and tilt, knees)", 60, "heading", SIX, None))
    conditions.append(("60 Hz, 16 channels (+ root velocities, hips)", 60, "heading", SIXTEEN, None))
    conditions.append(("60 Hz, 28 joint channels (no root)", 60, "joints", None, None))
    conditions.append(("60 Hz, 141 marker channels (47 markers, no noise)", 60, "markers", None, 0.0))
    conditions.append(("60 Hz, 141 marker channels (5 mm noise)", 60, "markers", None, 0.005))
    print("| stream | channels | P / R / F1 ±0.5 s | without the verification | runs of seen segments | delay (s) |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        unverified_cfg = work / "unverified.toml"
        unverified_cfg.write_text("verify_block = 0.0\n")
        runs_cfg = work / "runs.toml"
        runs_cfg.write_text("seen_states = 48\nseen_runs = 2\n")
        for name, rate, features, subset, noise_override in conditions:
            totals = {"verified": [0, 0, 0, 0.0], "unverified": [0, 0, 0, 0.0], "runs": [0, 0, 0, 0.0]}
            channels = None
            for seed in seeds:
                for warp, noise in ((0.1, 0.0), (0.2, 0.02)):
                    if noise_override is not None:
                        noise = noise_override if warp == 0.2 else 0.0
                    csv, labels = work / "s.csv", work / "s.json"
                    run([exe, "stream", "--clips", *CLIPS, "--out", str(csv), "--labels", str(labels), "--shuffle",
                         "--passes", "2", "--cycles", "1:2", "--warp", str(warp), "--noise", str(noise),
                         "--seed", str(seed), "--rate", str(rate), "--features", features])
                    if subset:
                        sub = work / "sub.csv"
                        select(csv, subset, sub)
                        csv = sub
                    channels = len(csv.read_text().split("\n", 1)[0].split(",")) - 1
                    for kind, extra in (("verified", []), ("unverified", ["--config", str(unverified_cfg)]),
                                        ("runs", ["--config", str(runs_cfg)])):
                        out = work / "b.json"
                        run([exe, "segment", "--input", str(csv), "--json", str(out), *extra])
                        sc = work / "score.json"
                        run([exe, "score", "--labels", str(labels), "--boundaries", str(out), "--json", str(sc)])
                        entry = next(e for e in json.loads(sc.read_text())["scores"] if e["tolerance"] == 0.5)
                        c = entry["counts"]
                        t = totals[kind]
                        t[0] += c["truth"]
                        t[1] += c["detected"]
                        t[2] += c["matched"]
                        t[3] += (entry["mean_delay"] or 0.0) * c["matched"]
            cells = []
            for kind in ("verified", "unverified", "runs"):
                truth, det, match, _ = totals[kind]
                p = match / det if det else 0.0
                r = match / truth if truth else 1.0
                f = 2 * p * r / (p + r) if p + r else 0.0
                cells.append(f"{p:.2f} / {r:.2f} / **{f:.2f}**")
            v = totals["verified"]
            delay = v[3] / v[2] if v[2] else float("nan")
            print(f"| {name} | {channels} | {cells[0]} | {cells[1]} | {cells[2]} | {delay:.2f} |", flush=True)
    print(f"\nseeds {args.seeds}, two streams per seed (warp ±10 % without noise, ±20 % with feature "
          f"noise 0.02, or 5 mm on markers); 29 true boundaries per stream.", file=sys.stderr)


if __name__ == "__main__":
    main()
