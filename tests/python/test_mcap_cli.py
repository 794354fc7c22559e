"""MCAP files as users meet them: `mneme record`, `replay`, `inspect` and `report`, read back by the
reference Python `mcap` reader; Foxglove schemas checked field by field against Foxglove's own
definitions; replay determinism; damaged files; the HTML report rendered by headless Chromium."""
from __future__ import annotations

import base64
import html.parser
import io
import json
import shutil
import subprocess
import xml.etree.ElementTree as ET

import cbor2
import jsonschema
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor import FieldDescriptor
from mcap.reader import make_reader
from PIL import Image

LINKS = 16  # links of the bundled humanoid


def run(*args, check=True):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check)


def read_all(path):
    """(channels by topic, {topic: [(log_time, payload)]}, metadata {name: dict}, attachments)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages():
            msgs.setdefault(channel.topic, []).append((schema, channel, message))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = list(reader.iter_attachments())
    channels = {c.topic: c for c in summary.channels.values()}
    schemas = summary.schemas
    return channels, schemas, msgs, meta, attachments, summary


@pytest.fixture(scope="module")
def files(tmp_path_factory, mneme_bin, clips):
    d = tmp_path_factory.mktemp("mcap")
    picked = [c for c in clips if c.stem.removeprefix("humanoid3d_") in ("walk", "punch", "jump", "kick")]
    run(mneme_bin, "record", "--from", *picked, "--passes", "3", "--shuffle", "--seed", "4", "--rate", "30",
        "--markers", "--out", d / "rec.mcap")
    for name in ("a", "b"):
        run(mneme_bin, "replay", d / "rec.mcap", "--epochs", "2", "--out", d / f"{name}.mcap",
            "--json", d / f"{name}.json")
    return d


def test_recording_reads_back_with_the_reference_reader(files):
    channels, schemas, msgs, meta, attachments, summary = read_all(files / "rec.mcap")
    expected = {
        "/mneme/pose": ("mneme.PoseFrame", "json"), "/tf": ("foxglove.FrameTransforms", "json"),
        "/robot_description": ("foxglove.RobotDescription", "json"), "/markers": ("foxglove.SceneUpdate", "json"),
        "/mneme/markers": ("mneme.MarkerFrame", "json"),
        "/mneme/ground_truth": ("mneme.GroundTruthSegment", "json"),
    }
    assert set(channels) == set(expected)
    for topic, (schema_name, encoding) in expected.items():
        c = channels[topic]
        assert schemas[c.schema_id].name == schema_name and schemas[c.schema_id].encoding == "jsonschema"
        assert c.message_encoding == encoding
    frames = int(meta["mneme.recording"]["frames"])
    assert frames > 300 and float(meta["mneme.recording"]["rate"]) == 30.0
    for topic in ("/mneme/pose", "/tf", "/markers", "/mneme/markers"):
        assert len(msgs[topic]) == frames, topic
    assert summary.statistics.channel_message_counts[channels["/tf"].id] == frames
    # Every message validates against the schema registered with its channel.
    for topic, items in msgs.items():
        schema = json.loads(items[0][0].data)
        for s, _, m in items[:: max(1, len(items) // 20)]:
            jsonschema.validate(json.loads(m.data), schema)
    # Transforms: world -> root -> every other link, at the pose's time; the root above the floor.
    link_names = set()
    for _, _, m in msgs["/tf"][:50]:
        doc = json.loads(m.data)
        assert len(doc["transforms"]) == LINKS
        assert doc["transforms"][0]["parent_frame_id"] == "world"
        link_names |= {t["child_frame_id"] for t in doc["transforms"]}
        stamp = doc["transforms"][0]["timestamp"]
        assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == m.log_time
        assert 0.3 < doc["transforms"][0]["translation"]["z"] < 1.5  # pelvis height, metres, Z up
        q = doc["transforms"][5]["rotation"]
        assert abs(sum(q[k] ** 2 for k in "xyzw") - 1) < 1e-9
    urdf = base64.b64decode(json.loads(msgs["/robot_description"][0][2].data)["data"]).decode()
    root = ET.fromstring(urdf)
    assert {l.get("name") for l in root.iter("link")} == link_names
    assert all(j.get("type") in {"fixed", "revolute", "floating"} for j in root.iter("joint"))
    assert [a.name for a in attachments] == ["robot_description.urdf"] and attachments[0].data.decode() == urdf
    # Ground truth tiles the recording with the clip names.
    gt = [json.loads(m.data) for _, _, m in msgs["/mneme/ground_truth"]]
    assert gt[0]["start"] == 0 and gt[-1]["end"] == frames and len(gt) == 12
    assert all(a["end"] == b["start"] for a, b in zip(gt, gt[1:]))
    assert {g["name"] for g in gt} == {"walk", "punch", "jump", "kick"}
    pose = json.loads(msgs["/mneme/pose"][0][2].data)
    assert len(pose["root_orientation"]) == 4 and len(pose["values"]) > 20


def _compare(schema, descriptor, path):
    """Our JSON schema against Foxglove's protobuf message: same title, fields, kinds."""
    assert schema.get("title") == "foxglove." + descriptor.name, path
    props = schema["properties"]
    assert set(props) == {f.name for f in descriptor.fields}, path
    assert set(schema["required"]) == set(props), path
    for f in descriptor.fields:
        p = props[f.name]
        where = f"{path}.{f.name}"
        if f.is_repeated:
            assert p["type"] == "array", where
            p = p["items"]
        if f.type == FieldDescriptor.TYPE_MESSAGE:
            if f.message_type.full_name in ("google.protobuf.Timestamp", "google.protobuf.Duration"):
                assert set(p["properties"]) == {"sec", "nsec"}, where
            else:
                _compare(p, f.message_type, where)
        elif f.type == FieldDescriptor.TYPE_ENUM:
            assert sorted(o["const"] for o in p["oneOf"]) == sorted(v.number for v in f.enum_type.values), where
        elif f.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
            assert p["type"] == "number", where
        elif f.type == FieldDescriptor.TYPE_BOOL:
            assert p["type"] == "boolean", where
        elif f.type == FieldDescriptor.TYPE_STRING:
            assert p["type"] == "string", where
        elif f.type == FieldDescriptor.TYPE_BYTES:
            assert p["type"] == "string" and p["contentEncoding"] == "base64", where
        else:
            assert p["type"] == "integer", where


