//! Criterion benches of the on-line segmenter's per-frame cost on real features (the 15 fixture clips
//! in a shuffled 60 Hz stream): the issue's configuration (D = 35, m = 2, W = 0.5 s, L = 10 s), the
//! defaults (W = 1 s) without and with 15 known states, and without seen states. Before timing, one
//! simulated hour of frames is pushed through the first configuration and its buffer size is printed
//! after 10, 30 and 60 minutes (it must not change once the seen states are full).

use criterion::{Criterion, criterion_group, criterion_main};
use mneme::eval::{StreamConfig, build_stream, shuffled_order};
use mneme::kinematics::{FeatureSpec, bundled_humanoid};
use mneme::segment::{KlConfig, KlSegmenter, KnownState, Segmenter, segment_all};
use std::hint::black_box;

fn stream(dim: usize) -> (Vec<Vec<f64>>, Vec<KnownState>) {
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &mneme::FIXTURE_CLIP_NAMES).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let config = StreamConfig { seed: 3, warp: 0.1, max_cycles: 2, ..Default::default() };
    let s = build_stream(&model, &clips, &shuffled_order(clips.len(), 2, 3), &spec, &config).unwrap();
    let frames = s.features.iter().map(|f| f[..dim].to_vec()).collect();
    let known = (0..clips.len())
        .map(|k| {
            let c = StreamConfig { seed: 100 + k as u64, ..Default::default() };
            let one = build_stream(&model, &clips, &[k], &spec, &c).unwrap();
            KnownState::new(k as u64, one.features.iter().map(|f| f[..dim].to_vec()).collect())
        })
        .collect();
    (frames, known)
}

/// A segmenter already past its warm-up, so that the bench times the steady state.
fn calibrated(dim: usize, config: KlConfig, frames: &[Vec<f64>], known: Option<&[KnownState]>) -> KlSegmenter {
    let mut probe = KlSegmenter::new(dim, config.clone()).unwrap();
    segment_all(&mut probe, &frames[..1200]).unwrap();
    let mut seg = KlSegmenter::with_calibration(dim, config, probe.calibration().unwrap().clone()).unwrap();
    if let Some(k) = known {
        seg.set_known_states(k.to_vec()).unwrap();
    }
    let mut out = Vec::new();
    for f in &frames[..1200] {
        seg.push(f, &mut out).unwrap();
    }
    seg
}

fn per_frame(c: &mut Criterion) {
    let dim = 35;
    let (frames, known) = stream(dim);
    let issue = KlConfig { window: 0.5, ..KlConfig::at_rate(60.0) };

    // One hour at 60 Hz: the state must stay the same size once the seen states are full.
    let mut seg = calibrated(dim, issue.clone(), &frames, None);
    let mut out = Vec::with_capacity(1024);
    let mut sizes = Vec::new();
    let started = std::time::Instant::now();
    for i in 0..216_000 {
        seg.push(&frames[i % frames.len()], &mut out).unwrap();
        if out.len() > 1000 {
            out.clear();
        }
        if [36_000, 108_000, 215_999].contains(&i) {
            sizes.push(seg.memory_bytes());
        }
    }
    eprintln!(
        "one hour (216000 frames): state {} / {} / {} bytes after 10 / 30 / 60 min ({} seen states); {:.1} us/frame",
        sizes[0],
        sizes[1],
        sizes[2],
        seg.seen_count(),
        started.elapsed().as_secs_f64() * 1e6 / 216_000.0
    );

    let cases: [(&str, KlConfig, bool); 4] = [
        ("segment/kl_d35_m2_w0.5s_l10s_60hz", issue, false),
        ("segment/kl_defaults_d35_w1s_60hz", KlConfig::at_rate(60.0), false),
        ("segment/kl_defaults_d35_w1s_60hz_no_seen", KlConfig { seen_states: 0, ..KlConfig::at_rate(60.0) }, false),
        ("segment/kl_defaults_d35_w1s_60hz_15_known", KlConfig::at_rate(60.0), true),
    ];
    for (name, config, with_known) in cases {
        let mut seg = calibrated(dim, config, &frames, with_known.then_some(&known[..]));
        let mut i = 1200;
        let mut out = Vec::with_capacity(1024);
        c.bench_function(name, |b| {
            b.iter(|| {
                seg.push(black_box(&frames[i % frames.len()]), &mut out).unwrap();
                i += 1;
                if out.len() > 1000 {
                    out.clear();
                }
            })
        });
    }
}

criterion_group! { name = benches; config = Criterion::default().sample_size(30); targets = per_frame }
criterion_main!(benches);
