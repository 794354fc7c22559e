"""mnemed beside a (simulated) mocap rig: `mneme publish` streams a recording over iceoryx2 shared
memory; the daemon's memory equals what `mneme replay` learns from the same recording; kill -9 at
any moment loses at most what came after the last snapshot and never the stored memory."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import cbor2
import pytest
from mcap.reader import make_reader


def run(*args, check=True):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check)


def memory_of(path):
    with open(path, "rb") as f:
        last = None
        for _, _, m in make_reader(f).iter_messages(topics=["/mneme/memory"]):
            last = m.data
    return cbor2.loads(last)


def record(tmp_path_factory, mneme_bin, clips, passes):
    """A 30 Hz recording of shuffled passes over walk, punch, jump and kick."""
    d = tmp_path_factory.mktemp("daemon")
    picked = [c for c in clips if c.stem.removeprefix("humanoid3d_") in ("walk", "punch", "jump", "kick")]
    run(mneme_bin, "record", "--from", *picked, "--passes", str(passes), "--shuffle", "--seed", "7", "--rate", "30",
        "--out", d / "rec.mcap")
    return d / "rec.mcap"


@pytest.fixture(scope="module")
def recording(tmp_path_factory, mneme_bin, clips):
    return record(tmp_path_factory, mneme_bin, clips, 2)


class Daemon:
    def __init__(self, mneme_bin, prefix, memory, *extra):
        self.prefix = prefix
        self.bin = mneme_bin
        self.proc = subprocess.Popen(
            [str(mneme_bin.parent / "mnemed"), "--prefix", prefix, "--memory-dir", str(memory), "--rate", "30",
             "--policy", "block", "--log", "info", *map(str, extra)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.status()  # up

    def status(self, timeout=15.0):
        start = time.time()
        while True:
            res = run(self.bin, "status", "--prefix", self.prefix, "--json", check=False)
            if res.returncode == 0:
                return json.loads(res.stdout)
            assert self.proc.poll() is None, self.proc.stderr.read()
            assert time.time() - start < timeout, res.stderr
            time.sleep(0.05)

    def wait_learned(self, n, timeout=30.0):
        start = time.time()
        while (s := self.status())["learned"] < n:
            assert time.time() - start < timeout, json.dumps(s)
            time.sleep(0.05)
        return s

    def stop(self, sig=signal.SIGTERM):
        self.proc.send_signal(sig)
        self.proc.wait(timeout=30)
        return self.proc.returncode, self.proc.stderr.read()


def frames_of(path):
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages(topics=["/mneme/pose"]))


def test_daemon_learns_what_replay_learns(tmp_path, mneme_bin, recording):
    prefix = f"mneme-py-{os.getpid()}-a"
    d = Daemon(mneme_bin, prefix, tmp_path / "mem", "--snapshot-every", "0")
    watcher = subprocess.Popen([str(mneme_bin), "watch", "--prefix", prefix, "--seconds", "20", "--count", "5"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # The watcher says when it is subscribed; events from then on reach it.
    assert watcher.stderr.readline().startswith(f"watching {prefix}/events"), watcher.poll()
    pub = run(mneme_bin, "publish", recording, "--prefix", prefix, "--speed", "max")
    n = frames_of(recording)
    assert f"published {n} poses" in pub.stdout
    out, err = watcher.communicate(timeout=30)
    lines = out.splitlines()
    assert len(lines) == 5 and any("segment frames 0-" in l for l in lines), (out, err)
    s = d.wait_learned(n)
    assert s["dropped"] == 0 and sum(s["rejected"].values()) == 0 and s["received"] == n
    code, log = d.stop()
    assert code == 0, log
    snaps = sorted((tmp_path / "mem").glob("snapshot-*.mcap"))
    assert len(snaps) == 1 and "snapshot 1 written" in log
    run(mneme_bin, "replay", recording, "--out", tmp_path / "replay.mcap")
    assert memory_of(snaps[0]) == memory_of(tmp_path / "replay.mcap")  # determinism across the two modes


@pytest.fixture(scope="module")
def long_recording(tmp_path_factory, mneme_bin, clips):
    """Five passes: long enough for primitives to form (three exemplars each)."""
    return record(tmp_path_factory, mneme_bin, clips, 5)


def test_daemon_publishes_early_predictions_at_the_configured_rate(tmp_path, mneme_bin, long_recording):
    """`[learner] early_every = 6` in the TOML: while a segment is open the daemon publishes the
    predictor's best primitive every 6 frames of it, and names only primitives it has learned."""
    recording = long_recording
    prefix = f"mneme-py-{os.getpid()}-p"
    config = tmp_path / "mnemed.toml"
    config.write_text("[learner]\nearly_every = 6\n")
    d = Daemon(mneme_bin, prefix, tmp_path / "mem", "--snapshot-every", "0", "--config", config)
    watcher = subprocess.Popen([str(mneme_bin), "watch", "--prefix", prefix, "--seconds", "60"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert watcher.stderr.readline().startswith(f"watching {prefix}/events"), watcher.poll()
    run(mneme_bin, "publish", recording, "--prefix", prefix, "--speed", "max")
    d.wait_learned(frames_of(recording))
    time.sleep(0.3)  # the last events reach the watcher
    watcher.send_signal(signal.SIGINT)
    out, err = watcher.communicate(timeout=30)
    code, log = d.stop()
    assert code == 0, log
    early = [l.split("after ", 1)[1] for l in out.splitlines() if "after " in l and " frames: primitive " in l]
    assert len(early) >= 10, out[-2000:]
    created = {int(l.rsplit("new primitive ", 1)[1].split()[0]) for l in out.splitlines() if "new primitive " in l}
    for line in early:
        frames, rest = line.split(" frames: primitive ")
        assert int(frames) > 0 and int(frames) % 6 == 0, line
        primitive, share = rest.split(" (", 1)
        assert int(primitive) in created, (line, created)  # announced before it is predicted
        assert 0.0 <= float(share.split(" %")[0]) <= 100.0, line


def newest(mem):
    snaps = sorted(mem.glob("snapshot-*.mcap"))
    return snaps[-1] if snaps else None


def test_kill_9_at_several_points_loses_at_most_the_frames_since_the_last_snapshot(tmp_path, mneme_bin, recording):
    prefix = f"mneme-py-{os.getpid()}-b"
    mem = tmp_path / "mem"
    n = frames_of(recording)
    learned = 0
    for round_, delay in enumerate((0.6, 1.3, 2.2)):
        before = newest(mem)
        stored = memory_of(before) if before is not None else None  # read while no daemon rotates them
        d = Daemon(mneme_bin, prefix, mem, "--snapshot-every", "0.2")
        if stored is not None:
            # The restart restored exactly the newest snapshot: a snapshot taken now holds the same memory.
            run(mneme_bin, "status", "--prefix", prefix, "--snapshot")
            start = time.time()
            while newest(mem) == before:
                assert time.time() - start < 10
                time.sleep(0.02)
            assert memory_of(newest(mem)) == stored, f"round {round_}: restored memory differs"
        publisher = subprocess.Popen([str(mneme_bin), "publish", str(recording), "--prefix", prefix, "--speed", "2"],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(delay)
        d.stop(signal.SIGKILL)
        publisher.kill()  # the publisher dies mid-stream too
        publisher.wait()
        last = memory_of(newest(mem))  # every snapshot left behind loads
        assert last["counters"]["frames"] >= learned, "learning continued from the restored memory"
        assert last["counters"]["frames"] - learned < n
        learned = last["counters"]["frames"]
    assert learned > 0
    # A last restart learns a whole new publication on top of the newest snapshot.
    d = Daemon(mneme_bin, prefix, mem, "--snapshot-every", "0")
    assert d.status()["learned"] == 0
    run(mneme_bin, "publish", recording, "--prefix", prefix, "--speed", "max")
    # With a 30 s limit this wait timed out in 2 of 26 runs. The likely cause, found later: a
    # publisher that starts right after the daemon could lose every frame it sent before the daemon
    # had attached to it (an iceoryx2 race, now avoided by mneme_bus::CONNECT_SETTLE); the marker
    # test below lost all its frames that way in 1 of 3 runs. On an idle machine this takes under
    # a second; the full status is in the message if it recurs.
    d.wait_learned(n, timeout=120.0)
    code, log = d.stop()
    assert code == 0 and "restored" in log, log
    final = memory_of(newest(mem))
    assert final["counters"]["frames"] == learned + n


def test_marker_frames_are_solved_by_ik_and_learned(tmp_path, mneme_bin, recording):
    prefix = f"mneme-py-{os.getpid()}-c"
    d = Daemon(mneme_bin, prefix, tmp_path / "mem", "--snapshot-every", "0")
    pub = run(mneme_bin, "publish", recording, "--prefix", prefix, "--speed", "max", "--markers")
    n = frames_of(recording)
    assert f"published {n} marker frames" in pub.stdout
    s = d.wait_learned(n)
    assert sum(s["rejected"].values()) == 0 and s["dropped"] == 0
    code, log = d.stop()
    assert code == 0, log
    memory = memory_of(sorted((tmp_path / "mem").glob("snapshot-*.mcap"))[-1])
    # IK-solved poses segment like the exact ones, if not identically (on this short recording they
    # form fewer primitives: velocity features amplify the IK's small errors).
    run(mneme_bin, "replay", recording, "--out", tmp_path / "exact.mcap")
    exact = memory_of(tmp_path / "exact.mcap")
    assert memory["counters"]["frames"] == n
    assert memory["counters"]["segments"] * 2 >= exact["counters"]["segments"], (memory["counters"], exact["counters"])


def test_generate_request_performs_learned_motion_on_the_physics_humanoid(tmp_path, mneme_bin, clips):
    prefix = f"mneme-py-{os.getpid()}-d"
    picked = [c for c in clips if c.stem.removeprefix("humanoid3d_") in ("walk", "punch", "jump", "kick", "run")]
    recording = tmp_path / "rec.mcap"
    run(mneme_bin, "record", "--from", *picked, "--passes", "8", "--shuffle", "--seed", "8", "--rate", "30",
        "--out", recording)
    mem = tmp_path / "mem"
    d = Daemon(mneme_bin, prefix, mem, "--snapshot-every", "0")
    # Nothing learned yet: a clear refusal, and the daemon carries on.
    early = run(mneme_bin, "generate", "--prefix", prefix, "--json", check=False)
    assert early.returncode != 0 and "no transitions learned yet" in early.stderr
    n = frames_of(recording)
    run(mneme_bin, "publish", recording, "--prefix", prefix, "--speed", "max")
    status = d.wait_learned(n)
    assert status["edges"] > 0
    # Queries answer from the memory as it is: the tree, the graph, one primitive.
    tree = json.loads(run(mneme_bin, "query", "--prefix", prefix, "tree").stdout)
    leaves = [node["id"] for node in tree if node["primitive"]]
    assert len(leaves) == status["primitives"] and all(node["states"] for node in tree if node["primitive"])
    graph = json.loads(run(mneme_bin, "query", "--prefix", prefix, "graph").stdout)
    assert len(graph["edges"]) == status["edges"] and set(graph["primitives"]) <= set(leaves)
    busiest = max(graph["primitives"], key=lambda p: sum(e["count"] for e in graph["edges"] if e["from"] == p))
    prim = json.loads(run(mneme_bin, "query", "--prefix", prefix, "primitive", busiest).stdout)
    assert prim["node"]["id"] == busiest and prim["segments"] > 0 and prim["mean_frames"] > 0
    assert abs(sum(p for _, p in prim["successors"]) - 1.0) < 1e-9
    missing = run(mneme_bin, "query", "--prefix", prefix, "primitive", "987654", check=False)
    assert missing.returncode != 0 and "no primitive 987654" in missing.stderr
    res = run(mneme_bin, "generate", "--prefix", prefix, "--steps", "6", "--seed", "3", "--json")
    reply = json.loads(res.stdout)
    assert reply["status"] == 0 and 1 <= reply["walk_len"] <= 6, reply
    assert reply["mean_rms"] < 0.15 and reply["steps"] == round(reply["duration_s"] * 240)
    path = reply["path"]
    assert path.startswith(str(mem / "generated")), path
    with open(path, "rb") as f:
        topics = {c.topic for _, c, _ in make_reader(f).iter_messages()}
    assert {"/mneme/pose", "/tf", "/mneme/reference/pose", "/mneme/playback", "/labels"} <= topics
    # The same request on the same memory gives the same walk and tracking.
    again = json.loads(run(mneme_bin, "generate", "--prefix", prefix, "--steps", "6", "--seed", "3", "--json").stdout)
    assert again["walk"] == reply["walk"] and again["mean_rms"] == reply["mean_rms"]
    bad = run(mneme_bin, "generate", "--prefix", prefix, "--start", "987654", check=False)
    assert bad.returncode != 0 and "unknown primitive 987654" in bad.stderr
    assert d.status()["learned"] == n  # ingest and learning carried on
    code, log = d.stop()
    assert code == 0 and "generate request" in log, log