def test_foxglove_schemas_match_foxglove_definitions(files):
    channels, schemas, _, _, _, _ = read_all(files / "rec.mcap")
    ours = {schemas[c.schema_id].name: json.loads(schemas[c.schema_id].data) for c in channels.values()}
    _compare(ours["foxglove.FrameTransforms"], FrameTransforms.DESCRIPTOR, "FrameTransforms")
    _compare(ours["foxglove.SceneUpdate"], SceneUpdate.DESCRIPTOR, "SceneUpdate")
    # foxglove.RobotDescription is newer than the pinned protobuf package: fields per Foxglove's docs.
    rd = ours["foxglove.RobotDescription"]
    assert set(rd["properties"]) == set(rd["required"]) == {"url", "format", "data"}


def test_replay_result_holds_segments_events_visuals_and_memory(files):
    channels, schemas, msgs, meta, _, _ = read_all(files / "a.mcap")
    for topic in ("/mneme/segments", "/mneme/events", "/labels", "/tf", "/mneme/pose", "/mneme/features",
                  "/mneme/memory", "/robot_description", "/mneme/ground_truth"):
        assert topic in channels, topic
    assert channels["/mneme/memory"].message_encoding == "cbor"
    report = json.loads((files / "a.json").read_text())
    frames = report["frames"]
    assert len(msgs["/tf"]) == len(msgs["/mneme/features"]) == frames
    segs = [json.loads(m.data) for _, _, m in msgs["/mneme/segments"]]
    events = [json.loads(m.data) for _, _, m in msgs["/mneme/events"]]
    closed = [e for e in events if "SegmentClosed" in e["event"]]
    assert len(closed) == len(segs) and {s["epoch"] for s in segs} == {0, 1}
    last = [s for s in segs if s["epoch"] == 1]
    assert last[0]["start"] == 0 and last[-1]["end"] == frames
    assert all(a["end"] == b["start"] for a, b in zip(last, last[1:]))
    assert len(last) == len(report["segments"])
    # The memory decodes (CBOR) to the tree and graph the JSON report describes.
    (_, _, m), = msgs["/mneme/memory"]
    memory = cbor2.loads(m.data)
    info = meta["mneme.snapshot"]
    assert int(info["bytes"]) == len(m.data) and int(info["memory_version"]) == memory["version"] == 2
    assert memory["epochs"] == 2 and memory["dim"] == len(json.loads(msgs["/mneme/features"][0][2].data)["values"])
    assert len(memory["tree"]["nodes"]) == len(report["tree"]["nodes"])
    prims = report["tree"]["primitives"]
    labels = [json.loads(m.data)["entities"][0]["texts"][0]["text"] for _, _, m in msgs["/labels"]]
    assert {f"primitive {p}" for p in set(report["frame_labels"]) if p >= 0} == {l for l in labels if l.startswith("primitive")}
    assert prims


