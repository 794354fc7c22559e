"""The wheel's kinematics, segmenter, learner and MCAP functions give what the CLI gives on the
same input, and what the peers give where one exists (pybullet's FK through the committed
reference); memories round-trip through MCAP; bad input raises clear exceptions."""
from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np
import pytest

import mneme


def run(*args):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=True)


def load_csv(path):
    X = np.loadtxt(path, delimiter=",", skiprows=1)
    return np.ascontiguousarray(X[:, 1:])


@pytest.fixture(scope="module")
def stream(tmp_path_factory, mneme_bin, clips):
    """A 30 Hz feature stream of six real clips (two passes, 2-4 cycles each, time-warped), as the
    CLI builds it: about a minute of motion."""
    d = tmp_path_factory.mktemp("wheel")
    chosen = [c for c in clips if c.stem.removeprefix("humanoid3d_") in ("walk", "punch", "kick", "jump", "run", "spin")]
    run(mneme_bin, "stream", "--clips", *chosen, *chosen, "--out", d / "s.csv", "--rate", "30", "--seed", "4",
        "--cycles", "2:4", "--warp", "0.1")
    return d, load_csv(d / "s.csv")


@pytest.fixture(scope="module")
def learned(stream, mneme_bin):
    """`mneme learn` over the stream (2 epochs): its JSON report and its stored memory."""
    d, X = stream
    run(mneme_bin, "learn", "--input", d / "s.csv", "--epochs", "2", "--json", d / "learn.json",
        "--memory-out", d / "memory.json")
    return json.loads((d / "learn.json").read_text()), d / "memory.json"


# ---------------------------------------------------------------------------------------------
# Kinematics


def test_fk_matches_pybullet_reference(root):
    robot = mneme.Robot.from_urdf(root / "fixtures/humanoid.urdf")  # recognised: scale 0.25, Y up
    doc = json.loads((root / "fixtures/reference/pybullet_fk.json").read_text())
    names = robot.pose_names
    worst = 0.0
    for entry in doc["poses"][:100]:
        pose = robot.rest_pose()
        pose[:3] = entry["root_position"]
        pose[3:7] = entry["root_quaternion_wxyz"]
        for joint, values in entry["joints"].items():
            if len(values) == 4:
                at = names.index(f"{joint}_qw")
                pose[at:at + 4] = values
            else:
                pose[names.index(joint)] = values[0]
        frames = robot.fk(pose)
        assert set(frames) == set(entry["links"]) == set(robot.link_names)
        for link, ref in entry["links"].items():
            worst = max(worst, float(np.abs(frames[link][:3, 3] - ref["position"]).max()))
            assert frames[link].shape == (4, 4) and frames[link].dtype == np.float64
    assert worst < 1e-5, worst


def test_fk_array_and_out_buffer(root):
    robot = mneme.Robot.humanoid()
    clip = mneme.load_deepmimic(root / "fixtures/motions/humanoid3d_kick.txt")
    pose = clip.poses[10]
    stacked = robot.fk_array(pose)
    frames = robot.fk(pose)
    assert stacked.shape == (len(robot.link_names), 4, 4)
    for i, name in enumerate(robot.link_names):
        assert np.array_equal(stacked[i], frames[name])
    out = np.empty_like(stacked)
    assert robot.fk_array(pose, out=out) is out and np.array_equal(out, stacked)
    with pytest.raises(ValueError, match="C-contiguous"):
        robot.fk_array(pose, out=np.asfortranarray(np.empty_like(stacked)))
    with pytest.raises(ValueError, match="shape"):
        robot.fk_array(pose, out=np.empty((3, 4, 4)))
    # The pose layout is documented by pose_names; the DeepMimic root sits about a metre up.
    assert robot.pose_names[:7] == ["root_x", "root_y", "root_z", "root_qw", "root_qx", "root_qy", "root_qz"]
    assert 0.5 < frames["root"][1, 3] < 1.2


def test_load_deepmimic_frames_and_rate(root):
    path = root / "fixtures/motions/humanoid3d_walk.txt"
    raw = json.loads(path.read_text().rstrip("\0"))
    clip = mneme.load_deepmimic(path)
    assert len(clip) == len(raw["Frames"]) and clip.poses.shape == (len(raw["Frames"]), 43)
    assert np.allclose(np.diff(clip.times), [f[0] for f in raw["Frames"][:-1]])
    assert np.allclose(clip.poses[:, :3], [f[1:4] for f in raw["Frames"]])
    assert clip.looped
    at60 = mneme.load_deepmimic(path, rate=60)
    assert np.allclose(np.diff(at60.times), 1 / 60)
    assert len(at60) == int(clip.duration * 60 + 1e-9) + 1
    with pytest.raises(OSError):
        mneme.load_deepmimic(root / "fixtures/motions/nope.txt")
    with pytest.raises(ValueError, match="rate"):
        mneme.load_deepmimic(path, rate=-1)


