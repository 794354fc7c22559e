//! Quick look at segmentation quality on fixture streams (development probe; the full harness is
//! `segment_eval`). Usage: segment_probe [seed] [warp] [noise] [key=value overrides...]
use mneme::eval::{Detection, StreamConfig, TOLERANCES, build_stream, count_boundaries, shuffled_order};
use mneme::kinematics::{FeatureSpec, bundled_humanoid};
use mneme::segment::{KlConfig, KlSegmenter, Segmenter, WindowChangeConfig, WindowChangeDetector, segment_all};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seed: u64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(1);
    let warp: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(0.1);
    let noise: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0.0);
    let mut kl = KlConfig::default();
    let mut rate = 60.0;
    for a in args.iter().skip(3) {
        let (k, v) = a.split_once('=').unwrap();
        let v: f64 = v.parse().unwrap();
        match k {
            "rate" => rate = v,
            "window" => kl.window = v,
            "delay" => kl.delay = v,
            "m" => kl.embedding = v as usize,
            "commit" => kl.commit = v,
            "cscale" => kl.switch_cost_scale = v,
            "cq" => kl.switch_cost_quantile = v,
            "sscale" => kl.sigma_scale = v,
            "floor" => kl.scaling = mneme::segment::Scaling::PerChannel { floor: v },
            "pooled" => kl.scaling = mneme::segment::Scaling::Pooled,
            "lag" => kl.boundary_lag = Some(v as usize),
            "history" => kl.history = v,
            _ => panic!("unknown {k}"),
        }
    }
    kl.rate = rate;
    let model = bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &mneme::FIXTURE_CLIP_NAMES).unwrap();
    let spec = FeatureSpec::heading_invariant(&model);
    let config = StreamConfig { rate, warp, noise, seed, max_cycles: 2, ..Default::default() };
    let stream = build_stream(&model, &clips, &shuffled_order(clips.len(), 2, seed), &spec, &config).unwrap();
    let dim = stream.channels.len();
    let t = std::time::Instant::now();
    let mut seg = KlSegmenter::new(dim, kl.clone()).unwrap();
    if std::env::var("KNOWN").is_ok() {
        let known: Vec<mneme::segment::KnownState> = (0..clips.len())
            .map(|k| {
                let c = StreamConfig { rate, seed: 1000 + k as u64, ..Default::default() };
                let s = build_stream(&model, &clips, &[k], &spec, &c).unwrap();
                mneme::segment::KnownState::new(k as u64, s.features)
            })
            .collect();
        seg.set_known_states(known).unwrap();
    }
    let b = segment_all(&mut seg, &stream.features).unwrap();
    let el = t.elapsed();
    let cal = seg.calibration().unwrap();
    println!(
        "frames {} truth {} kl detected {} sigma {:.3} C {:.3} geo {:?} ({:.1} us/frame)",
        stream.len(),
        stream.boundaries.len(),
        b.len(),
        cal.sigma,
        cal.switch_cost,
        seg.geometry(),
        el.as_secs_f64() * 1e6 / stream.len() as f64
    );
    let dets: Vec<Detection> = b.iter().map(|x| Detection { frame: x.frame, decided_at: x.decided_at }).collect();
    for tol in TOLERANCES {
        let s = count_boundaries(&stream.boundaries, &dets, rate, tol, stream.len()).scores(tol);
        println!(
            "  kl  tol {tol}: P {:.2} R {:.2} F1 {:.2} delay {:.2} offset {:.2}",
            s.precision,
            s.recall,
            s.f1,
            s.mean_delay.unwrap_or(f64::NAN),
            s.mean_offset.unwrap_or(f64::NAN)
        );
    }
    {
        let mut signed = Vec::new();
        for x in &b {
            if let Some(t) = stream.boundaries.iter().min_by_key(|t| t.abs_diff(x.frame)) {
                if (t.abs_diff(x.frame) as f64) < 0.5 * rate {
                    signed.push(x.frame as f64 - *t as f64);
                }
            }
        }
        signed.sort_by(f64::total_cmp);
        println!(
            "  signed offset (frames): median {:.1} mean {:.1} lag {}",
            signed[signed.len() / 2],
            signed.iter().sum::<f64>() / signed.len() as f64,
            seg.geometry().boundary_lag
        );
    }
    if std::env::var("SHOW").is_ok() {
        println!("truth {:?}", stream.boundaries);
        println!("det   {:?}", b.iter().map(|x| x.frame).collect::<Vec<_>>());
        println!("str   {:?}", b.iter().map(|x| (x.strength * 100.0).round() / 100.0).collect::<Vec<_>>());
        println!("delay {:?}", b.iter().map(|x| x.decided_at - x.switch_frame).collect::<Vec<_>>());
        println!("next  {:?}", b.iter().map(|x| x.next).collect::<Vec<_>>());
    }
    if std::env::var("SEGS").is_ok() {
        for seg in &stream.segments {
            let inside: Vec<usize> = b.iter().map(|x| x.frame).filter(|&f| f >= seg.start && f < seg.end).collect();
            println!(
                "  {:>15} [{:>5},{:>5}) {:.2}s x{}: {:?}",
                stream.label_names[seg.label],
                seg.start,
                seg.end,
                (seg.end - seg.start) as f64 / rate,
                seg.cycles,
                inside.iter().map(|f| f - seg.start).collect::<Vec<_>>()
            );
        }
    }
    let mut base = WindowChangeDetector::new(dim, WindowChangeConfig { rate, ..Default::default() }).unwrap();
    let bb = segment_all(&mut base, &stream.features).unwrap();
    let dets: Vec<Detection> = bb.iter().map(|x| Detection { frame: x.frame, decided_at: x.decided_at }).collect();
    let s = count_boundaries(&stream.boundaries, &dets, rate, 0.5, stream.len()).scores(0.5);
    println!("  base tol 0.5: P {:.2} R {:.2} F1 {:.2} n {}", s.precision, s.recall, s.f1, bb.len());
    let _ = base.dim();
}