def test_replay_is_deterministic(files):
    assert (files / "a.mcap").read_bytes() == (files / "b.mcap").read_bytes()


def test_replay_resumes_from_the_result_memory(files, mneme_bin):
    res = run(mneme_bin, "replay", files / "rec.mcap", "--memory", files / "a.mcap", "--out", files / "c.mcap",
              "--json", files / "c.json")
    doc = json.loads((files / "c.json").read_text())
    assert doc["first_epoch_index"] == 2, res.stdout
    _, _, msgs, _, _, _ = read_all(files / "c.mcap")
    assert cbor2.loads(msgs["/mneme/memory"][0][2].data)["epochs"] == 3


def test_inspect_summarises_files_and_reports_damage(files, mneme_bin):
    out = run(mneme_bin, "inspect", files / "a.mcap").stdout
    assert "indexed, complete" in out and "/mneme/memory" in out and "primitive" in out and "graph:" in out
    frames = json.loads((files / "a.json").read_text())["frames"]
    assert f"{frames} messages" in out
    data = (files / "rec.mcap").read_bytes()
    cut = files / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    out = run(mneme_bin, "inspect", cut).stdout
    assert "INCOMPLETE" in out and "damage" in out
    poses = int(out.split("/mneme/pose")[1].split("messages")[0].split()[-1])
    assert 0 < poses < frames
    # A cut recording still replays on what is whole.
    res = run(mneme_bin, "replay", cut, "--out", files / "cut-result.mcap")
    assert f"replayed {poses} poses" in res.stdout
    empty = files / "empty.mcap"
    empty.write_bytes(b"")
    res = run(mneme_bin, "inspect", empty, check=False)
    assert res.returncode == 1 and "empty file" in res.stderr


