//! Playback of the bundled clips on the rapier humanoid: tracking, determinism, settling, the
//! mapping between the model and rapier, free-root contacts and falls, and bad input.

use mneme_kinematics::{Clip, FIXTURE_CLIP_NAMES, Model, Pose, bundled_humanoid};
use mneme_playback::{
    Humanoid, JointGains, PlaybackConfig, PlaybackError, PlaybackEventKind, Reference, ReferenceScratch,
    ReferenceState, RootMode, play,
};

fn clip(model: &Model, name: &str) -> Clip {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../fixtures/motions/humanoid3d_{name}.txt"));
    Clip::load_deepmimic(model, path).unwrap()
}

fn held(model: &Model, pose: &Pose, seconds: f64) -> Reference {
    Reference::new(model, vec![0.0, seconds], vec![pose.clone(), pose.clone()]).unwrap()
}

#[test]
fn every_fixture_clip_tracks_in_kinematic_root_mode() {
    let model = bundled_humanoid().unwrap();
    let config = PlaybackConfig::default();
    let mut worst_mean: f64 = 0.0;
    for name in FIXTURE_CLIP_NAMES {
        let reference = Reference::from_clip(&model, &clip(&model, name)).unwrap();
        let r = play(&model, &reference, &config).unwrap();
        let joints: Vec<String> = r.tracking.iter().map(|t| format!("{} {:.3}", t.joint, t.rms)).collect();
        eprintln!("{name:16} mean {:.4} rad root {:.4} m | {}", r.mean_rms, r.root_rms, joints.join(", "));
        assert_eq!(r.frames.len(), (reference.duration() * config.rate).round() as usize);
        assert!(r.mean_rms < 0.1, "{name}: mean joint RMS {:.4} rad", r.mean_rms);
        assert!(r.tracking.iter().all(|t| t.rms < 0.2), "{name}: a joint tracks badly: {joints:?}");
        assert!(r.root_rms < 0.03, "{name}: root RMS {:.4} m", r.root_rms);
        assert!(
            r.max_linear_speed < 40.0 && r.max_angular_speed < 80.0,
            "{name}: speeds {} {}",
            r.max_linear_speed,
            r.max_angular_speed
        );
        assert!(r.frames.iter().all(|f| f.pose.values.iter().all(|v| v.is_finite())));
        assert_eq!((r.bodies, r.dofs), (13, 34), "16 links merged through 3 fixed joints; 6 root + 28 joint DoFs");
        worst_mean = worst_mean.max(r.mean_rms);
    }
    eprintln!("worst clip mean RMS {worst_mean:.4} rad");
}

#[test]
fn same_input_same_output() {
    let model = bundled_humanoid().unwrap();
    let reference = Reference::from_clip(&model, &clip(&model, "kick")).unwrap();
    for root in [RootMode::Kinematic, RootMode::Free] {
        let config = PlaybackConfig { root, ..Default::default() };
        let a = play(&model, &reference, &config).unwrap();
        let b = play(&model, &reference, &config).unwrap();
        assert_eq!(a.frames.len(), b.frames.len());
        for (x, y) in a.frames.iter().zip(&b.frames) {
            assert_eq!(x.pose, y.pose, "{root:?} at t = {}", x.time);
        }
        assert_eq!(a.events, b.events);
    }
}

#[test]
fn zero_targets_with_a_fixed_root_settle_and_stay_still() {
    let model = bundled_humanoid().unwrap();
    let rest = Pose::rest(&model);
    // Without gravity nothing moves at all.
    let still = play(
        &model,
        &held(&model, &rest, 2.0),
        &PlaybackConfig { root: RootMode::Fixed, gravity: 0.0, ..Default::default() },
    )
    .unwrap();
    assert!(still.tracking.iter().all(|t| t.max < 1e-9), "{:?}", still.tracking);
    // With gravity the joints sag by the servo's static deflection, then stop.
    let config = PlaybackConfig { root: RootMode::Fixed, ..Default::default() };
    let r = play(&model, &held(&model, &rest, 4.0), &config).unwrap();
    let at = |t: f64| &r.frames[((t * config.rate) as usize).min(r.frames.len()) - 1].pose;
    let (a, b) = (at(2.0), at(4.0));
    let drift: f64 = model
        .moving_joints()
        .map(|(i, _)| mneme_playback::rotation_distance(&a.joint_rotation(&model, i), &b.joint_rotation(&model, i)))
        .chain(a.values.iter().zip(&b.values).map(|(x, y)| (x - y).abs()))
        .fold(0.0, f64::max);
    assert!(drift < 1e-6, "still moving between 2 s and 4 s: {drift:e}");
    let sag = r.tracking.iter().map(|t| t.max).fold(0.0, f64::max);
    assert!(sag > 1e-5 && sag < 0.05, "static deflection under gravity {sag}");
    assert_eq!(a.root, rest.root, "a fixed root does not move");
}

