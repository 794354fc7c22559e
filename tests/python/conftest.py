"""Shared fixtures of the Python test suite: paths and the `mneme` binary under test."""
from __future__ import annotations

import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def root() -> pathlib.Path:
    return ROOT


@pytest.fixture(scope="session")
def mneme_bin() -> pathlib.Path:
    path = pathlib.Path(os.environ.get("MNEME_BIN", ROOT / "target/release/mneme"))
    if not path.exists():
        subprocess.run(["cargo", "build", "--release", "-p", "mneme-cli"], cwd=ROOT, check=True)
    return path


@pytest.fixture(scope="session")
def clips(root: pathlib.Path) -> list[pathlib.Path]:
    return sorted((root / "fixtures/motions").glob("humanoid3d_*.txt"))