def test_ik_recovers_markers(root):
    robot = mneme.Robot.humanoid()
    clip = mneme.load_deepmimic(root / "fixtures/motions/humanoid3d_punch.txt", rate=30)
    targets = robot.markers(clip.poses[20])
    assert targets.shape == (len(robot.marker_names), 3)
    pose, rms = robot.ik(targets, pose0=clip.poses[19])
    assert rms < 1e-3
    assert np.abs(robot.markers(pose) - targets).max() < 5e-3
    valid = [True] * len(targets)
    valid[0] = False
    bad = targets.copy()
    bad[0] = np.nan  # occluded marker: ignored
    assert robot.ik(bad, pose0=clip.poses[19], valid=valid)[1] < 1e-3
    with pytest.raises(ValueError, match="columns"):
        robot.ik(targets[:, :2])


def test_features_equal_the_cli_stream(root, mneme_bin, tmp_path):
    path = root / "fixtures/motions/humanoid3d_jump.txt"
    run(mneme_bin, "stream", "--clips", path, "--out", tmp_path / "j.csv", "--rate", "30", "--blend", "0")
    cli = load_csv(tmp_path / "j.csv")
    robot = mneme.Robot.humanoid()
    clip = mneme.load_deepmimic(path, rate=30)
    ours = robot.features(clip.poses, times=clip.times)
    header = (tmp_path / "j.csv").read_text().splitlines()[0].split(",")[1:]
    assert header == robot.feature_names
    n = min(len(cli), len(ours))
    assert n >= len(ours) - 1
    assert np.abs(ours[:n] - cli[:n]).max() < 1e-5


# ---------------------------------------------------------------------------------------------
# Segmenter and learner


def test_segmenter_equals_cli(stream, mneme_bin):
    d, X = stream
    run(mneme_bin, "segment", "--input", d / "s.csv", "--json", d / "seg.json")
    cli = json.loads((d / "seg.json").read_text())["boundaries"]
    seg = mneme.Segmenter(rate=30.0)
    ours = seg.push_many(X) + seg.flush()
    assert len(ours) >= 5
    assert [b["frame"] for b in ours] == [b["frame"] for b in cli]
    for a, b in zip(ours, cli):
        assert a["decided_at"] == b["decided_at"] and a["previous"] == b["previous"] and a["next"] == b["next"]
        assert a["strength"] == pytest.approx(b["strength"], rel=1e-12)
    # Frame by frame gives the same, and a bad frame is rejected without changing the state.
    one = mneme.Segmenter(rate=30.0)
    got = []
    for i, row in enumerate(X):
        if i == 100:
            with pytest.raises(ValueError, match="non-finite|not finite"):
                one.push(np.full_like(row, np.nan))
            with pytest.raises(ValueError):
                one.push(row[:-1])
        got += one.push(row)
    got += one.flush()
    assert [b["frame"] for b in got] == [b["frame"] for b in ours]
    assert one.calibration is not None and one.calibration["sigma"] > 0
    with pytest.raises(ValueError, match="unknown field"):
        mneme.Segmenter(rate=30.0, windw=1.0)


def test_segmenter_known_states_and_baseline(stream):
    d, X = stream
    known = {7: X[:40], 9: X[200:240]}
    seg = mneme.Segmenter(rate=30.0)
    seg.set_known(known)
    out = seg.push_many(X) + seg.flush()
    assert any(b["next"] == {"known": 7} or b["previous"] == {"known": 7} or b["next"] == {"known": 9}
               for b in out), out
    base = mneme.Segmenter("window", rate=30.0)
    assert len(base.push_many(X) + base.flush()) > 0


def test_segmenter_seen_states(stream):
    # The stream played twice: the second time, motions closed the first time are entered as seen states.
    d, X = stream
    XX = np.vstack([X, X])
    seg = mneme.Segmenter(rate=30.0)
    out = seg.push_many(XX) + seg.flush()
    assert seg.params["seen_states"] == 16
    assert any(isinstance(b["next"], dict) and "seen" in b["next"] for b in out), out
    plain = mneme.Segmenter(rate=30.0, seen_states=0)
    out = plain.push_many(XX) + plain.flush()
    assert not any(isinstance(b["next"], dict) and "seen" in b["next"] for b in out)


