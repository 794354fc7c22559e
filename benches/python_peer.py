#!/usr/bin/env python3
"""The mneme wheel from Python against its peers, in one process (issue 9).

HMMs: ``mneme.GaussianHMM`` vs ``hmmlearn.hmm.GaussianHMM`` 0.3.3 on identical real data (the 15
fixture clips' heading-invariant features, D = 36) and identical initial parameters
(``init_params=""``, every iteration run, hmmlearn's M-step on both sides), timed around the
Python calls users make: ``fit``, ``score``, ``decode``. The log-likelihood histories are compared
to show both did the same work. Cases:

  A. K=10 ergodic, one sequence T=12000, 10 iterations.
  B. 60 sequences x 100 frames, K=8 left-to-right (banded transition matrix), 20 iterations.
  C. One segment as the primitive tree encodes it: T=90, K=8 left-to-right, 15 iterations.
  S/V. forward score and Viterbi decode over T=12000, K=10.

FK: ``mneme.Robot.fk_array`` (into a preallocated array) and ``Robot.fk`` (a dict of 4x4 arrays)
vs pinocchio 4.1.0's ``forwardKinematics`` (and ``forwardKinematics`` plus reading every joint
placement as a 4x4 array, the dict's equivalent), on the URDF both load
(fixtures/humanoid_revolute.urdf, fixed base, 28 DoF), same random configurations; link
positions are compared.

    make peers wheel && .venv-peers/bin/pip install --force-reinstall --no-deps target/wheels/mneme-*.whl
    .venv-peers/bin/python benches/python_peer.py
"""
from __future__ import annotations

import argparse
import gc
import logging
import os
import pathlib
import platform
import time

import hmmlearn
import numpy as np
import pinocchio as pin
from hmmlearn import hmm

import mneme

ROOT = pathlib.Path(__file__).resolve().parent.parent


def best_of(fn, rounds):
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def best_of_both(fn_ref, fn_ours, rounds, reps=1):
    """Best time of each, the two interleaved round by round (the machine's speed drifts): each
    round runs one peer `reps` times back to back, then the other. A pause comes before every
    switch: OpenBLAS's worker threads spin for a while after numpy's products and would otherwise
    take the cores from whatever runs next."""
    best = [float("inf"), float("inf")]
    for _ in range(rounds):
        for i, fn in enumerate((fn_ref, fn_ours)):
            time.sleep(0.3)
            for _ in range(reps):
                t0 = time.perf_counter()
                fn()
                best[i] = min(best[i], time.perf_counter() - t0)
    return best


def features() -> np.ndarray:
    robot = mneme.Robot.humanoid()
    parts = []
    for path in sorted((ROOT / "fixtures/motions").glob("humanoid3d_*.txt")):
        clip = mneme.load_deepmimic(path, rate=60.0)
        parts.append(robot.features(clip.poses, times=clip.times))
    X = np.concatenate(parts)
    reps = int(np.ceil(12000 / len(X)))
    rng = np.random.default_rng(3)
    X = np.concatenate([X] * reps)[:12000]
    return X + rng.normal(0, 0.01, X.shape)


def banded(k, stay=0.8):
    t = np.zeros((k, k))
    for i in range(k):
        if i + 1 < k:
            t[i, i], t[i, i + 1] = stay, 1 - stay
        else:
            t[i, i] = 1.0
    start = np.zeros(k)
    start[0] = 1.0
    return start, t


def init_params(X, k, lengths, ltr, seed=1):
    rng = np.random.default_rng(seed)
    if ltr:
        start, trans = banded(k)
        # Time-partition means over the sequences, shared variance.
        parts = [np.array_split(X[a:a + n], k) for a, n in zip(np.cumsum([0] + lengths[:-1]), lengths)]
        means = np.array([np.concatenate([p[s] for p in parts]).mean(axis=0) for s in range(k)])
    else:
        start = np.full(k, 1 / k)
        trans = np.full((k, k), 0.1 / (k - 1)) + np.eye(k) * (0.9 - 0.1 / (k - 1))
        means = X[rng.choice(len(X), k, replace=False)]
    covars = np.tile(X.var(axis=0) + 1e-3, (k, 1))
    return start, trans, means, covars


def make(module, k, iters, params):
    m = module.GaussianHMM(k, covariance_type="diag", n_iter=iters, tol=-np.inf, init_params="", params="stmc")
    m.startprob_, m.transmat_, m.means_, m.covars_ = params
    return m


def fit_case(name, X, lengths, k, iters, ltr, rounds, reps=3):
    params = init_params(X, k, lengths, ltr)
    models = {}

    def fit(module):
        def go():
            models[module.__name__] = make(module, k, iters, params).fit(X, lengths)
        return go

    t_ref, t_ours = best_of_both(fit(hmm), fit(mneme), rounds, reps)
    ref, ours = models[hmm.__name__], models[mneme.__name__]
    h_ref, h_ours = np.array(ref.monitor_.history), np.array(ours.monitor_.history)
    agree = float(np.max(np.abs(h_ref - h_ours) / np.abs(h_ref)))
    print(f"| {name} | {1e3 * t_ref:.1f} ms | {1e3 * t_ours:.2f} ms | {t_ref / t_ours:.1f}x | history {agree:.0e} rel. |")
    return ref, ours


