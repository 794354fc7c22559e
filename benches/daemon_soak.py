#!/usr/bin/env python3
"""Daemon soak: sustained pose (or marker + IK) ingest into mnemed for minutes, with the default
queue policy, sampling the daemon's status: frames received, learned and dropped, queue length,
resident memory, publish-to-ingest latency (p50 / p99 / p99.9, from wall-clock stamps that
`mneme publish --stamp-now` puts in every frame) and the daemon's CPU use (all threads, % of one
core; the ingest thread spins around each frame's due time).

    python3 benches/daemon_soak.py [--rate 1000] [--minutes 10] [--markers] [--sample 30] [--poll-us 200]
        [--spin-us 1000] [--config mnemed.toml] [--mnemed path/to/another/mnemed] [--publisher path/to/another/mneme]

The recording is built from real clips (`mneme record`) at the requested rate and looped.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import signal
import subprocess
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
BIN = ROOT / "target/release"


def run(*args, check=True):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check)


def status(prefix):
    for _ in range(50):
        r = run(BIN / "mneme", "status", "--prefix", prefix, "--json", check=False)
        if r.returncode == 0:
            return json.loads(r.stdout)
        time.sleep(0.1)
    raise SystemExit(f"no status from the daemon: {r.stderr}")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (all its threads) so far."""
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--markers", action="store_true", help="publish virtual markers; the daemon solves IK")
    ap.add_argument("--sample", type=float, default=30.0, help="seconds between status samples")
    ap.add_argument("--poll-us", type=int, default=None, help="the daemon's --poll-us (default: its own)")
    ap.add_argument("--spin-us", type=int, default=None, help="the daemon's --spin-us (default: its own)")
    ap.add_argument("--mnemed", type=pathlib.Path, default=BIN / "mnemed",
                    help="the daemon binary (default: this checkout's release build), e.g. an older build to compare")
    ap.add_argument("--publisher", type=pathlib.Path, default=BIN / "mneme",
                    help="the CLI binary that runs `mneme publish` (default: this checkout's), e.g. an older build")
    ap.add_argument("--config", type=pathlib.Path, default=None,
                    help="a mnemed TOML (e.g. [learner.tree] caps, to see resident memory once they bind)")
    args = ap.parse_args()
    subprocess.run(["cargo", "build", "--release", "--quiet", "-p", "mneme-cli", "-p", "mnemed"], cwd=ROOT, check=True)
    clips = [ROOT / f"fixtures/motions/humanoid3d_{n}.txt" for n in ("walk", "punch", "jump", "kick", "run", "spin")]
    prefix = f"mneme-soak-{os.getpid()}"
    with tempfile.TemporaryDirectory() as tmp:
        rec = pathlib.Path(tmp) / "rec.mcap"
        run(BIN / "mneme", "record", "--from", *clips, "--passes", "3", "--shuffle", "--seed", "1",
            "--rate", args.rate, "--out", rec)
        daemon = subprocess.Popen([str(args.mnemed), "--prefix", prefix, "--memory-dir", str(pathlib.Path(tmp) / "mem"),
                                   "--rate", str(args.rate), "--status-every", "0",
                                   *(["--poll-us", str(args.poll_us)] if args.poll_us else []),
                                   *(["--spin-us", str(args.spin_us)] if args.spin_us is not None else []),
                                   *(["--config", str(args.config.resolve())] if args.config else [])],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        status(prefix)
        pub = [str(args.publisher), "publish", str(rec), "--prefix", prefix, "--speed", "1.0", "--loop", "--stamp-now"]
        if args.markers:
            pub.append("--markers")
        publisher = subprocess.Popen(pub, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
              f"{'markers + IK' if args.markers else 'poses'} at {args.rate:.0f} Hz for {args.minutes} min, "
              "default policy (drop-oldest)")
        print(f"{'t s':>6} {'received':>9} {'learned':>9} {'dropped':>8} {'queue':>6} {'frames/s':>9} "
              f"{'p50 µs':>7} {'p99 µs':>7} {'p99.9 µs':>8} {'max µs':>8} {'RSS MB':>7} {'CPU %':>6}")
        start = time.time()
        last = (0.0, 0, cpu_seconds(daemon.pid))
        samples = []
        while True:
            time.sleep(args.sample)
            s = status(prefix)
            t = time.time() - start
            rate = (s["received"] - last[1]) / max(t - last[0], 1e-9)
            cpu = cpu_seconds(daemon.pid)
            load = 100.0 * (cpu - last[2]) / max(t - last[0], 1e-9)
            last = (t, s["received"], cpu)
            lat = s["latency"]
            samples.append(s)
            print(f"{t:>6.0f} {s['received']:>9} {s['learned']:>9} {s['dropped']:>8} {s['queue_len']:>6} {rate:>9.0f} "
                  f"{lat['p50_ns'] / 1e3:>7.1f} {lat['p99_ns'] / 1e3:>7.1f} {lat['p999_ns'] / 1e3:>8.1f} "
                  f"{lat['max_ns'] / 1e3:>8.1f} {s['rss_bytes'] / 1e6:>7.1f} {load:>6.0f}", flush=True)
            if t >= args.minutes * 60:
                break
        publisher.send_signal(signal.SIGINT)
        publisher.wait(timeout=30)
        while (s := status(prefix))["queue_len"] > 0:
            time.sleep(0.1)
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(timeout=120)
        for line in daemon.stderr.read().splitlines():
            if "ingest:" in line:
                print("daemon:", line.split("ingest:", 1)[-1].strip())
        rss = [x["rss_bytes"] / 1e6 for x in samples]
        print(f"final: {s['received']} received, {s['learned']} learned, {s['dropped']} dropped, "
              f"{sum(s['rejected'].values())} rejected; {s['primitives']} primitives, {s['segments']} segments; "
              f"RSS {rss[0]:.1f} -> {rss[-1]:.1f} MB (min {min(rss):.1f}, max {max(rss):.1f}); "
              f"daemon exit {daemon.returncode}")


if __name__ == "__main__":
    main()
