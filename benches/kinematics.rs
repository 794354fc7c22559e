//! Criterion benches of the kinematics hot paths: FK of all links, one warm-started IK frame, and
//! feature extraction of one frame. Targets (issue 2): FK of the humanoid < 1 µs, IK frame < 100 µs.

use criterion::{Criterion, criterion_group, criterion_main};
use mneme::kinematics::nalgebra::{Isometry3, Point3};
use mneme::kinematics::{
    Clip, FeatureExtractor, FeatureSpec, IkConfig, IkSolver, LoadOptions, MarkerSet, Model, Pose, bundled_humanoid,
};
use std::hint::black_box;

fn walk(model: &Model) -> Clip {
    Clip::load_deepmimic(model, mneme::fixtures_dir().join("motions/humanoid3d_walk.txt"))
        .unwrap()
        .resample(model, 60.0)
        .unwrap()
}

fn fk(c: &mut Criterion) {
    let model = bundled_humanoid().unwrap();
    let clip = walk(&model);
    let mut out = vec![Isometry3::identity(); model.links.len()];
    let mut i = 0;
    c.bench_function("fk/humanoid_16_links", |b| {
        b.iter(|| {
            i = (i + 1) % clip.poses.len();
            model.forward_kinematics(black_box(&clip.poses[i]), &mut out).unwrap();
            black_box(&out);
        })
    });
    let revolute =
        Model::from_urdf_file(mneme::fixtures_dir().join("humanoid_revolute.urdf"), LoadOptions::default()).unwrap();
    let pose = Pose::rest(&revolute);
    let mut out = vec![Isometry3::identity(); revolute.links.len()];
    c.bench_function("fk/humanoid_revolute_32_links", |b| {
        b.iter(|| {
            revolute.forward_kinematics(black_box(&pose), &mut out).unwrap();
            black_box(&out);
        })
    });
}

fn ik(c: &mut Criterion) {
    let model = bundled_humanoid().unwrap();
    let clip = walk(&model);
    let markers = MarkerSet::from_collision_geometry(&model).unwrap();
    let mut links = vec![Isometry3::identity(); model.links.len()];
    let targets: Vec<Vec<Point3<f64>>> = clip
        .poses
        .iter()
        .map(|p| {
            model.forward_kinematics(p, &mut links).unwrap();
            let mut t = vec![Point3::origin(); markers.len()];
            markers.positions(&links, &mut t).unwrap();
            t
        })
        .collect();
    let mut solver = IkSolver::new(&model, markers, IkConfig::default());
    let mut pose = Pose::rest(&model);
    solver.solve(&model, &targets[0], None, &mut pose).unwrap();
    let mut i = 0;
    c.bench_function("ik/frame_warm_47_markers", |b| {
        b.iter(|| {
            i = (i + 1) % targets.len();
            black_box(solver.solve(&model, black_box(&targets[i]), None, &mut pose).unwrap());
        })
    });
}

fn features(c: &mut Criterion) {
    let model = bundled_humanoid().unwrap();
    let clip = walk(&model);
    let spec = FeatureSpec::heading_invariant(&model);
    let mut ex = FeatureExtractor::new(&model, spec.clone());
    let mut out = vec![0.0; spec.dim()];
    let mut i = 0;
    c.bench_function("features/extract_frame_36", |b| {
        b.iter(|| {
            i = (i + 1) % clip.poses.len();
            ex.push(&model, black_box(&clip.poses[i]), 1.0 / 60.0, &mut out).unwrap();
            black_box(&out);
        })
    });
}

criterion_group!(benches, fk, ik, features);
criterion_main!(benches);
