#!/usr/bin/env python3
"""Checks that the builds `make test` runs resolve every shared dependency with the same features.

`cargo test --workspace --release` (all members, with dev-dependencies), `cargo build --release -p
mneme-cli -p mnemed` and maturin's build of `-p mneme-python` each resolve features on their own
graph. A dependency that comes out with other features in one of them is compiled again there,
and so is everything that depends on it. crates/workspace-hack asks for the union; this script
lists what still differs (nothing, when the hack is up to date) and exits 1 if anything does.

    python3 scripts/check_feature_unification.py
"""
from __future__ import annotations

import re
import subprocess
import sys

LINE = re.compile(r"^(\S+ v\S+)(?: \(.*?\))? \[(.*)\]$")


def features(*args: str) -> dict[str, set[str]]:
    out = subprocess.run(["cargo", "tree", "--prefix", "none", "-f", "{p} [{f}]", *args],
                         check=True, capture_output=True, text=True).stdout
    found: dict[str, set[str]] = {}
    for line in out.splitlines():
        m = LINE.match(line.replace(" (*)", "").strip())
        if m:
            found.setdefault(m.group(1), set()).update(f for f in m.group(2).split(",") if f)
    return found


def main() -> int:
    union = features("--workspace", "-e", "normal,build,dev")
    differences = 0
    for name, args in [("binaries", ["-p", "mneme-cli", "-p", "mnemed"]), ("wheel", ["-p", "mneme-python"])]:
        for package, feats in sorted(features(*args, "-e", "normal,build").items()):
            missing = union.get(package, feats) - feats
            if missing:
                differences += 1
                print(f"{name}: {package} lacks {', '.join(sorted(missing))}")
    if differences:
        print(f"{differences} dependencies would be compiled twice: add the features to crates/workspace-hack")
        return 1
    print("every shared dependency has the same features in all builds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
