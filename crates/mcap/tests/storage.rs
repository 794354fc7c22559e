//! Storage on real data: pose recordings round-trip exactly; snapshots round-trip exactly and
//! survive truncation, flipped bytes, empty files and unknown versions without losing the previous
//! good one; unindexed and truncated files are read as far as they are whole.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::sync::OnceLock;

use mneme_eval::{LabeledClip, StreamConfig, build_stream, shuffled_order};
use mneme_kinematics::{Clip, FeatureSpec, MarkerSet, Model, bundled_humanoid};
use mneme_learner::{Learner, LearnerConfig, Memory, PosePipeline};
use mneme_mcap::{
    GroundTruth, McapWriter, PoseRecording, SnapshotStore, StorageError, WriterOptions, decode_snapshot,
    encode_snapshot, read_mcap, read_recording, topics, write_recording,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn recording(model: &Model) -> PoseRecording {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/motions");
    let clips: Vec<LabeledClip> = ["walk", "punch", "jump"]
        .iter()
        .map(|n| LabeledClip {
            label: n.to_string(),
            clip: Clip::load_deepmimic(model, dir.join(format!("humanoid3d_{n}.txt"))).unwrap(),
        })
        .collect();
    let config = StreamConfig { rate: 30.0, seed: 5, ..Default::default() };
    let s =
        build_stream(model, &clips, &shuffled_order(3, 3, 5), &FeatureSpec::heading_invariant(model), &config).unwrap();
    PoseRecording {
        rate: 30.0,
        times: s.times,
        poses: s.poses,
        truth: Some(GroundTruth {
            names: s.label_names,
            segments: s.segments.iter().map(|g| (g.start, g.end, g.label)).collect(),
        }),
        source: "test".into(),
        skipped: 0,
    }
}

fn write(model: &Model, rec: &PoseRecording, options: WriterOptions) -> Vec<u8> {
    let mut w = McapWriter::new(Cursor::new(Vec::new()), options).unwrap();
    let markers = MarkerSet::from_collision_geometry(model).unwrap();
    write_recording(&mut w, model, rec, Some(&markers)).unwrap();
    w.finish().unwrap().into_inner()
}

/// Two memories of one learner: after one epoch and after two.
fn memories() -> &'static (Memory, Memory) {
    static M: OnceLock<(Memory, Memory)> = OnceLock::new();
    M.get_or_init(|| {
        let model = bundled_humanoid().unwrap();
        let rec = recording(&model);
        let spec = PosePipeline::spec(&model);
        let learner = Learner::new(spec.dim(), spec.names.clone(), LearnerConfig::at_rate(30.0)).unwrap();
        let mut p = PosePipeline::new(model, learner).unwrap();
        let mut out = Vec::new();
        let mut epoch = |p: &mut PosePipeline| {
            for (t, pose) in rec.times.iter().zip(&rec.poses) {
                p.push(*t, pose, &mut out).unwrap();
            }
            p.flush(&mut out).unwrap();
            p.learner().memory().clone()
        };
        let a = epoch(&mut p);
        let b = epoch(&mut p);
        assert!(b.tree.has_primitives());
        (a, b)
    })
}

fn json(m: &Memory) -> String {
    serde_json::to_string(m).unwrap()
}

#[test]
fn recording_round_trips_exactly_with_every_channel() {
    let model = bundled_humanoid().unwrap();
    let rec = recording(&model);
    let bytes = write(&model, &rec, WriterOptions::default());
    let contents = read_mcap(&bytes).unwrap();
    assert!(contents.indexed && contents.complete && contents.damage.is_empty(), "{:?}", contents.damage);
    let n = rec.poses.len() as u64;
    let counts = contents.counts();
    for topic in [topics::POSE, topics::TF, topics::MARKERS, topics::MARKER_SCENE] {
        assert_eq!(counts[&contents.channel(topic).unwrap().id], n, "{topic}");
    }
    assert_eq!(contents.summary_counts.as_ref().unwrap(), &counts);
    let back = read_recording(&contents, &model).unwrap();
    assert_eq!(back.skipped, 0);
    assert!(back.poses == rec.poses, "poses are stored exactly");
    assert!(back.times.iter().zip(&rec.times).all(|(a, b)| (a - b).abs() < 1e-9));
    assert_eq!(back.truth, rec.truth);
    assert_eq!(back.rate, 30.0);
    // The first transform places the root where forward kinematics does (Y-up model, Z-up world).
    let tf: serde_json::Value = serde_json::from_slice(&contents.messages_on(topics::TF).next().unwrap().data).unwrap();
    let root = rec.poses[0].root.translation.vector;
    let t = &tf["transforms"][0]["translation"];
    assert!((t["x"].as_f64().unwrap() - root.x).abs() < 1e-12);
    assert!((t["y"].as_f64().unwrap() + root.z).abs() < 1e-12);
    assert!((t["z"].as_f64().unwrap() - root.y).abs() < 1e-12);
    // Bad poses are refused by the writer.
    let mut w = McapWriter::new(Cursor::new(Vec::new()), WriterOptions::default()).unwrap();
    let mut bad = rec.poses[0].clone();
    bad.values[3] = f64::NAN;
    assert!(w.write_pose(&model, 0, 0, &bad).is_err());
    bad.values.pop();
    assert!(w.write_pose(&model, 0, 0, &bad).is_err());
}