def channels(d):
    return (d / "s.csv").read_text().splitlines()[0].split(",")[1:]


def test_learner_equals_cli(stream, learned):
    d, X = stream
    report, memory_path = learned
    learner = mneme.Learner(rate=30.0, channels=channels(d))
    events = []
    for _ in range(2):
        events += learner.push_many(X)
        events += learner.flush()
    kinds = {e["event"] for e in events}
    assert {"SegmentClosed", "PrimitiveCreated"} <= kinds
    memory = learner.memory
    cli_memory = mneme.Memory.load(memory_path)
    assert memory == cli_memory, "the Python learner learned something else than mneme learn"
    assert memory.tree() == report["tree"]["nodes"]
    assert memory.primitives == report["tree"]["primitives"]
    assert [(e["from"], e["to"], e["count"]) for e in memory.graph()["edges"]] == \
        [(e["from"], e["to"], e["count"]) for e in report["graph"]["edges"]]
    assert memory.frame_labels(len(X)).tolist() == report["frame_labels"]
    last = [s for s in memory.segments if s["epoch"] == memory.epochs - 1]
    assert [(s["start"], s["end"], s["primitive"]) for s in last] == \
        [(s["start"], s["end"], s["primitive"]) for s in report["segments"]]
    assert memory.counters == report["counters"]


def test_learner_events_carry_predictions(stream):
    """`early_every`: while a segment is open the learner reports the ranking and the predicted
    continuation (rows of the learner's channels, starting at the last observed frame)."""
    d, X = stream
    learner = mneme.Learner({"early_every": 10}, rate=30.0)
    events = []
    for _ in range(2):
        events += learner.push_many(X)
        events += learner.flush()
    early = [e for e in events if e["event"] == "EarlyRecognition"]
    assert len(early) > 10
    for e in early:
        assert e["frames"] % 10 == 0 and 1 <= len(e["ranking"]) <= 3
        predicted = np.asarray(e["predicted"])
        assert predicted.ndim == 2 and predicted.shape[1] == X.shape[1] and np.isfinite(predicted).all()
        assert np.isfinite(e["novelty"])
    # The first predicted row is the frame the report was made at.
    assert all(np.abs(np.asarray(e["predicted"])[0] - X).max(axis=1).min() < 1e-9 for e in early)


def test_learner_bad_rows_are_skipped_and_counted(stream):
    d, X = stream
    Y = X[:400].copy()
    Y[50, 3] = np.nan
    learner = mneme.Learner(rate=30.0)
    learner.push_many(Y)
    assert learner.counters["rejected_frames"] == 1 and learner.counters["frames"] == 399
    strict = mneme.Learner(rate=30.0)
    with pytest.raises(ValueError, match="row 50"):
        strict.push_many(Y, strict=True)
    with pytest.raises(ValueError, match="columns"):
        learner.push_many(X[:10, :-1])
    with pytest.raises(TypeError, match="numeric"):
        learner.push_many(np.array([["x"] * X.shape[1]]))
    with pytest.raises(ValueError, match="unknown field"):
        mneme.Learner({"segmenter": {"windw": 1.0}})


