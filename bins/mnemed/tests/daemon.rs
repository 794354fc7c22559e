//! The daemon as a process: bad frames are counted per reason and skipped while good ones are
//! learned; SIGTERM writes a final snapshot; a restart restores it and continues.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mneme_bus::{BUS_VERSION, PoseFrame, ServiceNames, StatusReply, control, reject};
use mneme_kinematics::{Clip, Pose, bundled_humanoid};

struct Daemon(Child);

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start(prefix: &str, dir: &std::path::Path) -> Daemon {
    let child = Command::new(env!("CARGO_BIN_EXE_mnemed"))
        .args(["--prefix", prefix, "--rate", "30", "--policy", "block", "--snapshot-every", "0", "--log", "warn"])
        .arg("--memory-dir")
        .arg(dir)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    Daemon(child)
}

fn status(prefix: &str) -> StatusReply {
    let started = Instant::now();
    loop {
        match mneme_bus::request_status(prefix, control::STATUS, Duration::from_millis(500)) {
            Ok(s) => return s,
            Err(e) if started.elapsed() > Duration::from_secs(10) => panic!("{e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

fn wait_until(prefix: &str, what: impl Fn(&StatusReply) -> bool) -> StatusReply {
    let started = Instant::now();
    loop {
        let s = status(prefix);
        if what(&s) {
            return s;
        }
        assert!(started.elapsed() < Duration::from_secs(20), "timed out: {s:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn terminate(mut d: Daemon) {
    let pid = d.0.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let started = Instant::now();
    loop {
        if let Some(code) = d.0.try_wait().unwrap() {
            assert!(code.success(), "mnemed exited with {code}");
            return;
        }
        assert!(started.elapsed() < Duration::from_secs(20), "mnemed did not stop");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn poses(n: usize) -> Vec<Pose> {
    let model = bundled_humanoid().unwrap();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/motions");
    let clip = Clip::load_deepmimic(&model, dir.join("humanoid3d_walk.txt")).unwrap();
    (0..n)
        .map(|i| {
            let mut p = Pose::rest(&model);
            clip.sample_looped(&model, i as f64 / 30.0, &mut p);
            p
        })
        .collect()
}

#[test]
fn bad_frames_are_counted_and_skipped_and_memory_survives_restarts() {
    let prefix = format!("mneme-test-{}", std::process::id());
    let dir = tempfile::tempdir().unwrap();
    let daemon = start(&prefix, dir.path());
    wait_until(&prefix, |_| true);
    let node = mneme_bus::node(false).unwrap();
    let names = ServiceNames::new(&prefix);
    let service = mneme_bus::pose_service(&node, &names).unwrap();
    let publisher = mneme_bus::pose_publisher(&service).unwrap();
    let good = poses(120);
    let ns = |i: u64| i * 1_000_000_000 / 30;
    let mut sent_good = 0u64;
    let mut expected = [0u64; reject::COUNT];
    for (i, pose) in good.iter().enumerate() {
        let i = i as u64;
        publisher.send_copy(PoseFrame::from_pose(i, ns(i), 0, pose).unwrap()).unwrap();
        sent_good += 1;
        // After some good frames, one bad frame of every kind.
        if i == 50 {
            let mut f = PoseFrame::from_pose(1000, ns(1000), 0, pose).unwrap();
            f.version = BUS_VERSION + 1;
            publisher.send_copy(f).unwrap();
            expected[reject::VERSION] += 1;
            let mut f = PoseFrame::from_pose(1000, ns(1000), 0, pose).unwrap();
            f.len -= 1;
            publisher.send_copy(f).unwrap();
            expected[reject::SIZE] += 1;
            let mut f = PoseFrame::from_pose(1000, ns(1000), 0, pose).unwrap();
            f.values[9] = f64::NAN;
            publisher.send_copy(f).unwrap();
            expected[reject::NON_FINITE] += 1;
            publisher.send_copy(PoseFrame::from_pose(i, ns(i) + 1, 0, pose).unwrap()).unwrap();
            expected[reject::DUPLICATE] += 1;
            publisher.send_copy(PoseFrame::from_pose(i + 1000, ns(i) - 1, 0, pose).unwrap()).unwrap();
            expected[reject::TIME_BACKWARDS] += 1;
        }
    }
    let bad: u64 = expected.iter().sum();
    let s = wait_until(&prefix, |s| s.received == sent_good + bad && s.learned == sent_good);
    assert_eq!(&s.rejected[..reject::COUNT], &expected[..]);
    assert_eq!((s.dropped, s.gaps, s.queued), (0, 0, sent_good));
    // A snapshot on request.
    mneme_bus::request_status(&prefix, control::SNAPSHOT, Duration::from_secs(5)).unwrap();
    wait_until(&prefix, |s| s.snapshots == 1);
    terminate(daemon);
    let store = mneme_mcap::SnapshotStore::open(dir.path(), 5).unwrap();
    let first = store.load_latest().unwrap().unwrap();
    assert_eq!(first.sequence, 2, "final snapshot at shutdown");
    assert_eq!(first.memory.counters.frames, sent_good);
    assert_eq!(first.memory.epochs, 1);
    // A restart restores it and learns on; a sequence gap is counted, a long pause closes the segment.
    let daemon = start(&prefix, dir.path());
    wait_until(&prefix, |_| true);
    let publisher = mneme_bus::pose_publisher(&service).unwrap();
    for (i, pose) in good.iter().enumerate().take(60) {
        let i = i as u64;
        let seq = if i < 30 { i } else { i + 5 };
        let t = if i < 30 { ns(i) } else { ns(i) + 2_000_000_000 };
        publisher.send_copy(PoseFrame::from_pose(seq, t, 0, pose).unwrap()).unwrap();
    }
    let s = wait_until(&prefix, |s| s.learned == 60);
    assert_eq!((s.gaps, s.long_gaps), (5, 1));
    terminate(daemon);
    let second = store.load_latest().unwrap().unwrap();
    assert_eq!(second.memory.counters.frames, sent_good + 60);
    assert_eq!(second.memory.epochs, 3, "the restored memory's epoch, then one closed by the long pause");
}
