#!/usr/bin/env python3
"""End-to-end `mneme learn` speed on a 16-minute 60 Hz stream (Kulić's humanoid experiment length),
pinned to one core. The stream is 24 shuffled passes over the 15 fixture clips (1-2 cycles,
±10 % warp, feature noise 0.01). Prints the real-time factor and what was learned.

    python3 benches/learn_speed.py [--minutes 16] [--epochs 1]
"""

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=16.0)
    ap.add_argument("--epochs", type=int, default=1)
    args = ap.parse_args()
    exe = os.environ.get("MNEME_BIN") or str(ROOT / "target/release/mneme")
    if not os.environ.get("MNEME_BIN"):
        subprocess.run(["cargo", "build", "--release", "-q", "-p", "mneme-cli"], cwd=ROOT, check=True)
    clips = sorted(str(p) for p in (ROOT / "fixtures/motions").glob("humanoid3d_*.txt"))
    passes = max(1, round(args.minutes * 60 / 41))  # one pass of the 15 clips is about 41 s
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run([exe, "stream", "--clips", *clips, "--out", tmp / "s.csv", "--labels", tmp / "s.json",
                        "--shuffle", "--passes", str(passes), "--cycles", "1:2", "--warp", "0.1",
                        "--noise", "0.01", "--seed", "16"], check=True, capture_output=True)
        labels = json.loads((tmp / "s.json").read_text())
        pin = ["taskset", "-c", "0"] if shutil.which("taskset") else []
        t = time.perf_counter()
        out = subprocess.run([*pin, exe, "learn", "--input", tmp / "s.csv", "--epochs", str(args.epochs),
                              "--json", tmp / "l.json"], check=True, capture_output=True, text=True)
        wall = time.perf_counter() - t
        doc = json.loads((tmp / "l.json").read_text())
    seconds = labels["frames"] / labels["rate"]
    print(f"stream: {labels['frames']} frames at {labels['rate']} Hz = {seconds / 60:.1f} min, "
          f"{len(labels['boundaries'])} true boundaries")
    print(f"mneme learn ({'one core' if pin else 'unpinned'}): {wall:.1f} s wall, "
          f"{args.epochs * seconds / wall:.0f}x real time (learner's own timing: "
          f"{doc['timing']['real_time_factor']:.0f}x)")
    print(out.stdout.splitlines()[0])


if __name__ == "__main__":
    main()