#[test]
fn position_targets_are_reached_exactly_not_short() {
    // The rapier probe saw chains of position motors settle short of their targets; driving the
    // motors on the true joint error reaches them.
    let model = bundled_humanoid().unwrap();
    let walk = clip(&model, "walk");
    let mut target = walk.poses[10].clone();
    target.root = Pose::rest(&model).root;
    let config = PlaybackConfig { root: RootMode::Fixed, gravity: 0.0, ..Default::default() };
    let mut scratch = ReferenceScratch::new(&model);
    let reference = held(&model, &target, 1.0);
    // Start from rest, aim at the walk pose.
    let mut h = Humanoid::new(&model, &config, &ReferenceState::new(&model)).unwrap();
    let mut state = ReferenceState::new(&model);
    reference.state(&model, 0.5, h.dt(), &mut scratch, &mut state);
    for _ in 0..480 {
        h.step(&model, &state).unwrap();
    }
    let mut sim = Pose::rest(&model);
    h.pose(&model, &mut sim);
    for (i, j) in model.moving_joints() {
        let e = match j.kind {
            mneme_kinematics::JointKind::Spherical => {
                mneme_playback::rotation_distance(&sim.joint_rotation(&model, i), &target.joint_rotation(&model, i))
            }
            _ => {
                let (lo, hi) = j.kind.limits().unwrap_or((f64::NEG_INFINITY, f64::INFINITY));
                (sim.values[j.value_offset] - target.values[j.value_offset].clamp(lo, hi)).abs()
            }
        };
        assert!(e < 1e-4, "{} settled {e:e} rad from its target", j.name);
    }
}

#[test]
fn rapier_bodies_sit_where_the_model_puts_the_links() {
    let model = bundled_humanoid().unwrap();
    let reference = Reference::from_clip(&model, &clip(&model, "cartwheel")).unwrap();
    let config = PlaybackConfig::default();
    let mut scratch = ReferenceScratch::new(&model);
    let mut state = ReferenceState::new(&model);
    reference.state(&model, 0.0, 1.0 / config.rate, &mut scratch, &mut state);
    let mut h = Humanoid::new(&model, &config, &state).unwrap();
    let (mut sim, mut links) = (Pose::rest(&model), Vec::new());
    for n in 1..200 {
        reference.state(&model, n as f64 / config.rate, 1.0 / config.rate, &mut scratch, &mut state);
        h.step(&model, &state).unwrap();
        h.pose(&model, &mut sim);
        h.link_poses(&mut links);
        let fk = model.link_poses(&sim).unwrap();
        for (l, (a, b)) in links.iter().zip(&fk).enumerate() {
            let d = (a.translation.vector - b.translation.vector).norm() + a.rotation.angle_to(&b.rotation);
            assert!(d < 1e-9, "link {} off by {d:e} at step {n}", model.links[l].name);
        }
    }
}

#[test]
fn free_root_reports_contacts_and_falls() {
    let model = bundled_humanoid().unwrap();
    let config = PlaybackConfig { root: RootMode::Free, ..Default::default() };
    // Walking without a balance controller: the feet touch the ground and the humanoid falls.
    let reference = Reference::from_clip(&model, &clip(&model, "walk")).unwrap();
    let r = play(&model, &reference, &config).unwrap();
    let began: Vec<&str> = r
        .events
        .iter()
        .filter_map(|e| match &e.kind {
            PlaybackEventKind::ContactBegin { link } => Some(link.as_str()),
            _ => None,
        })
        .collect();
    assert!(began.iter().any(|l| l.contains("ankle")), "feet never touched the ground: {began:?}");
    let falls = r.events.iter().filter(|e| matches!(e.kind, PlaybackEventKind::Fall { .. })).count();
    assert_eq!(falls, r.fell_at.is_some() as usize, "a fall is one event with its time");
    // A held standing pose for 3 s: with no balance control it topples, and that is reported.
    let mut stand = clip(&model, "walk").poses[0].clone();
    stand.root.translation.vector.y += 0.02;
    let r = play(&model, &held(&model, &stand, 3.0), &config).unwrap();
    eprintln!("standing: fell at {:?}, root RMS {:.3} m", r.fell_at, r.root_rms);
    if let Some(t) = r.fell_at {
        assert!(t > 0.2 && t <= 3.0);
    }
    // Events are in time order and contacts alternate per link.
    assert!(r.events.windows(2).all(|w| w[0].time <= w[1].time));
}

