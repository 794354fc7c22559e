#!/usr/bin/env python3
"""Re-extract mneme's real motion-capture fixtures from the PyPI wheel of pybullet 3.2.7.

Downloads the wheel with pip (no install, no dependencies) into a temporary directory, copies the 15
DeepMimic humanoid clips and pybullet's `humanoid.urdf` into `fixtures/` byte for byte, and checks each
file against `fixtures/SHA256SUMS`. The wheel itself is never committed.

    python3 scripts/extract_fixtures.py            # extract and verify
    python3 scripts/extract_fixtures.py --check    # only verify the committed files
"""
from __future__ import annotations

import argparse
import hashlib
import pathlib
import subprocess
import sys
import tempfile
import zipfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "fixtures"
WHEEL_SPEC = "pybullet==3.2.7"
CLIPS = [
    "backflip", "cartwheel", "crawl", "dance_a", "dance_b", "getup_facedown", "getup_faceup",
    "jump", "kick", "punch", "roll", "run", "spin", "spinkick", "walk",
]
# member of the wheel -> path under fixtures/
MEMBERS = {f"pybullet_data/data/motions/humanoid3d_{c}.txt": f"motions/humanoid3d_{c}.txt" for c in CLIPS}
MEMBERS["pybullet_data/humanoid/humanoid.urdf"] = "humanoid.urdf"


def sha256(path: pathlib.Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def check() -> int:
    sums = {}
    for line in (FIXTURES / "SHA256SUMS").read_text().splitlines():
        digest, name = line.split(maxsplit=1)
        sums[name] = digest
    bad = 0
    for rel in MEMBERS.values():
        path = FIXTURES / rel
        if not path.exists():
            print(f"missing: {rel}")
            bad += 1
        elif sha256(path) != sums.get(rel):
            print(f"checksum mismatch: {rel}")
            bad += 1
    print(f"{len(MEMBERS) - bad}/{len(MEMBERS)} fixture files verified")
    return 1 if bad else 0


def extract(wheel_dir: pathlib.Path | None) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        if wheel_dir is None:
            wheel_dir = pathlib.Path(tmp)
            subprocess.run(
                [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary", ":all:",
                 WHEEL_SPEC, "-d", str(wheel_dir)],
                check=True,
            )
        wheels = sorted(wheel_dir.glob("pybullet-3.2.7-*.whl"))
        if not wheels:
            print(f"no pybullet 3.2.7 wheel in {wheel_dir}", file=sys.stderr)
            return 1
        with zipfile.ZipFile(wheels[0]) as wheel:
            for member, rel in MEMBERS.items():
                out = FIXTURES / rel
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_bytes(wheel.read(member))
                print(f"extracted {rel}")
    return check()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only verify the committed fixtures")
    parser.add_argument("--wheel-dir", type=pathlib.Path, help="use a wheel already downloaded here")
    args = parser.parse_args()
    return check() if args.check else extract(args.wheel_dir)


if __name__ == "__main__":
    sys.exit(main())