def hmm_cases(rounds):
    X = features()
    print(f"data: {X.shape[0]} frames x {X.shape[1]} features of the 15 fixture clips at 60 Hz")
    print("| case | hmmlearn | mneme (from Python) | mneme faster by | agreement |")
    print("|---|---|---|---|---|")
    ref, ours = fit_case("A: fit, K=10 ergodic, T=12000, 10 iterations", X, [len(X)], 10, 10, False, rounds)
    lengths = [100] * 60
    fit_case("B: fit, 60 x 100 frames, K=8 left-to-right, 20 iterations", X[:6000], lengths, 8, 20, True, rounds)
    fit_case("C: fit, one segment T=90, K=8 left-to-right, 15 iterations", X[3000:3090], [90], 8, 15, True,
             rounds, reps=10)
    t_ref, t_ours = best_of_both(lambda: ref.score(X), lambda: ours.score(X), rounds, 3)
    print(f"| S: score, T=12000, K=10 | {1e3 * t_ref:.1f} ms | {1e3 * t_ours:.2f} ms | {t_ref / t_ours:.1f}x | "
          f"{abs(ref.score(X) - ours.score(X)) / abs(ref.score(X)):.0e} rel. |")
    t_ref, t_ours = best_of_both(lambda: ref.decode(X), lambda: ours.decode(X), rounds, 3)
    same = bool((ref.decode(X)[1] == ours.decode(X)[1]).all())
    print(f"| V: decode (Viterbi), T=12000, K=10 | {1e3 * t_ref:.1f} ms | {1e3 * t_ours:.2f} ms | "
          f"{t_ref / t_ours:.1f}x | paths {'identical' if same else 'DIFFER'} |")


def fk_cases(configs, rounds):
    urdf = ROOT / "fixtures/humanoid_revolute.urdf"
    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    robot = mneme.Robot.from_urdf(urdf)
    rng = np.random.default_rng(1)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    qs = [rng.uniform(lo, hi) for _ in range(configs)]
    names = robot.pose_names
    index = [names.index(model.names[j]) for j in range(1, model.njoints)]
    poses = []
    for q in qs:
        p = robot.rest_pose()
        for j in range(1, model.njoints):
            p[index[j - 1]] = q[model.joints[j].idx_q]
        poses.append(p)
    # Agreement on every link both know.
    worst = 0.0
    for q, p in zip(qs[:200], poses[:200]):
        pin.framesForwardKinematics(model, data, q)
        ours = robot.fk(p)
        for link, T in ours.items():
            fid = model.getFrameId(link, pin.BODY)  # BODY frames are the URDF link frames
            if fid < len(model.frames):
                worst = max(worst, float(np.abs(data.oMf[fid].translation - T[:3, 3]).max()))
    out = np.empty((len(robot.link_names), 4, 4))

    def loop(fn):
        def go():
            for q in qs:
                fn(q)
        return go

    joints = range(1, model.njoints)

    def pin_dict(q):
        pin.forwardKinematics(model, data, q)
        return {j: data.oMi[j].homogeneous for j in joints}

    def each(fn, items):
        def go():
            for x in items:
                fn(x)
        return go

    fk_array = robot.fk_array
    candidates = {
        "pin": each(lambda q: pin.forwardKinematics(model, data, q), qs),
        "pin_dict": each(pin_dict, qs),
        "arr": each(lambda p: fk_array(p, out), poses),
        "dict": each(robot.fk, poses),
        "empty": each(lambda q: None, qs),
    }
    # Interleaved rounds with the garbage collector off (as timeit does): every candidate sees the
    # same machine noise; the best round counts.
    best = {name: float("inf") for name in candidates}
    gc.collect()
    gc.disable()
    try:
        for _ in range(rounds):
            for name, fn in candidates.items():
                t0 = time.perf_counter()
                fn()
                best[name] = min(best[name], (time.perf_counter() - t0) / configs)
                gc.collect()
    finally:
        gc.enable()
    t_pin, t_pin_dict, t_arr, t_dict, t_empty = (best[n] for n in ("pin", "pin_dict", "arr", "dict", "empty"))
    print(f"\nFK on {urdf.name} ({model.nq} DoF, {len(robot.link_names)} links), {configs} configurations, "
          f"link positions agree to {worst:.1e} m; an empty loop body costs {1e6 * t_empty:.2f} µs")
    print("| call | per FK | vs pinocchio forwardKinematics |")
    print("|---|---|---|")
    print(f"| pinocchio `forwardKinematics(model, data, q)` | {1e6 * t_pin:.2f} µs | 1.00 |")
    print(f"| mneme `robot.fk_array(pose, out)` (all links, 4x4, into one array) | {1e6 * t_arr:.2f} µs | "
          f"{t_pin / t_arr:.2f}x |")
    print(f"| pinocchio `forwardKinematics` + every `oMi[j].homogeneous` in a dict | {1e6 * t_pin_dict:.2f} µs | "
          f"{t_pin / t_pin_dict:.2f}x |")
    print(f"| mneme `robot.fk(pose)` (dict of link name -> 4x4 array) | {1e6 * t_dict:.2f} µs | {t_pin / t_dict:.2f}x |")
    if worst > 1e-9:
        raise SystemExit(f"FK disagrees with pinocchio by {worst} m")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--configs", type=int, default=2000)
    ap.add_argument("--only", choices=["hmm", "fk"], help="run one half")
    args = ap.parse_args()
    logging.getLogger("hmmlearn").setLevel(logging.ERROR)  # its 'not converging' warnings at the optimum
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; Python "
          f"{platform.python_version()}; numpy {np.__version__}; hmmlearn {hmmlearn.__version__}; "
          f"pinocchio {pin.__version__}; mneme {mneme.__version__}")
    if args.only != "fk":
        hmm_cases(args.rounds)
    if args.only != "hmm":
        fk_cases(args.configs, args.rounds * 5)


if __name__ == "__main__":
    main()
