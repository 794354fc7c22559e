//! One prediction update with 100 primitives (issue 10 target: under 1 ms, so that it runs at
//! mocap rate in the daemon): push one frame into the incremental predictor (every primitive's
//! forward filter advances) and predict 1 s ahead (rank all primitives, continue the best one); and
//! building the predictor.
//! The memory holds 100+ real primitives (memory_fixture.rs); frames come from the fixture stream.

use criterion::{Criterion, criterion_group, criterion_main};
use mneme::eval::{StreamConfig, build_stream, shuffled_order};
use mneme::learner::{Continuation, PosePipeline, PredictionPrior, Predictor};

#[path = "memory_fixture.rs"]
mod memory_fixture;
use memory_fixture::{learned, replicated};

fn prediction(c: &mut Criterion) {
    let memory = replicated(&learned(), 100);
    let model = mneme::kinematics::bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &["walk", "kick"]).unwrap();
    let spec = PosePipeline::spec(&model);
    let config = StreamConfig { rate: 30.0, seed: 9, ..Default::default() };
    let s = build_stream(&model, &clips, &shuffled_order(clips.len(), 1, 9), &spec, &config).unwrap();
    let primitives = memory.tree.primitives().len();
    let mut group = c.benchmark_group(format!("predict/{primitives}_primitives"));
    // Building a predictor aligns every primitive's representative sequences to its model (the
    // learner does it once per segment, off the ingest path).
    group.bench_function("build", |b| {
        b.iter(|| std::hint::black_box(Predictor::new(&memory, None, PredictionPrior::Graph).unwrap()))
    });
    for (name, continuation) in [
        ("aligned", Continuation::Aligned),
        ("state_sequence", Continuation::StateSequence),
        ("expected", Continuation::Expected),
    ] {
        let mut predictor =
            Predictor::new(&memory, None, PredictionPrior::Graph).unwrap().with_continuation(continuation);
        // Twenty frames in, as in the middle of a motion.
        for f in &s.features[..20] {
            predictor.push(f).unwrap();
        }
        let mut i = 20;
        group.bench_function(format!("push_and_predict_1s/{name}"), |b| {
            b.iter(|| {
                predictor.push(&s.features[i]).unwrap();
                i = if i + 1 < s.features.len() { i + 1 } else { 20 };
                std::hint::black_box(predictor.predict(Some(1.0)).unwrap());
            })
        });
        group.bench_function(format!("push_only/{name}"), |b| {
            b.iter(|| {
                predictor.push(&s.features[i]).unwrap();
                i = if i + 1 < s.features.len() { i + 1 } else { 20 };
            })
        });
    }
    group.finish();
}

criterion_group!(benches, prediction);
criterion_main!(benches);