def test_memory_queries_recognition_generation(stream, learned):
    d, X = stream
    report, memory_path = learned
    memory = mneme.Memory.load(memory_path)
    prims = memory.primitives
    assert prims
    hits = 0
    inserted = [s for s in report["segments"] if s["primitive"] is not None]
    for s in inserted:
        placement = memory.recognize(X[s["start"]:s["end"]])
        assert set(placement) == {"path", "distances", "node", "primitive"}
        hits += placement["primitive"] == s["primitive"]
    assert hits >= 0.7 * len(inserted), (hits, len(inserted))
    s = inserted[0]
    ranking = memory.early_recognize(X[s["start"]:s["start"] + (s["end"] - s["start"]) // 2])
    assert [r["primitive"] for r in ranking] and sorted(r["primitive"] for r in ranking) == sorted(prims)
    assert sum(r["probability"] for r in ranking) == pytest.approx(1.0)
    scores = [r["score"] for r in ranking]
    assert scores == sorted(scores, reverse=True)
    frames, labels = memory.generate(prims[0], 4)
    assert frames.shape[1] == X.shape[1] and frames.shape[0] == labels.shape[0] > 10
    assert labels[0] == prims[0]
    p = memory.primitive(prims[0])
    assert p["node"]["id"] == prims[0] and memory.primitive(10**9) is None
    g = memory.to_networkx()
    assert set(g.nodes) == set(memory.graph()["primitives"])
    assert all(0 <= g.edges[e]["probability"] <= 1 for e in g.edges)
    t = memory.to_networkx("tree")
    assert len(t.nodes) == len(memory.tree()) and len(t.edges) == len(t.nodes) - 1
    with pytest.raises(ValueError, match="columns"):
        memory.recognize(X[:50, :3])
    # A learner resumed from the memory continues.
    more = mneme.Learner.from_memory(memory)
    more.push_many(X[:300])
    assert more.memory.counters["frames"] == memory.counters["frames"] + 300


def test_memory_round_trips_through_mcap(tmp_path, learned, mneme_bin):
    _, memory_path = learned
    memory = mneme.Memory.load(memory_path)
    size = memory.save(tmp_path / "m.mcap")
    assert size == (tmp_path / "m.mcap").stat().st_size
    again = mneme.Memory.load(tmp_path / "m.mcap")
    assert again == memory and again.to_json() == memory.to_json()
    # The CLI reads what Python wrote.
    out = run(mneme_bin, "inspect", tmp_path / "m.mcap").stdout
    assert "/mneme/memory" in out and "mneme.Memory" in out
    # A snapshot directory: the newest valid file wins; a cut newest one is skipped with a warning.
    store = tmp_path / "store"
    store.mkdir()
    memory.save(store / "snapshot-000001.mcap")
    bytes_ = (tmp_path / "m.mcap").read_bytes()
    (store / "snapshot-000002.mcap").write_bytes(bytes_[: len(bytes_) // 2])
    with pytest.warns(UserWarning, match="snapshot-000002"):
        loaded = mneme.Memory.load(store)
    assert loaded == memory
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="junk.mcap"):
        mneme.Memory.load(tmp_path / "junk.mcap")
    with pytest.raises(OSError):
        mneme.Memory.load(tmp_path / "missing.mcap")


def test_recordings_read_and_write(tmp_path, mneme_bin, root):
    clip_path = root / "fixtures/motions/humanoid3d_spin.txt"
    run(mneme_bin, "record", "--from", clip_path, "--rate", "30", "--out", tmp_path / "rec.mcap")
    rec = mneme.read_recording(tmp_path / "rec.mcap")
    clip = mneme.load_deepmimic(clip_path, rate=30)
    assert rec.rate == 30 and rec.skipped == 0 and rec.damage == []
    assert rec.poses.shape == clip.poses.shape
    assert np.abs(rec.poses - clip.poses).max() < 1e-9
    assert np.abs(rec.times - clip.times).max() < 1e-9
    truth = {"names": ["first", "second"], "segments": np.array([[0, 10, 0], [10, len(clip), 1]])}
    mneme.write_recording(tmp_path / "py.mcap", clip.poses, times=clip.times, truth=truth, markers=True)
    back = mneme.read_recording(tmp_path / "py.mcap")
    assert np.abs(back.poses - clip.poses).max() < 1e-12
    assert back.truth["names"] == ["first", "second"] and back.truth["segments"].tolist() == truth["segments"].tolist()
    info = mneme.inspect(tmp_path / "py.mcap")
    topics = {c["topic"]: c for c in info["channels"]}
    assert topics["/mneme/pose"]["count"] == len(clip) and "/tf" in topics and "/mneme/markers" in topics
    assert info["indexed"] and info["complete"] and not info["damage"]
    # The CLI replays what Python wrote.
    run(mneme_bin, "replay", tmp_path / "py.mcap", "--out", tmp_path / "res.mcap")
    cut = (tmp_path / "py.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(cut[: len(cut) * 2 // 3])
    partial = mneme.read_recording(tmp_path / "cut.mcap")
    assert 0 < len(partial.poses) < len(clip) and partial.damage
    with pytest.raises(ValueError, match="poses"):
        mneme.write_recording(tmp_path / "x.mcap", clip.poses[:, :10], rate=30)


def test_long_calls_release_the_gil(stream):
    d, X = stream
    ticks = []
    stop = threading.Event()

    def count():
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    t = threading.Thread(target=count)
    learner = mneme.Learner(rate=30.0)
    t.start()
    started = time.perf_counter()
    learner.push_many(np.concatenate([X] * 3))
    elapsed = time.perf_counter() - started
    stop.set()
    t.join()
    during = [x for x in ticks if started <= x <= started + elapsed]
    assert elapsed > 0.05
    # With the GIL held the thread could not tick at all during the call.
    assert len(during) > 0.2 * elapsed / 0.0015, (len(during), elapsed)
