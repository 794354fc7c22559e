#!/usr/bin/env python3
"""Physics playback: mneme (rapier) vs pybullet on the same humanoid and clip, in one run.

Both load the bundled humanoid.urdf (pybullet with globalScaling 0.25, Y up, as DeepMimic does),
play the same DeepMimic clip at 240 Hz with PD position motors on every joint (pybullet:
setJointMotorControlMultiDofArray POSITION_CONTROL, targets interpolated like mneme's), and report
the step time and the joint tracking RMS. pybullet's step time includes the Python loop that commands
and reads the 12 joints (as a pybullet user pays it); its `stepSimulation` alone is shown too. mneme runs through `mneme play --json` (its wall time
covers the simulation only). Root modes: fixed (both pin the base), kinematic (pybullet re-places
the base every step; mneme servos a free root) and free (on a plane).

    .venv-peers/bin/python benches/playback_peer.py [--clip walk] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import platform
import subprocess
import tempfile
import time

import numpy as np
import pybullet as p
import pybullet_data

ROOT = pathlib.Path(__file__).resolve().parent.parent
URDF = ROOT / "fixtures/humanoid.urdf"
# DeepMimic frame layout after [duration, root pos (3), root quat (4)]: joint name, number of values.
LAYOUT = [("chest", 4), ("neck", 4), ("right_hip", 4), ("right_knee", 1), ("right_ankle", 4),
          ("right_shoulder", 4), ("right_elbow", 1), ("left_hip", 4), ("left_knee", 1), ("left_ankle", 4),
          ("left_shoulder", 4), ("left_elbow", 1)]


def slerp(a, b, t):
    a, b = np.asarray(a, float), np.asarray(b, float)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + t * (b - a)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    return (math.sin((1 - t) * th) * a + math.sin(t * th) * b) / math.sin(th)


def angle(a, b):
    return 2 * math.acos(min(1.0, abs(float(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))))


def load_clip(name):
    frames = json.loads((ROOT / f"fixtures/motions/humanoid3d_{name}.txt").read_text())["Frames"]
    times = np.concatenate([[0.0], np.cumsum([f[0] for f in frames[:-1]])])
    return times, [np.array(f) for f in frames]


def sample(times, frames, t):
    """Root (pos, quat wxyz) and {joint: value} at t: slerp for quaternions, lerp otherwise."""
    t = min(max(t, times[0]), times[-1])
    i = min(max(int(np.searchsorted(times, t, side="right")), 1), len(times) - 1)
    s = (t - times[i - 1]) / (times[i] - times[i - 1])
    a, b = frames[i - 1], frames[i]
    pos = a[1:4] + s * (b[1:4] - a[1:4])
    rot = slerp(a[4:8], b[4:8], s)
    out, k = {}, 8
    for name, n in LAYOUT:
        out[name] = slerp(a[k:k + 4], b[k:k + 4], s) if n == 4 else np.array([a[k] + s * (b[k] - a[k])])
        k += n
    return pos, rot, out


def xyzw(q):
    return [q[1], q[2], q[3], q[0]]


def pybullet_run(times, frames, mode, rate=240.0):
    cid = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath())
    p.setGravity(0, -9.8, 0)
    p.setTimeStep(1.0 / rate)
    if mode == "free":
        plane = p.loadURDF("plane_implicit.urdf", [0, 0, 0], p.getQuaternionFromEuler([-math.pi / 2, 0, 0]))
        p.changeDynamics(plane, -1, lateralFriction=0.9)
    pos, rot, _ = sample(times, frames, 0.0)
    body = p.loadURDF(str(URDF), list(pos), xyzw(rot), globalScaling=0.25, useFixedBase=(mode == "fixed"),
                      flags=p.URDF_MAINTAIN_LINK_ORDER)
    index = {p.getJointInfo(body, j)[1].decode(): j for j in range(p.getNumJoints(body))}
    joints = [index[name] for name, _ in LAYOUT]
    _, _, q0 = sample(times, frames, 0.0)
    for (name, n), j in zip(LAYOUT, joints):
        p.resetJointStateMultiDof(body, j, xyzw(q0[name]) if n == 4 else list(q0[name]))
        p.setJointMotorControlMultiDof(body, j, p.POSITION_CONTROL, targetPosition=[0, 0, 0, 1] if n == 4 else [0],
                                       force=[0, 0, 0] if n == 4 else [0])
    steps = int(round((times[-1] - times[0]) * rate))
    sq = np.zeros(len(LAYOUT))
    forces = [[600.0] * 3 if n == 4 else [600.0] for _, n in LAYOUT]
    t0 = time.perf_counter()
    in_step = 0.0
    for k in range(1, steps + 1):
        t = k / rate
        pos, rot, q = sample(times, frames, t)
        if mode == "kinematic":
            p.resetBasePositionAndOrientation(body, list(pos), xyzw(rot))
        targets = [xyzw(q[name]) if n == 4 else list(q[name]) for name, n in LAYOUT]
        p.setJointMotorControlMultiDofArray(body, joints, p.POSITION_CONTROL, targetPositions=targets,
                                            positionGains=[0.5] * len(joints), velocityGains=[1.0] * len(joints),
                                            forces=forces)
        ts = time.perf_counter()
        p.stepSimulation()
        in_step += time.perf_counter() - ts
        for m, ((name, n), j) in enumerate(zip(LAYOUT, joints)):
            state = p.getJointStateMultiDof(body, j)[0]
            e = angle([state[3], *state[:3]], q[name]) if n == 4 else abs(state[0] - q[name][0])
            sq[m] += e * e
    wall = time.perf_counter() - t0
    p.disconnect(cid)
    return wall / steps, float(np.mean(np.sqrt(sq / steps))), in_step / steps


def mneme_run(clip, mode, repeats):
    subprocess.run(["cargo", "build", "--release", "--quiet", "-p", "mneme-cli"], cwd=ROOT, check=True)
    best = None
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):
            js = pathlib.Path(tmp) / "p.json"
            subprocess.run([str(ROOT / "target/release/mneme"), "play", "--clip",
                            str(ROOT / f"fixtures/motions/humanoid3d_{clip}.txt"), "--root", mode,
                            "--out", str(pathlib.Path(tmp) / "p.mcap"), "--json", str(js)],
                           check=True, capture_output=True)
            r = json.loads(js.read_text())
            per_step = r["wall_seconds"] / r["steps"]
            if best is None or per_step < best[0]:
                best = (per_step, r["mean_rms"], r["steps"])
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", default="walk")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    times, frames = load_clip(args.clip)
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_implementation()} "
          f"{platform.python_version()}, pybullet API {p.getAPIVersion()}")
    print(f"clip: {args.clip}, {times[-1]:.2f} s at 240 Hz physics; real time is 4167 µs per step")
    print(f"{'root':<10} {'mneme µs/step':>14} {'x RT':>6} {'rms rad':>8} {'pybullet µs/step':>17} {'x RT':>6} "
          f"{'rms rad':>8} {'pybullet/mneme':>15} {'stepSimulation only':>20}")
    for mode in ("fixed", "kinematic", "free"):
        pb = min((pybullet_run(times, frames, mode) for _ in range(args.repeats)), key=lambda r: r[0])
        mn = mneme_run(args.clip, mode, args.repeats)
        rt = 1 / 240
        print(f"{mode:<10} {mn[0] * 1e6:>14.1f} {rt / mn[0]:>6.1f} {mn[1]:>8.4f} {pb[0] * 1e6:>17.1f} "
              f"{rt / pb[0]:>6.1f} {pb[1]:>8.4f} {pb[0] / mn[0]:>14.2f}x {pb[2] * 1e6:>9.1f} µs ({pb[2] / mn[0]:.2f}x)")


if __name__ == "__main__":
    main()
