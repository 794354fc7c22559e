"""mneme: incremental on-line learning of full-body motion primitives, for numpy users.

The package wraps mneme's Rust crates (the same code the ``mneme`` CLI and the ``mnemed`` daemon
run):

- ``GaussianHMM``, ``CategoricalHMM``, ``hmm_distance``: hidden Markov models with hmmlearn's API.
- ``Robot``, ``load_deepmimic``, ``Clip``: URDF kinematics (FK, marker IK, features) and clips.
- ``Segmenter``: on-line Kohlmorgen-Lemm segmentation with known-primitive scaffolding.
- ``Learner``, ``Memory``: the on-line learner (segmenter, primitive tree, motion graph) and what
  it learned; recognition, early recognition, generation; MCAP snapshots.
- ``read_recording``, ``write_recording``, ``inspect``: mneme MCAP files; ``dtw``: trajectory
  distance.
- ``Client``: a client of a running ``mnemed`` (publish poses, receive events, status, snapshot).

Arrays go in and out as numpy arrays (any numeric dtype and memory layout; one conversion per
call). Errors are exceptions carrying the Rust error's message: ``ValueError`` for bad values or
shapes, ``TypeError`` for non-numeric arrays, ``OSError`` for files, ``ConnectionError`` and
``TimeoutError`` for the daemon.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from . import _mneme
from ._mneme import Clip, Learner, Memory, Robot, Segmenter, dtw, inspect, load_deepmimic, write_recording
from .hmm import CategoricalHMM, ConvergenceMonitor, GaussianHMM, hmm_distance

__version__ = _mneme.__version__

__all__ = [
    "CategoricalHMM",
    "Client",
    "Clip",
    "ConvergenceMonitor",
    "GaussianHMM",
    "Learner",
    "Memory",
    "Recording",
    "Robot",
    "Segmenter",
    "dtw",
    "hmm_distance",
    "inspect",
    "load_deepmimic",
    "read_recording",
    "write_recording",
]


@dataclass(frozen=True)
class Recording:
    """A pose recording read from MCAP: ``times`` (T,), ``poses`` (T, pose_size), ``rate`` (Hz),
    ``truth`` (None, or ``{"names": [...], "segments": (N, 3) int array of start, end, label}``),
    ``source``, ``skipped`` (unusable pose messages) and ``damage`` (``(offset, what)`` of file
    problems that reading worked around)."""

    times: np.ndarray
    poses: np.ndarray
    rate: float
    truth: dict[str, Any] | None
    source: str
    skipped: int
    damage: list[tuple[int, str]]


def read_recording(path, robot: Robot | None = None) -> Recording:
    """Reads the poses of a mneme MCAP recording (``mneme record``/``mneme stream`` output, or
    ``write_recording``'s) for ``robot`` (the bundled humanoid by default)."""
    return Recording(**_mneme.read_recording_raw(path, robot))


class Client(_mneme.Client):
    """A client of a running ``mnemed`` under ``prefix``; see the native methods ``publish``,
    ``publish_many``, ``publish_markers``, ``receive_events``, ``status``, ``snapshot``, ``query``."""

    def events(self, timeout: float | None = None, idle: float | None = None) -> Iterator[dict[str, Any]]:
        """Yields learner events as they arrive. Stops after ``timeout`` seconds in all, or after
        ``idle`` seconds without an event; runs until interrupted when both are None."""
        started = last = time.monotonic()
        while True:
            now = time.monotonic()
            if timeout is not None and now - started >= timeout:
                return
            if idle is not None and now - last >= idle:
                return
            wait = 0.05
            if timeout is not None:
                wait = min(wait, max(0.0, timeout - (now - started)))
            batch = self.receive_events(wait)
            if batch:
                last = time.monotonic()
            yield from batch