class _Svg(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.figures: dict[str, int] = {}
        self.current = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "svg":
            self.current = a.get("id") or f"svg{len(self.figures)}"
            self.figures[self.current] = 0
        elif self.current and tag in ("rect", "circle", "path", "polyline", "polygon", "line"):
            self.figures[self.current] += 1

    def handle_endtag(self, tag):
        if tag == "svg":
            self.current = None


def test_report_renders_in_headless_chromium(files, mneme_bin, tmp_path):
    page = tmp_path / "report.html"
    run(mneme_bin, "report", files / "a.mcap", "--out", page)
    text = page.read_text()
    assert "http://" not in text.replace("http://www.w3.org", "") and "<script" not in text  # self-contained
    # Every figure is well-formed SVG.
    for chunk in text.split("<svg")[1:]:
        ET.fromstring("<svg" + chunk.split("</svg>")[0] + "</svg>")
    chromium = shutil.which("chromium")
    assert chromium, "Debian chromium is needed (make test installs it)"
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr", "--v=0"]
    dom = subprocess.run([chromium, *flags, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert "Uncaught" not in dom.stderr and "CONSOLE" not in dom.stderr
    parser = _Svg()
    parser.feed(dom.stdout)
    report = json.loads((files / "a.json").read_text())
    prims = len(report["tree"]["primitives"])
    assert parser.figures["timeline"] >= len(report["segments"]) + 12  # learned + ground-truth rows
    assert parser.figures["tree"] >= 2 * len(report["tree"]["nodes"]) - 1  # nodes and edges
    assert parser.figures["graph"] >= prims + len(report["graph"]["edges"])
    trajectories = [k for k in parser.figures if k.startswith("svg")]
    assert len(trajectories) == prims and all(parser.figures[k] >= 4 for k in trajectories)
    shot = tmp_path / "shot.png"
    subprocess.run([chromium, *flags, f"--screenshot={shot}", "--window-size=1200,1800", page.as_uri()],
                   capture_output=True, timeout=120, check=True)
    img = Image.open(io.BytesIO(shot.read_bytes())).convert("RGB")
    colours = img.getcolors(maxcolors=1 << 20)
    assert colours is not None and len(colours) > 50  # figures drawn in colour, not a blank page


def test_record_from_a_feature_table_decodes_the_same_poses(tmp_path, mneme_bin, clips):
    picked = [c for c in clips if c.stem.removeprefix("humanoid3d_") in ("walk", "jump")]
    run(mneme_bin, "stream", "--clips", *picked, "--features", "full", "--rate", "30", "--out", tmp_path / "s.csv")
    run(mneme_bin, "record", "--from", tmp_path / "s.csv", "--out", tmp_path / "csv.mcap")
    run(mneme_bin, "record", "--from", *picked, "--rate", "30", "--out", tmp_path / "clips.mcap")
    _, _, a, meta, _, _ = read_all(tmp_path / "csv.mcap")
    _, _, b, _, _, _ = read_all(tmp_path / "clips.mcap")
    assert len(a["/mneme/pose"]) == len(b["/mneme/pose"]) == int(meta["mneme.recording"]["frames"])
    # Ground truth comes from the labels file beside the table.
    names = [c.stem.removeprefix("humanoid3d_") for c in picked]
    assert [json.loads(m.data)["name"] for _, _, m in a["/mneme/ground_truth"]] == names
    worst = 0.0
    for (_, _, ma), (_, _, mb) in zip(a["/tf"], b["/tf"]):
        ta, tb = json.loads(ma.data)["transforms"], json.loads(mb.data)["transforms"]
        for x, y in zip(ta, tb):
            assert x["child_frame_id"] == y["child_frame_id"]
            worst = max(worst, *(abs(x["translation"][k] - y["translation"][k]) for k in "xyz"))
    assert worst < 1e-6, worst  # full features (CSV, 17 significant digits) decode to the same poses
    res = run(mneme_bin, "record", "--from", tmp_path / "s.labels.json", "--format", "csv",
              "--out", tmp_path / "bad.mcap", check=False)
    assert res.returncode == 1 and "error" in res.stderr


def test_replay_from_a_snapshot_directory_falls_back_past_a_corrupt_newest(files, mneme_bin, tmp_path):
    store = tmp_path / "memory"
    store.mkdir()
    # A replay result holds a complete memory snapshot: a good older file, and a newer one cut in half.
    data = (files / "a.mcap").read_bytes()
    (store / "snapshot-0000000001.mcap").write_bytes(data)
    (store / "snapshot-0000000002.mcap").write_bytes(data[: len(data) // 2])
    res = run(mneme_bin, "replay", files / "rec.mcap", "--memory", store, "--out", tmp_path / "r3.mcap",
              "--json", tmp_path / "r3.json")
    assert "skipped snapshot" in res.stderr and "snapshot-0000000002.mcap" in res.stderr
    assert json.loads((tmp_path / "r3.json").read_text())["first_epoch_index"] == 2
    (store / "snapshot-0000000001.mcap").write_bytes(b"")
    res = run(mneme_bin, "replay", files / "rec.mcap", "--memory", store, "--out", tmp_path / "r4.mcap", check=False)
    assert res.returncode == 1 and "no valid snapshot" in res.stderr
