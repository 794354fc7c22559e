"""Peer comparison: reading an MCAP file written by mneme with the reference Python reader
(`mcap` package, CRC-validated chunks) against `mneme inspect` (reads every record, checks CRCs,
decodes the memory snapshot), on the same file, in the same script.

Usage: .venv/bin/python benches/mcap_read.py FILE.mcap [mneme binary] [repeats]
"""
from __future__ import annotations

import subprocess
import sys
import time

from mcap.reader import make_reader


def python_read(path: str) -> int:
    n = 0
    with open(path, "rb") as f:
        for _schema, _channel, message in make_reader(f, validate_crcs=True).iter_messages():
            n += len(message.data) > 0
    return n


def main() -> None:
    path = sys.argv[1]
    binary = sys.argv[2] if len(sys.argv) > 2 else "target/release/mneme"
    repeats = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    py, ours = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        n = python_read(path)
        py.append(time.perf_counter() - t)
        t = time.perf_counter()
        subprocess.run([binary, "inspect", path], check=True, capture_output=True)
        ours.append(time.perf_counter() - t)
    p, o = min(py), min(ours)
    print(f"{path}: {n} messages; python mcap {p * 1e3:.0f} ms, mneme inspect {o * 1e3:.0f} ms (whole process); "
          f"ratio {p / o:.1f}x")


if __name__ == "__main__":
    main()
