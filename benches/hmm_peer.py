#!/usr/bin/env python3
"""Gaussian HMMs: mneme vs hmmlearn 0.3.3 on identical real data and initial parameters, in one run.

Data: a 60 Hz stream of all 15 fixture clips (mneme stream: 4 shuffled passes, 1-3 cycles, ±20 %
speed), 36 feature channels plus the frame-to-frame differences of 7 joint channels: D = 43.
Cases (issue 3):
  A. K=10 ergodic, one sequence of T=12000, diag, 10 EM iterations: time per iteration.
  B. 60 sequences x 100 frames, K=8 left-to-right, diag, 20 iterations (mneme on 2 threads and 1).
  C. Viterbi over T=12000 (hmmlearn `decode` vs `mneme hmm score`), and forward scoring.
Both start from the same parameters (hmmlearn `init_params=""`, mneme `--init-from`), use
hmmlearn's M-step (`--hmmlearn-priors`) and run every iteration; the log-likelihood histories
are compared as a check that both did the same work. mneme's times are measured inside the
process (no start-up or file I/O); hmmlearn's around `fit`/`decode`/`score`. Each fit runs
REPEATS times from the same start on both sides; the table gives the first fit (mneme's pays for
the first touch of its buffers, a fresh process's page faults) and the best of the repeats.
A steady row follows: mneme's fits take 10-20 ms, so its first three fits all fall in a fresh
process's first 60 ms, which run slower than later ones (seen as 2.8, 2.2, 2.1, 1.7, 1.7 ms per
iteration for fits 1-5 of case A, twenty fits per process, 2026-12-22); mneme therefore runs
MNEME_REPEATS fits and the steady row gives the median of the last STEADY of them (after about
0.2 s of fitting), against the median of hmmlearn's REPEATS fits (0.8 s each, already steady).
That is the cost per iteration as in a Python session or the daemon.
(The stream has 11 852 frames, so case A's "T = 12000" is all of it.)

Paired rounds: the machine's speed drifts within seconds, and a single hmmlearn measurement and a
single mneme measurement taken a few seconds apart can fall in different phases of it. So after the
table, cases A, B (2 threads) and C (decode) are measured again in ROUNDS rounds (--rounds), each
round timing hmmlearn and then mneme back to back (steady rows for A and B, best of 5 for C); the
ratio of each round is printed, with their median and how many rounds met the issue's target.

    make peers && cargo build --release -p mneme-cli && .venv-peers/bin/python benches/hmm_peer.py [--rounds N]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import platform
import subprocess
import tempfile
import time

import hmmlearn
import numpy as np
from hmmlearn import hmm

ROOT = pathlib.Path(__file__).resolve().parent.parent
MNEME = ROOT / "target/release/mneme"


def real_features(tmp: pathlib.Path) -> np.ndarray:
    out = tmp / "stream.csv"
    clips = sorted((ROOT / "fixtures/motions").glob("humanoid3d_*.txt"))
    subprocess.run([str(MNEME), "stream", "--clips", *map(str, clips), "--out", str(out), "--shuffle", "--passes", "4",
                    "--cycles", "1:3", "--warp", "0.2", "--seed", "11"], check=True, capture_output=True)
    f = np.loadtxt(out, delimiter=",", skiprows=1)[:, 1:]
    vel = np.diff(f[:, 8:15], axis=0, prepend=f[:1, 8:15]) * 60.0
    return np.ascontiguousarray(np.hstack([f, vel]))


def model_json(k, d, topology, startprob, transmat, means, covars) -> str:
    return json.dumps({"version": 1, "n_states": k, "dim": d, "covariance": "Diagonal", "topology": topology,
                       "startprob": list(map(float, startprob)), "transmat": list(map(float, np.ravel(transmat))),
                       "means": list(map(float, np.ravel(means))), "covars": list(map(float, np.ravel(covars)))})


def settle():
    """OpenBLAS's worker threads spin for a while after numpy's products (hmmlearn's); a pause
    before each mneme run keeps them from taking its cores (as in python_peer.py)."""
    time.sleep(0.5)


REPEATS = 3
MNEME_REPEATS = 20
STEADY = 10


def run_mneme(tmp, X, lengths, init, iterations, single_thread=False):
    np.save(tmp / "x.npy", X)
    settle()
    (tmp / "init.json").write_text(init)
    args = [str(MNEME), "hmm", "fit", "--input", str(tmp / "x.npy"), "--lengths", ",".join(map(str, lengths)),
            "--init-from", str(tmp / "init.json"), "--init-params", "", "--iterations", str(iterations), "--tol", "-1",
            "--hmmlearn-priors", "--repeats", str(MNEME_REPEATS), "--out", str(tmp / "model.json"),
            "--json", str(tmp / "report.json")]
    if single_thread:
        args.append("--single-thread")
    r = subprocess.run(args, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"mneme hmm fit failed: {r.stderr}")
    rep = json.loads((tmp / "report.json").read_text())
    fits = rep["repeat_seconds_per_iteration"]
    rep["best_seconds_per_iteration"] = min(fits[:REPEATS])
    rep["steady_seconds_per_iteration"] = float(np.median(fits[-STEADY:]))
    return rep


def hmmlearn_fit(X, lengths, k, startprob, transmat, means, covars, iterations):
    """The fitted model and its time per iteration: of the first fit, the best and the median of
    REPEATS."""
    times = []
    for _ in range(REPEATS):
        m = hmm.GaussianHMM(k, covariance_type="diag", n_iter=iterations, tol=-np.inf, init_params="", params="stmc")
        m.startprob_, m.transmat_, m.means_, m.covars_ = startprob, transmat, means, covars
        t0 = time.perf_counter()
        m.fit(X, lengths)
        times.append((time.perf_counter() - t0) / iterations)
    return m, times[0], min(times), float(np.median(times))


def agree(a, b):
    return max(abs(x - y) / max(abs(y), 1.0) for x, y in zip(a, b))


def mneme_decode(tmp):
    """mneme's decode of tmp/x.npy under tmp/trained.json, five calls in one process."""
    settle()
    subprocess.run([str(MNEME), "hmm", "score", "--model", str(tmp / "trained.json"), "--input", str(tmp / "x.npy"),
                    "--repeats", "5", "--json", str(tmp / "score.json")], check=True, capture_output=True)
    return json.loads((tmp / "score.json").read_text())


def hmmlearn_decode_best(ref, X):
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        ref.decode(X)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="paired rounds after the table (0: none)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as t:
        tmp = pathlib.Path(t)
        F = real_features(tmp)
        d = F.shape[1]

        # A: K=10 ergodic, T=12000.
        X = F[:12000]
        k = 10
        start = np.full(k, 1 / k)
        trans = np.full((k, k), 0.1 / (k - 1)) + np.eye(k) * (0.9 - 0.1 / (k - 1))
        means = X[np.linspace(0, len(X) - 1, k).astype(int)]
        covars = np.tile(X.var(axis=0), (k, 1))
        case_a = (X, [len(X)], k, start, trans, means, covars, 10)
        init_a = model_json(k, d, "Ergodic", start, trans, means, covars)
        ref, t_ref, t_best, t_med = hmmlearn_fit(*case_a)
        rep = run_mneme(tmp, X, [len(X)], init_a, 10)
        diff = agree(rep["history"], ref.monitor_.history)
        rows.append((f"A fit, K=10 ergodic, T={len(X)}, per iteration, first fit", t_ref, rep["seconds_per_iteration"], diff))
        rows.append((f"A fit, same, best of {REPEATS} fits", t_best, rep["best_seconds_per_iteration"], diff))
        rows.append((f"A fit, same, steady (median, last {STEADY} of {MNEME_REPEATS} / of {REPEATS})", t_med,
                     rep["steady_seconds_per_iteration"], diff))

        # C: Viterbi and scoring over T=12000 with the trained model.
        (tmp / "trained.json").write_text((tmp / "model.json").read_text())
        t_dec, t_score = [], []
        for _ in range(5):
            t0 = time.perf_counter()
            lp_ref, path_ref = ref.decode(X)
            t_dec.append(time.perf_counter() - t0)
        for _ in range(5):
            t0 = time.perf_counter()
            ll_ref = ref.score(X)
            t_score.append(time.perf_counter() - t0)
        np.save(tmp / "x.npy", X)
        sc = mneme_decode(tmp)
        ref_a = ref
        same_path = float(np.mean(np.array(sc["viterbi_path"]) == path_ref))
        dv, ds = abs(sc["viterbi_logprob"] - lp_ref) / abs(lp_ref), abs(sc["log_likelihood"] - ll_ref) / abs(ll_ref)
        rows.append((f"C Viterbi (decode), T={len(X)}, K=10, mean of 5", np.mean(t_dec), sc["decode_seconds"], dv))
        rows.append(("C Viterbi, best of 5", min(t_dec), sc["decode_best_seconds"], dv))
        rows.append(("C forward score, mean of 5", np.mean(t_score), sc["score_seconds"], ds))
        rows.append(("C forward score, best of 5", min(t_score), sc["score_best_seconds"], ds))

        # B: 60 sequences x 100 frames, K=8 left-to-right, 20 iterations.
        k = 8
        starts = np.linspace(0, len(F) - 101, 60).astype(int)
        XB = np.ascontiguousarray(np.vstack([F[s:s + 100] for s in starts]))
        lengths = [100] * 60
        start = np.zeros(k)
        start[0] = 1.0
        trans = np.zeros((k, k))
        for i in range(k):
            trans[i, i] = 0.9 if i < k - 1 else 1.0
            if i < k - 1:
                trans[i, i + 1] = 0.1
        parts = np.array_split(np.arange(100), k)
        means = np.array([XB[:100][p].mean(axis=0) for p in parts])
        covars = np.tile(XB.var(axis=0), (k, 1))
        case_b = (XB, lengths, k, start, trans, means, covars, 20)
        ref, t_ref, t_best, t_med = hmmlearn_fit(*case_b)
        init = model_json(k, d, "LeftToRight", start, trans, means, covars)
        rep2 = run_mneme(tmp, XB, lengths, init, 20)
        rep1 = run_mneme(tmp, XB, lengths, init, 20, single_thread=True)
        diff2, diff1 = agree(rep2["history"], ref.monitor_.history), agree(rep1["history"], ref.monitor_.history)
        rows.append(("B fit, 60 x 100 frames, K=8 LR, per iteration (2 threads), first fit", t_ref, rep2["seconds_per_iteration"], diff2))
        rows.append((f"B fit, same, best of {REPEATS} fits", t_best, rep2["best_seconds_per_iteration"], diff2))
        rows.append((f"B fit, same, steady (median, last {STEADY} of {MNEME_REPEATS} / of {REPEATS})", t_med,
                     rep2["steady_seconds_per_iteration"], diff2))
        rows.append(("B fit, same, 1 thread, first fit", t_ref, rep1["seconds_per_iteration"], diff1))
        rows.append((f"B fit, same, 1 thread, best of {REPEATS} fits", t_best, rep1["best_seconds_per_iteration"], diff1))
        rows.append((f"B fit, same, 1 thread, steady", t_med, rep1["steady_seconds_per_iteration"], diff1))

        # Paired rounds: each round times hmmlearn, then mneme, back to back.
        rounds = {"A fit, steady (target 50x)": [], "B fit, 2 threads, steady (target 50x)": [],
                  "C Viterbi, best of 5 (target 20x)": []}
        for _ in range(args.rounds):
            _, _, _, h = hmmlearn_fit(*case_a)
            m = run_mneme(tmp, X, [len(X)], init_a, 10)["steady_seconds_per_iteration"]
            rounds["A fit, steady (target 50x)"].append((h, m))
            np.save(tmp / "x.npy", X)
            h = hmmlearn_decode_best(ref_a, X)
            m = mneme_decode(tmp)["decode_best_seconds"]
            rounds["C Viterbi, best of 5 (target 20x)"].append((h, m))
            _, _, _, h = hmmlearn_fit(*case_b)
            m = run_mneme(tmp, XB, lengths, init, 20)["steady_seconds_per_iteration"]
            rounds["B fit, 2 threads, steady (target 50x)"].append((h, m))

    print(f"machine: {platform.machine()}, {platform.python_implementation()} {platform.python_version()}, hmmlearn {hmmlearn.__version__}, numpy {np.__version__}")
    print(f"data: real features, D = {d}; identical initial parameters; every iteration run")
    print(f"{'case':<70} {'hmmlearn':>10} {'mneme':>10} {'ratio':>8} {'rel. diff':>10}")
    for name, a, b, diff in rows:
        print(f"{name:<70} {a * 1e3:>8.2f}ms {b * 1e3:>8.3f}ms {a / b:>7.1f}x {diff:>10.1e}")
    print(f"Viterbi paths identical on {100 * same_path:.2f} % of frames")
    if args.rounds > 0:
        print(f"paired rounds ({args.rounds}): ratio of each round (hmmlearn / mneme, timed back to back)")
        for name, pairs in rounds.items():
            ratios = [h / m for h, m in pairs]
            target = float(name.split("target ")[1].rstrip("x)"))
            met = sum(r >= target for r in ratios)
            print(f"  {name:<38} median {np.median(ratios):6.1f}x   rounds: "
                  + " ".join(f"{r:.1f}" for r in ratios) + f"   (target met in {met} of {len(ratios)}; hmmlearn "
                  + f"{min(h for h, _ in pairs) * 1e3:.1f}-{max(h for h, _ in pairs) * 1e3:.1f} ms, mneme "
                  + f"{min(m for _, m in pairs) * 1e3:.3f}-{max(m for _, m in pairs) * 1e3:.3f} ms)")


if __name__ == "__main__":
    main()
