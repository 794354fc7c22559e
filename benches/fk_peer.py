#!/usr/bin/env python3
"""Forward kinematics: mneme vs pinocchio on the same URDF and the same configurations, in one run.

Pinocchio cannot read the bundled humanoid's `spherical` joints, so both load
fixtures/humanoid_revolute.urdf (each ball joint as three hinges; scripts/make_revolute_humanoid.py),
fixed base. The script draws random joint angles within limits, times pinocchio's
`forwardKinematics` and `framesForwardKinematics` (all link frames, what mneme computes) called from
Python, runs mneme's FK on the identical configurations through `examples/fk_peer.rs`, checks the
link positions agree, and prints the ratios.

    .venv-peers/bin/python benches/fk_peer.py [--configs 2000] [--repeats 50]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import platform
import subprocess
import tempfile
import time

import numpy as np
import pinocchio as pin

ROOT = pathlib.Path(__file__).resolve().parent.parent
URDF = ROOT / "fixtures/humanoid_revolute.urdf"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    model = pin.buildModelFromUrdf(str(URDF))
    data = model.createData()
    rng = np.random.default_rng(args.seed)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    qs = [rng.uniform(lo, hi) for _ in range(args.configs)]
    names = list(model.names)[1:]
    configs = [{n: float(q[model.joints[model.getJointId(n)].idx_q]) for n in names} for q in qs]

    def best_of(fn, rounds=5):
        best = float("inf")
        for _ in range(rounds):
            t0 = time.perf_counter()
            for q in qs:
                fn(q)
            best = min(best, (time.perf_counter() - t0) / len(qs))
        return best

    t_fk = best_of(lambda q: pin.forwardKinematics(model, data, q))
    t_frames = best_of(lambda q: pin.framesForwardKinematics(model, data, q))
    t_empty = best_of(lambda q: None)

    with tempfile.TemporaryDirectory() as tmp:
        cfg = pathlib.Path(tmp) / "configs.json"
        cfg.write_text(json.dumps(configs))
        subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "fk_peer"], cwd=ROOT, check=True)
        out = subprocess.run(
            [str(ROOT / "target/release/examples/fk_peer"), str(URDF), str(cfg), str(args.repeats)],
            cwd=ROOT, check=True, capture_output=True, text=True,
        ).stdout
    res = json.loads(out)
    t_mneme = res["ns_per_fk"] * 1e-9

    # Link positions must agree (pinocchio BODY frames are the URDF link frames).
    worst = 0.0
    for q, links in zip(qs[:200], res["links"][:200]):
        pin.framesForwardKinematics(model, data, q)
        for name, pos in links.items():
            fid = model.getFrameId(name, pin.BODY)
            if fid < len(model.frames):
                worst = max(worst, float(np.max(np.abs(data.oMf[fid].translation - np.array(pos)))))

    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_implementation()} {platform.python_version()}, pinocchio {pin.__version__}")
    print(f"model: {URDF.name}: {model.nq} DoF, {res['num_links']} links; {args.configs} random configurations")
    print(f"agreement: max link position difference {worst:.2e} m over 200 configurations")
    print(f"{'implementation':<46} {'per FK':>10} {'mneme faster by':>16}")
    print(f"{'mneme forward_kinematics (Rust, all links)':<46} {t_mneme * 1e6:>8.3f} µs {'':>16}")
    print(f"{'pinocchio forwardKinematics (from Python)':<46} {t_fk * 1e6:>8.3f} µs {t_fk / t_mneme:>15.1f}x")
    print(f"{'pinocchio framesForwardKinematics (Python)':<46} {t_frames * 1e6:>8.3f} µs {t_frames / t_mneme:>15.1f}x")
    print(f"{'(empty Python loop body, for reference)':<46} {t_empty * 1e6:>8.3f} µs")
    if worst > 1e-9:
        raise SystemExit(f"FK disagrees with pinocchio by {worst} m")


if __name__ == "__main__":
    main()
