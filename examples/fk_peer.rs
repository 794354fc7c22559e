//! Rust half of `benches/fk_peer.py`: FK timing and link positions on configurations chosen by the
//! peer script, so mneme and pinocchio are measured on identical inputs.
//!
//! Usage: `fk_peer URDF CONFIGS.json REPEATS` where CONFIGS.json is a list of `{joint: angle}` maps.
//! Prints JSON: nanoseconds per FK (all links) and the world position of every link for each config.

use std::time::Instant;

use mneme::kinematics::nalgebra::Isometry3;
use mneme::kinematics::{LoadOptions, Model, Pose};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 4 {
        return Err("usage: fk_peer URDF CONFIGS.json REPEATS".into());
    }
    let model = Model::from_urdf_file(&args[1], LoadOptions::default())?;
    let configs: Vec<std::collections::BTreeMap<String, f64>> =
        serde_json::from_str(&std::fs::read_to_string(&args[2])?)?;
    let repeats: usize = args[3].parse()?;
    let poses: Vec<Pose> = configs
        .iter()
        .map(|c| {
            let mut pose = Pose::rest(&model);
            for (name, v) in c {
                let j = model.joint_index(name)?;
                pose.values[model.joints[j].value_offset] = *v;
            }
            Ok(pose)
        })
        .collect::<Result<_, mneme::kinematics::KinematicsError>>()?;
    let mut out = vec![Isometry3::identity(); model.links.len()];
    // Warm up, then time `repeats` passes over all configurations.
    for p in &poses {
        model.forward_kinematics(p, &mut out)?;
    }
    let start = Instant::now();
    let mut checksum = 0.0;
    for _ in 0..repeats {
        for p in &poses {
            model.forward_kinematics(std::hint::black_box(p), &mut out)?;
            checksum += out[out.len() - 1].translation.x;
        }
    }
    let ns = start.elapsed().as_nanos() as f64 / (repeats * poses.len()) as f64;
    let links: Vec<serde_json::Value> = poses
        .iter()
        .map(|p| {
            model.forward_kinematics(p, &mut out).expect("sizes checked");
            let m: serde_json::Map<String, serde_json::Value> = model
                .links
                .iter()
                .zip(&out)
                .map(|(l, iso)| (l.name.clone(), serde_json::json!(iso.translation.vector.as_slice())))
                .collect();
            serde_json::Value::Object(m)
        })
        .collect();
    println!(
        "{}",
        serde_json::json!({"ns_per_fk": ns, "links": links, "checksum": checksum, "num_links": model.links.len()})
    );
    Ok(())
}
