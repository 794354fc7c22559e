"""The wheel's daemon client end to end: the test starts mnemed, `mneme.Client` publishes a recording's
poses over iceoryx2, receives the learner's events, asks for status, a snapshot and the tree, and
the memory the daemon stores equals what `mneme.Learner` learns from the same poses."""
from __future__ import annotations

import os
import subprocess
import time

import numpy as np
import pytest

import mneme


@pytest.fixture
def daemon(tmp_path, mneme_bin):
    prefix = f"mneme-wheel-{os.getpid()}"
    proc = subprocess.Popen(
        [str(mneme_bin.parent / "mnemed"), "--prefix", prefix, "--memory-dir", str(tmp_path / "mem"), "--rate", "30",
         "--policy", "block", "--snapshot-every", "0", "--log", "info"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    yield prefix, tmp_path / "mem", proc
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def wait_status(client, proc, timeout=20.0):
    start = time.time()
    while True:
        try:
            return client.status(timeout=1.0)
        except (TimeoutError, ConnectionError):
            assert proc.poll() is None, proc.stderr.read()
            assert time.time() - start < timeout, "mnemed did not answer"


def test_client_publishes_receives_events_and_controls_the_daemon(daemon, clips):
    prefix, mem, proc = daemon
    robot = mneme.Robot.humanoid()
    chosen = [c for c in clips if c.stem.removeprefix("humanoid3d_") in ("walk", "punch", "kick", "jump")]
    # Each clip played twice in a row, at 30 Hz, placed one after the other on the ground.
    poses = np.concatenate([np.concatenate([mneme.load_deepmimic(c, rate=30).poses] * 2) for c in chosen])
    client = mneme.Client(prefix)
    assert client.prefix == prefix
    status = wait_status(client, proc)
    assert status["received"] == 0
    start = time.time()
    while not client.connected:
        assert time.time() - start < 10
        time.sleep(0.01)
    assert client.publish_many(poses, 30.0, realtime=False) == len(poses)
    start = time.time()
    while (s := client.status())["learned"] < len(poses):
        assert time.time() - start < 60, s
        time.sleep(0.05)
    assert s["received"] == len(poses) and s["dropped"] == 0 and sum(s["rejected"].values()) == 0
    events = list(client.events(timeout=10.0, idle=1.0))
    kinds = {e["kind"] for e in events}
    assert "segment_closed" in kinds, events[:5]
    closed = [e for e in events if e["kind"] == "segment_closed"]
    assert closed[0]["a"] == 0 and all(e["b"] > e["a"] for e in closed)
    # A bad frame is counted by the daemon, not raised by the client; wrong sizes are caught here.
    client.publish(np.full(robot.pose_size, np.nan))
    with pytest.raises(ValueError, match="values"):
        client.publish(np.zeros(3))
    start = time.time()
    while client.status()["rejected"]["non_finite"] < 1:
        assert time.time() - start < 10
        time.sleep(0.05)
    snap = client.snapshot()
    assert snap["snapshots"] == 1 and snap["last_snapshot"] >= 1
    tree = client.query("tree")
    assert isinstance(tree, list) and tree[0]["parent"] is None
    proc.terminate()
    assert proc.wait(timeout=30) == 0
    stored = mneme.Memory.load(mem)
    # The same poses through the wheel's own learner: the daemon learned exactly this.
    features = robot.features(poses, rate=30.0)
    learner = mneme.Learner(rate=30.0, channels=robot.feature_names)
    learner.push_many(features)
    learner.flush()  # the daemon closes the stream on SIGTERM
    assert stored.epochs == learner.memory.epochs == 1
    assert stored.counters["frames"] == learner.memory.counters["frames"] == len(poses)
    assert stored.tree() == learner.memory.tree()
    assert stored.segments == learner.memory.segments
    # (Not bit-equal: the daemon differentiates at the frames' nanosecond timestamps, the wheel at
    # exact 1/30 s steps, which moves the calibration in the 7th digit.)
    with pytest.raises(TimeoutError):
        client.status(timeout=0.3)
