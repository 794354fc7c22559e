//! Physics playback step time: the bundled humanoid in each root mode (real time at 240 Hz is
//! 4167 µs per step, so 20x real time needs under 208 µs), the effect of solver substeps, and how
//! the step scales with the number of bodies (chains of capsule links on spherical joints).

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use mneme::kinematics::{Clip, LoadOptions, Model, bundled_humanoid};
use mneme::playback::{Humanoid, PlaybackConfig, Reference, ReferenceScratch, ReferenceState, RootMode};

/// Times `n` steps of `humanoid` along `reference`. At the end of the reference the humanoid is
/// rebuilt at its start (not timed), so no step ever sees the root jump back.
#[allow(clippy::too_many_arguments)]
fn run(
    model: &Model,
    config: &PlaybackConfig,
    humanoid: &mut Humanoid,
    reference: &Reference,
    state: &mut ReferenceState,
    scratch: &mut ReferenceScratch,
    t: &mut f64,
    n: u64,
) -> std::time::Duration {
    let dt = humanoid.dt();
    let mut total = std::time::Duration::ZERO;
    let mut started = std::time::Instant::now();
    for _ in 0..n {
        *t += dt;
        if *t > reference.end() {
            total += started.elapsed();
            *t = reference.start();
            reference.state(model, *t, dt, scratch, state);
            *humanoid = Humanoid::new(model, config, state).unwrap();
            *t += dt;
            started = std::time::Instant::now();
        }
        reference.state(model, *t, dt, scratch, state);
        humanoid.step(model, state).expect("finite");
    }
    total + started.elapsed()
}

fn bench_setup(
    c: &mut Criterion,
    group: &str,
    model: &Model,
    reference: &Reference,
    configs: &[(String, PlaybackConfig)],
) {
    let mut g = c.benchmark_group(group);
    g.sample_size(20).measurement_time(std::time::Duration::from_secs(3));
    for (name, config) in configs {
        let mut scratch = ReferenceScratch::new(model);
        let mut state = ReferenceState::new(model);
        reference.state(model, reference.start(), 1.0 / config.rate, &mut scratch, &mut state);
        let mut humanoid = Humanoid::new(model, config, &state).unwrap();
        let mut t = reference.start();
        g.bench_function(BenchmarkId::from_parameter(name), |b| {
            b.iter_custom(|iters| run(model, config, &mut humanoid, reference, &mut state, &mut scratch, &mut t, iters))
        });
    }
    g.finish();
}

fn humanoid(c: &mut Criterion) {
    let model = bundled_humanoid().unwrap();
    let clip = Clip::load_deepmimic(&model, mneme::fixtures_dir().join("motions/humanoid3d_walk.txt")).unwrap();
    // A minute of walking, cycle after cycle.
    let rate = 120.0;
    let poses: Vec<_> = (0..(60.0 * rate) as usize)
        .map(|i| {
            let mut p = mneme::kinematics::Pose::rest(&model);
            clip.sample_looped(&model, i as f64 / rate, &mut p);
            p
        })
        .collect();
    let reference = Reference::at_rate(&model, rate, poses).unwrap();
    let mut configs = Vec::new();
    for root in [RootMode::Fixed, RootMode::Kinematic, RootMode::Free] {
        configs.push((format!("{root:?}").to_lowercase(), PlaybackConfig { root, ..Default::default() }));
    }
    for iters in [2, 4] {
        configs.push((
            format!("kinematic_{iters}_substeps"),
            PlaybackConfig { root: RootMode::Kinematic, solver_iterations: iters, ..Default::default() },
        ));
    }
    for root in [RootMode::Fixed, RootMode::Kinematic] {
        configs.push((
            format!("{}_no_self_collision", format!("{root:?}").to_lowercase()),
            PlaybackConfig { root, self_collision: false, ..Default::default() },
        ));
    }
    configs.push((
        "kinematic_1_pgs_sweep".into(),
        PlaybackConfig { root: RootMode::Kinematic, pgs_iterations: 1, ..Default::default() },
    ));
    bench_setup(c, "playback_step_humanoid", &model, &reference, &configs);
}

/// A chain of `n` capsule links joined by spherical joints, hanging from the root.
fn chain(n: usize) -> Model {
    let mut urdf = String::from("<robot name=\"chain\">");
    for i in 0..=n {
        urdf += &format!(
            "<link name=\"l{i}\"><inertial><mass value=\"1\"/><origin xyz=\"0 0 -0.1\"/>\
             <inertia ixx=\"0.01\" iyy=\"0.01\" izz=\"0.002\" ixy=\"0\" ixz=\"0\" iyz=\"0\"/></inertial>\
             <collision><origin xyz=\"0 0 -0.1\"/><geometry><capsule radius=\"0.03\" length=\"0.14\"/></geometry></collision></link>"
        );
        if i > 0 {
            urdf += &format!(
                "<joint name=\"j{i}\" type=\"spherical\"><parent link=\"l{}\"/><child link=\"l{i}\"/><origin xyz=\"0 0 -0.2\"/></joint>",
                i - 1
            );
        }
    }
    urdf += "</robot>";
    Model::from_urdf_str(&urdf, LoadOptions::default()).unwrap()
}

fn scaling(c: &mut Criterion) {
    for root in [RootMode::Fixed, RootMode::Free] {
        let mut g = c.benchmark_group(format!("playback_step_chain_{}", format!("{root:?}").to_lowercase()));
        g.sample_size(20).measurement_time(std::time::Duration::from_secs(2));
        for n in [4usize, 8, 16, 32] {
            let model = chain(n);
            let mut bent = mneme::kinematics::Pose::rest(&model);
            for (i, _) in model.moving_joints() {
                bent.set_joint_rotation(
                    &model,
                    i,
                    mneme::kinematics::nalgebra::UnitQuaternion::from_euler_angles(0.2, 0.1, 0.0),
                );
            }
            bent.root.translation.vector.z = 0.25 * (n + 1) as f64;
            let reference =
                Reference::new(&model, vec![0.0, 1.0], vec![mneme::kinematics::Pose::rest(&model), bent]).unwrap();
            let config = PlaybackConfig { root, ground: Some(false), ..Default::default() };
            let mut scratch = ReferenceScratch::new(&model);
            let mut state = ReferenceState::new(&model);
            reference.state(&model, 0.0, 1.0 / config.rate, &mut scratch, &mut state);
            let mut humanoid = Humanoid::new(&model, &config, &state).unwrap();
            let mut t = 0.0;
            g.bench_function(BenchmarkId::from_parameter(n + 1), |b| {
                b.iter_custom(|iters| {
                    run(&model, &config, &mut humanoid, &reference, &mut state, &mut scratch, &mut t, iters)
                })
            });
        }
        g.finish();
    }
}

criterion_group!(benches, humanoid, scaling);
criterion_main!(benches);
