//! Plays every fixture clip on the rapier humanoid and prints tracking and step time.
//! `cargo run --release --example play_probe [-- fixed|kinematic|free [clip...]]`

use mneme::kinematics::{FIXTURE_CLIP_NAMES, bundled_humanoid};
use mneme::playback::{PlaybackConfig, Reference, RootMode, play};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let root: RootMode = args.first().map(|s| s.parse().expect("root mode")).unwrap_or_default();
    let names: Vec<&str> =
        if args.len() > 1 { args[1..].iter().map(|s| s.as_str()).collect() } else { FIXTURE_CLIP_NAMES.to_vec() };
    let model = bundled_humanoid().unwrap();
    let mut config = PlaybackConfig { root, ..Default::default() };
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(g) = env("GRAVITY") {
        config.gravity = g;
    }
    if let Some(k) = env("STIFFNESS") {
        config.gains.stiffness = k;
    }
    if let Some(d) = env("DAMPING") {
        config.gains.damping = d;
    }
    if std::env::var("SELF_COLLISION").is_ok() {
        config.self_collision = true;
    }
    if let Some(i) = env("PGS") {
        config.pgs_iterations = i as usize;
    }
    if let Some(i) = env("ITERS") {
        config.solver_iterations = i as usize;
    }

    for clip in mneme::fixture_clips(&model, &names).unwrap() {
        let reference = Reference::from_clip(&model, &clip.clip).unwrap();
        let t = std::time::Instant::now();
        match play(&model, &reference, &config) {
            Ok(r) => {
                let el = t.elapsed().as_secs_f64();
                let worst = r.tracking.iter().fold(&r.tracking[0], |a, b| if b.rms > a.rms { b } else { a });
                println!(
                    "{:16} {:6} steps  mean rms {:.4} rad  worst {} {:.3}  root {:.4} m  vmax {:.1} m/s {:.1} rad/s  {:.1} us/step  {:.0}x RT  fell {:?} events {} dofs {} bodies {}",
                    clip.label,
                    r.frames.len(),
                    r.mean_rms,
                    worst.joint,
                    worst.rms,
                    r.root_rms,
                    r.max_linear_speed,
                    r.max_angular_speed,
                    el * 1e6 / r.frames.len() as f64,
                    reference.duration() / el,
                    r.fell_at,
                    r.events.len(),
                    r.dofs,
                    r.bodies
                );
            }
            Err(e) => println!("{:16} ERROR {e}", clip.label),
        }
    }
}