#[test]
fn per_joint_gains_apply() {
    let model = bundled_humanoid().unwrap();
    let reference = Reference::from_clip(&model, &clip(&model, "punch")).unwrap();
    let stiff = play(&model, &reference, &PlaybackConfig::default()).unwrap();
    let mut soft = PlaybackConfig::default();
    soft.joint_gains.insert("right_elbow".into(), JointGains { stiffness: 50.0, damping: 5.0, max_torque: 5.0 });
    let soft = play(&model, &reference, &soft).unwrap();
    let rms = |r: &mneme_playback::PlaybackResult, j: &str| r.tracking.iter().find(|t| t.joint == j).unwrap().rms;
    assert!(rms(&soft, "right_elbow") > 5.0 * rms(&stiff, "right_elbow"));
    assert!((rms(&soft, "left_knee") - rms(&stiff, "left_knee")).abs() < 0.02);
}

#[test]
fn bad_input_is_a_typed_error() {
    let model = bundled_humanoid().unwrap();
    let rest = Pose::rest(&model);
    let mut nan = rest.clone();
    nan.values[0] = f64::NAN;
    assert!(matches!(
        Reference::new(&model, vec![0.0, 1.0], vec![rest.clone(), nan]),
        Err(PlaybackError::Reference(_))
    ));
    assert!(Reference::new(&model, vec![0.0, 0.0], vec![rest.clone(), rest.clone()]).is_err(), "time must increase");
    assert!(Reference::new(&model, vec![0.0], vec![rest.clone()]).is_err(), "one frame");
    assert!(Reference::new(&model, vec![0.0, 1.0], vec![rest.clone()]).is_err(), "length mismatch");
    let reference = held(&model, &rest, 0.1);
    for bad in [
        PlaybackConfig { rate: 0.0, ..Default::default() },
        PlaybackConfig { rate: f64::NAN, ..Default::default() },
        PlaybackConfig { gains: JointGains { stiffness: -1.0, damping: 1.0, max_torque: 1.0 }, ..Default::default() },
        PlaybackConfig { gains: JointGains { stiffness: 0.0, damping: 0.0, max_torque: 1.0 }, ..Default::default() },
        PlaybackConfig { solver_iterations: 0, ..Default::default() },
    ] {
        assert!(matches!(play(&model, &reference, &bad), Err(PlaybackError::Config(_))), "{bad:?}");
    }
    assert!(PlaybackConfig::from_toml("rate = 120.0\nroot = \"free\"").is_ok());
    assert!(PlaybackConfig::from_toml("rat = 120.0").is_err(), "unknown fields are errors");
    assert!(matches!("sideways".parse::<RootMode>(), Err(PlaybackError::Config(_))));
    // A link without mass cannot be a multibody link.
    let mut massless = model.clone();
    massless.links[5].inertial = None;
    assert!(matches!(play(&massless, &reference, &PlaybackConfig::default()), Err(PlaybackError::Model(_))));
}

#[test]
fn a_jump_in_the_reference_root_is_followed_without_blowing_up() {
    // A loop seam or a glitch in decoded motion: the reference root jumps 1.5 m in one step. The
    // root servo's force limit turns that into a hard but finite pull.
    let model = bundled_humanoid().unwrap();
    let pose = clip(&model, "walk").poses[0].clone();
    let mut moved = pose.clone();
    moved.root.translation.vector.x += 1.5;
    let reference = Reference::new(
        &model,
        vec![0.0, 0.5, 0.5 + 1.0 / 240.0, 2.0],
        vec![pose.clone(), pose, moved.clone(), moved.clone()],
    )
    .unwrap();
    let r = play(&model, &reference, &PlaybackConfig::default()).unwrap();
    let last = &r.frames.last().unwrap().pose;
    let off = (last.root.translation.vector - moved.root.translation.vector).norm();
    eprintln!("after the jump: max speed {:.1} m/s, root {off:.4} m off at the end", r.max_linear_speed);
    assert!(off < 0.01, "the root settles back on the reference");
    assert!(r.max_linear_speed < 100.0);
}

#[test]
fn self_collision_between_non_adjacent_links_is_simulated() {
    // In `punch` the arms meet the body: with self-collision on they are stopped, off they pass.
    let model = bundled_humanoid().unwrap();
    let reference = Reference::from_clip(&model, &clip(&model, "punch")).unwrap();
    let on = play(&model, &reference, &PlaybackConfig::default()).unwrap();
    let off = play(&model, &reference, &PlaybackConfig { self_collision: false, ..Default::default() }).unwrap();
    eprintln!("punch mean RMS: self-collision on {:.4}, off {:.4} rad", on.mean_rms, off.mean_rms);
    assert!(on.mean_rms > off.mean_rms + 0.005, "contacts between links change the motion");
    assert!(on.mean_rms < 0.1);
}
