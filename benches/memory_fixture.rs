//! A memory with many real primitives for benchmarks: learned from the fixture clips (two epochs
//! over a 5-clip stream at 30 Hz), its primitives then replicated under the root with fresh ids, so
//! every exemplar (frames, HMM) and group model is a real one. Included by several benches.

use mneme::eval::{StreamConfig, build_stream, shuffled_order};
use mneme::learner::{Learner, LearnerConfig, Memory, PosePipeline};
use serde_json::Value;

/// The memory learned from the fixture clips.
pub fn learned() -> Memory {
    let model = mneme::kinematics::bundled_humanoid().unwrap();
    let clips = mneme::fixture_clips(&model, &["walk", "punch", "jump", "kick", "cartwheel"]).unwrap();
    let config = StreamConfig { rate: 30.0, seed: 3, ..Default::default() };
    let spec = PosePipeline::spec(&model);
    let s = build_stream(&model, &clips, &shuffled_order(clips.len(), 3, 3), &spec, &config).unwrap();
    let mut learner = Learner::new(spec.dim(), spec.names.clone(), LearnerConfig::at_rate(30.0)).unwrap();
    let mut out = Vec::new();
    for _ in 0..2 {
        for f in &s.features {
            learner.push(f, &mut out).unwrap();
        }
        learner.flush(&mut out).unwrap();
    }
    learner.into_memory()
}

fn shift(v: &Value, by: u64) -> Value {
    Value::from(v.as_u64().unwrap() + by)
}

/// `memory` with its primitives replicated under the root until there are at least `target`.
pub fn replicated(memory: &Memory, target: usize) -> Memory {
    let have = memory.tree.primitives().len().max(1);
    let copies = target.div_ceil(have) as u64;
    let mut doc = serde_json::to_value(memory).unwrap();
    let tree = doc["tree"].as_object_mut().unwrap();
    let (nn, ne) = (tree["next_node"].as_u64().unwrap(), tree["next_exemplar"].as_u64().unwrap());
    let nodes = tree["nodes"].as_object().unwrap().clone();
    let exemplars = tree["exemplars"].as_object().unwrap().clone();
    let mut new_nodes = nodes.clone();
    let mut new_exemplars = exemplars.clone();
    for k in 1..copies {
        let (on, oe) = (k * nn, k * ne);
        let node_id = |v: &Value| if v.as_u64() == Some(0) { Value::from(0) } else { shift(v, on) };
        for (id, n) in &nodes {
            let mut n = n.clone();
            let ids = |n: &mut Value, key: &str, by: &dyn Fn(&Value) -> Value| {
                let a: Vec<Value> = n[key].as_array().unwrap().iter().map(by).collect();
                n[key] = Value::Array(a);
            };
            if id == "0" {
                let root = new_nodes.get_mut("0").unwrap();
                for key in ["children", "exemplars"] {
                    let extra: Vec<Value> = n[key]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|v| if key == "children" { shift(v, on) } else { shift(v, oe) })
                        .collect();
                    root[key].as_array_mut().unwrap().extend(extra);
                }
                continue;
            }
            n["id"] = shift(&n["id"], on);
            n["parent"] = node_id(&n["parent"]);
            ids(&mut n, "children", &|v| shift(v, on));
            ids(&mut n, "exemplars", &|v| shift(v, oe));
            ids(&mut n, "representatives", &|v| shift(v, oe));
            new_nodes.insert((id.parse::<u64>().unwrap() + on).to_string(), n);
        }
        for (id, e) in &exemplars {
            let mut e = e.clone();
            e["id"] = shift(&e["id"], oe);
            e["node"] = node_id(&e["node"]);
            new_exemplars.insert((id.parse::<u64>().unwrap() + oe).to_string(), e);
        }
    }
    tree.insert("nodes".into(), Value::Object(new_nodes));
    tree.insert("exemplars".into(), Value::Object(new_exemplars));
    tree.insert("next_node".into(), Value::from(copies * nn));
    tree.insert("next_exemplar".into(), Value::from(copies * ne));
    tree.insert("touched".into(), Value::Array(Vec::new()));
    let out: Memory = serde_json::from_value(doc).unwrap();
    assert!(out.tree.primitives().len() >= target);
    out
}
