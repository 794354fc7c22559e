//! Storage benchmarks: encoding, decoding and atomically writing a snapshot of a memory with 200
//! primitives, and decoding a pose recording.
//!
//! The memory is learned from the fixture clips (two epochs over a 5-clip stream at 30 Hz), then
//! its primitives are replicated under the root with fresh ids until there are 200: every exemplar
//! (frames, HMM) and group model is a real one, so sizes and structure are what a long-running
//! daemon stores for 200 primitives with this many exemplars each.

use criterion::{Criterion, criterion_group, criterion_main};

#[path = "memory_fixture.rs"]
mod memory_fixture;
use memory_fixture::{learned, replicated};

fn snapshot(c: &mut Criterion) {
    let memory = replicated(&learned(), 200);
    let bytes = mneme::mcap::encode_snapshot(&memory).unwrap();
    eprintln!(
        "memory: {} primitives, {} nodes, {} exemplars, {} stored frames; snapshot {:.1} MB",
        memory.tree.primitives().len(),
        memory.tree.nodes().len(),
        memory.tree.exemplars().len(),
        memory.tree.stored_frames(),
        bytes.len() as f64 / 1e6
    );
    let back = mneme::mcap::decode_snapshot(&bytes).unwrap();
    assert_eq!(serde_json::to_string(&back).unwrap(), serde_json::to_string(&memory).unwrap());
    let dir = tempfile::tempdir().unwrap();
    let store = mneme::mcap::SnapshotStore::open(dir.path(), 3).unwrap();
    let mut g = c.benchmark_group("snapshot_200_primitives");
    g.sample_size(20);
    g.bench_function("encode", |b| b.iter(|| mneme::mcap::encode_snapshot(&memory).unwrap()));
    g.bench_function("decode", |b| b.iter(|| mneme::mcap::decode_snapshot(&bytes).unwrap()));
    g.bench_function("save_atomic_fsync", |b| b.iter(|| store.save(&memory).unwrap()));
    g.bench_function("load_latest", |b| b.iter(|| store.load_latest().unwrap().unwrap()));
    g.bench_function("json_encode_for_comparison", |b| b.iter(|| serde_json::to_vec(&memory).unwrap()));
    g.finish();
    // A larger memory: how the save scales with size (the disk's share grows with it).
    let larger = replicated(&learned(), 270);
    eprintln!(
        "larger memory: {} primitives; snapshot {:.1} MB",
        larger.tree.primitives().len(),
        mneme::mcap::encode_snapshot(&larger).unwrap().len() as f64 / 1e6
    );
    let mut g = c.benchmark_group("snapshot_270_primitives");
    g.sample_size(20);
    g.bench_function("save_atomic_fsync", |b| b.iter(|| store.save(&larger).unwrap()));
    g.finish();
}

criterion_group!(benches, snapshot);
criterion_main!(benches);