#[test]
fn truncated_and_unindexed_files_yield_what_is_whole() {
    let model = bundled_humanoid().unwrap();
    let rec = recording(&model);
    let bytes = write(&model, &rec, WriterOptions { chunk_size: 16 << 10, ..Default::default() });
    let full = read_mcap(&bytes).unwrap().messages.len();
    let mut previous = 0;
    for fraction in [0.1, 0.3, 0.5, 0.7, 0.9, 0.99] {
        let cut = &bytes[..(bytes.len() as f64 * fraction) as usize];
        let c = read_mcap(cut).unwrap();
        assert!(!c.complete && !c.damage.is_empty());
        // A cut in the summary (at the end) loses no message.
        assert!(c.messages.len() >= previous && c.messages.len() <= full, "{fraction}");
        assert!(fraction > 0.9 || c.messages.len() < full, "{fraction}");
        previous = c.messages.len();
        // Whatever is returned decodes, and the poses are a prefix of the recording.
        let back = read_recording(&c, &model);
        if let Ok(back) = back {
            assert!(back.poses[..] == rec.poses[..back.poses.len()], "{fraction}: a prefix");
        }
    }
    // An unindexed, unchunked file (as a writer killed before the summary, or other tools, leave).
    let mut w = mcap::WriteOptions::new()
        .use_chunks(false)
        .emit_summary_records(false)
        .emit_summary_offsets(false)
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let schema = w.add_schema("mneme.FeatureFrame", "jsonschema", b"{}").unwrap();
    let ch = w.add_channel(schema, topics::FEATURES, "json", &BTreeMap::new()).unwrap();
    for i in 0..10u32 {
        let header = mcap::records::MessageHeader { channel_id: ch, sequence: i, log_time: i as u64, publish_time: 0 };
        w.write_to_known_channel(&header, br#"{"timestamp":{"sec":0,"nsec":0},"index":0,"values":[1.0]}"#).unwrap();
    }
    w.finish().unwrap();
    let plain = w.into_inner().into_inner();
    let c = read_mcap(&plain).unwrap();
    assert_eq!(c.messages.len(), 10);
    assert!(c.complete && !c.indexed);
    assert!(matches!(read_mcap(b""), Err(StorageError::Empty)));
    assert!(matches!(read_mcap(b"not an mcap file at all"), Err(StorageError::NotMcap)));
}

#[test]
fn snapshot_round_trip_is_exact() {
    let (_, b) = memories();
    let bytes = encode_snapshot(b).unwrap();
    let back = decode_snapshot(&bytes).unwrap();
    assert_eq!(json(&back), json(b));
    // The restored memory resumes learning.
    assert!(Learner::from_memory(back).is_ok());
}

#[test]
fn damaged_snapshots_fall_back_to_the_previous_good_one() {
    let (a, b) = memories();
    let (ja, jb) = (json(a), json(b));
    let dir = tempfile::tempdir().unwrap();
    let store = SnapshotStore::open(dir.path(), 3).unwrap();
    assert!(store.load_latest().unwrap().is_none());
    store.save(a).unwrap();
    let (_, newest) = store.save(b).unwrap();
    let good = std::fs::read(&newest).unwrap();
    assert_eq!(json(&store.load_latest().unwrap().unwrap().memory), jb);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let check = |label: &str, expect_fallback: bool| {
        let loaded = store.load_latest().unwrap().unwrap();
        let got = json(&loaded.memory);
        if expect_fallback {
            assert_eq!(got, ja, "{label}: falls back to the previous snapshot");
            assert_eq!(loaded.rejected.len(), 1, "{label}: says so");
            assert_eq!(loaded.rejected[0].path, newest);
        } else {
            // Undetectable damage (outside the data) may load the newest, but only exactly.
            assert!(got == ja || got == jb, "{label}: never a corrupted memory");
        }
    };
    for _ in 0..12 {
        let at = rng.random_range(0..good.len());
        std::fs::write(&newest, &good[..at]).unwrap();
        check(&format!("truncated at {at}"), true);
    }
    for _ in 0..24 {
        let mut bad = good.clone();
        let at = rng.random_range(0..bad.len());
        bad[at] ^= 1 << rng.random_range(0..8);
        std::fs::write(&newest, &bad).unwrap();
        check(&format!("bit flip at {at}"), false);
    }
    // A flip inside the memory payload (the bulk of the file) is always caught.
    let mut bad = good.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0x10;
    std::fs::write(&newest, &bad).unwrap();
    check("payload flip", true);
    std::fs::write(&newest, b"").unwrap();
    check("empty file", true);
    assert!(store.load_latest().unwrap().unwrap().rejected[0].reason.contains("empty file"));
    // The previous good snapshot was never touched, and a new save goes to a new file.
    std::fs::write(&newest, &good).unwrap();
    let (seq, path) = store.save(a).unwrap();
    assert_eq!(seq, 3);
    assert_ne!(path, newest);
    assert_eq!(store.list().unwrap().len(), 3);
    store.save(b).unwrap();
    assert_eq!(store.list().unwrap().len(), 3, "pruned to keep");
}

fn snapshot_with(meta: &[(&str, &str)], memory: &Memory) -> Vec<u8> {
    let mut payload = Vec::new();
    ciborium::into_writer(memory, &mut payload).unwrap();
    let version = memory.version.to_string();
    let mut all = vec![("memory_version", version.as_str())];
    all.extend_from_slice(meta);
    snapshot_of(&all, &payload)
}

/// A snapshot file around a CBOR payload, with metadata fields replaced by `meta`.
fn snapshot_of(meta: &[(&str, &str)], payload: &[u8]) -> Vec<u8> {
    let mut w = mcap::WriteOptions::new().create(Cursor::new(Vec::new())).unwrap();
    let schema = w.add_schema("mneme.Memory", "jsonschema", b"{}").unwrap();
    let ch = w.add_channel(schema, topics::MEMORY, "cbor", &BTreeMap::new()).unwrap();
    let mut m: BTreeMap<String, String> = BTreeMap::from([
        ("format".into(), "1".into()),
        ("bytes".into(), payload.len().to_string()),
        ("crc32".into(), crc32fast::hash(payload).to_string()),
        ("sequence".into(), "1".into()),
    ]);
    for (k, v) in meta {
        m.insert(k.to_string(), v.to_string());
    }
    w.write_metadata(&mcap::records::Metadata { name: "mneme.snapshot".into(), metadata: m }).unwrap();
    let header = mcap::records::MessageHeader { channel_id: ch, sequence: 1, log_time: 0, publish_time: 0 };
    w.write_to_known_channel(&header, payload).unwrap();
    w.finish().unwrap();
    w.into_inner().into_inner()
}

#[test]
fn unknown_versions_fail_with_a_clear_error() {
    let (a, _) = memories();
    assert_eq!(json(&decode_snapshot(&snapshot_with(&[], a)).unwrap()), json(a), "hand-written snapshot loads");
    let e = decode_snapshot(&snapshot_with(&[("format", "2")], a)).unwrap_err();
    assert_eq!(e.to_string(), "unsupported snapshot format 2 (this build reads 1)");
    let e = decode_snapshot(&snapshot_with(&[("memory_version", "7")], a)).unwrap_err();
    assert_eq!(e.to_string(), "unsupported memory version 7 (this build reads 1 to 2)");
    let mut old = a.clone();
    old.version = 0;
    let e = decode_snapshot(&snapshot_with(&[], &old)).unwrap_err();
    assert_eq!(e.to_string(), "unsupported memory version 0 (this build reads 1 to 2)");
    // Metadata and payload disagreeing on the version is damage, not a version.
    let e = decode_snapshot(&snapshot_with(&[("memory_version", "1")], a)).unwrap_err();
    assert!(e.to_string().contains("metadata says memory version 1, the payload 2"), "{e}");
    // A version-1 memory (no `segment_rate`; it segmented at the input rate) loads and keeps doing so.
    let mut v1 = ciborium::Value::serialized(a).unwrap();
    let fields = v1.as_map_mut().unwrap();
    for (k, v) in fields.iter_mut() {
        match k.as_text() {
            Some("version") => *v = ciborium::Value::from(1u32),
            Some("config") => v.as_map_mut().unwrap().retain(|(k, _)| k.as_text() != Some("segment_rate")),
            _ => {}
        }
    }
    let mut payload = Vec::new();
    ciborium::into_writer(&v1, &mut payload).unwrap();
    let back = decode_snapshot(&snapshot_of(&[("memory_version", "1")], &payload)).unwrap();
    assert_eq!(back.version, 2);
    assert_eq!((back.config.segment_rate, back.config.segment_decimation()), (back.config.rate, 1));
    let mut same = back.clone();
    same.config.segment_rate = a.config.segment_rate;
    assert_eq!(json(&same), json(a), "the 30 Hz memory is the same memory in either version");
    // A store whose only snapshot has an unknown version says which file and why.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("snapshot-0000000001.mcap"), snapshot_with(&[("format", "2")], a)).unwrap();
    let e = SnapshotStore::open(dir.path(), 2).unwrap().load_latest().unwrap_err();
    assert!(e.to_string().contains("snapshot-0000000001.mcap: unsupported snapshot format 2"), "{e}");
}
