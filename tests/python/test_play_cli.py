"""`mneme play` as users meet it: a clip and a generated sequence performed by the physics humanoid,
the JSON summary, and the playback MCAP read back by the reference reader (every message valid
against its registered schema, the simulated humanoid on the same channels as a recording)."""
from __future__ import annotations

import json
import math
import subprocess

import jsonschema
import pytest
from mcap.reader import make_reader


def run(*args, check=True):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check)


def messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        out: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages():
            out.setdefault(channel.topic, []).append((schema, channel, json.loads(message.data)))
    return out


def clip(clips, name):
    return next(c for c in clips if c.stem == f"humanoid3d_{name}")


@pytest.fixture(scope="module")
def memory(tmp_path_factory, mneme_bin, clips):
    d = tmp_path_factory.mktemp("play")
    picked = [clip(clips, n) for n in ("walk", "punch", "jump", "kick", "run")]
    run(mneme_bin, "record", "--from", *picked, "--passes", "10", "--shuffle", "--seed", "8", "--rate", "30",
        "--out", d / "rec.mcap")
    run(mneme_bin, "replay", d / "rec.mcap", "--epochs", "2", "--out", d / "result.mcap")
    return d


@pytest.mark.parametrize("mode", ["fixed", "kinematic", "free"])
def test_a_clip_plays_in_every_root_mode(tmp_path, mneme_bin, clips, mode):
    out = run(mneme_bin, "play", "--clip", clip(clips, "jump"), "--root", mode, "--out", tmp_path / "p.mcap",
              "--json", tmp_path / "p.json").stdout
    summary = json.loads((tmp_path / "p.json").read_text())
    assert summary["root"] == mode
    assert summary["steps"] == round(summary["duration"] * 240)
    assert len(summary["joints"]) == 12 and all(math.isfinite(j["rms"]) for j in summary["joints"])
    assert "real time" in out and "tracking: mean joint rms" in out
    if mode != "free":
        assert summary["mean_rms"] < 0.1
        assert summary["fell_at"] is None
    else:
        # Free root: the feet meet the ground; a fall, if any, is an event with its time.
        kinds = [e["kind"] for e in summary["events"]]
        assert "contact_begin" in kinds
        assert (summary["fell_at"] is None) == ("fall" not in kinds)


def test_playback_mcap_has_the_recording_channels_and_valid_messages(tmp_path, mneme_bin, clips):
    run(mneme_bin, "play", "--clip", clip(clips, "walk"), "--root", "free", "--out", tmp_path / "p.mcap")
    msgs = messages(tmp_path / "p.mcap")
    for topic in ("/robot_description", "/mneme/pose", "/tf", "/mneme/reference/pose", "/mneme/playback",
                  "/mneme/playback/events"):
        assert topic in msgs, topic
    schemas = {}
    for topic, items in msgs.items():
        schema, channel, _ = items[0]
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
        schemas[topic] = json.loads(schema.data)
        for _, _, payload in items[:50]:
            jsonschema.validate(payload, schemas[topic])
    assert schemas["/tf"]["title"] == "foxglove.FrameTransforms"
    assert schemas["/mneme/pose"] == schemas["/mneme/reference/pose"]
    # 60 Hz frames: simulated pose, reference and tracking share their times.
    times = [p["timestamp"] for _, _, p in msgs["/mneme/pose"]]
    assert times == [p["timestamp"] for _, _, p in msgs["/mneme/reference/pose"]]
    assert abs(len(times) - 60 * 1.27) <= 2
    joints = json.loads(msgs["/mneme/playback"][0][1].metadata["joints"])
    assert len(joints) == 12 and all(len(p["joint_errors"]) == 12 for _, _, p in msgs["/mneme/playback"])
    transforms = msgs["/tf"][0][2]["transforms"]
    assert len(transforms) == 16 and transforms[0]["parent_frame_id"] == "world"


def test_generated_sequence_plays_and_is_deterministic(memory, mneme_bin, tmp_path):
    args = ["play", "--memory", memory / "result.mcap", "--generate", "10", "--seed", "2"]
    first = run(mneme_bin, *args, "--out", tmp_path / "a.mcap", "--json", tmp_path / "a.json").stdout
    run(mneme_bin, *args, "--out", tmp_path / "b.mcap", "--json", tmp_path / "b.json")
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    assert "walk:" in first
    assert len(a["walk"]) >= 2 and a["walk"] == b["walk"]
    assert a["mean_rms"] == b["mean_rms"] and a["joints"] == b["joints"], "same input, same output"
    assert a["mean_rms"] < 0.15 and a["max_linear_speed"] < 60
    labels = messages(tmp_path / "a.mcap")["/labels"]
    shown = {p["entities"][0]["texts"][0]["text"] for _, _, p in labels}
    assert shown <= {f"primitive {w}" for w in a["walk"]}


def test_bad_requests_fail_with_a_message(tmp_path, mneme_bin, clips, memory):
    r = run(mneme_bin, "play", "--clip", tmp_path / "missing.txt", "--out", tmp_path / "x.mcap", check=False)
    assert r.returncode != 0 and "missing.txt" in r.stderr
    r = run(mneme_bin, "play", "--clip", clip(clips, "walk"), "--root", "sideways", "--out", tmp_path / "x.mcap",
            check=False)
    assert r.returncode != 0 and "sideways" in r.stderr
    r = run(mneme_bin, "play", "--memory", memory / "result.mcap", "--generate", "3", "--start", "99999",
            "--out", tmp_path / "x.mcap", check=False)
    assert r.returncode != 0 and "99999" in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("stiffnes = 3\n")
    r = run(mneme_bin, "play", "--clip", clip(clips, "walk"), "--config", bad, "--out", tmp_path / "x.mcap",
            check=False)
    assert r.returncode != 0 and "stiffnes" in r.stderr
