//! `mnemed`: the mneme daemon. It learns motion primitives on-line, for days, from the poses a mocap
//! rig publishes on iceoryx2 (see `mneme-bus` for the services and payloads).
//!
//! Poses arrive on `<prefix>/poses`; marker frames on `<prefix>/markers` are solved to poses of the
//! bundled humanoid by on-line IK (its default marker set) in the learner thread; both kinds share
//! one sequence and time line.
//!
//! Threads: the ingest thread (main) receives frames, checks them (version, size, finite values,
//! time order, duplicate and missing sequence numbers), counts every rejection by reason, and hands
//! good frames to the learner thread through a bounded queue; it never waits for learning unless the
//! queue policy is `block`. It runs at real-time priority (`ingest_rt_priority`, when permitted)
//! while it leaves its core idle most of the time (see `RealtimeGuard`). The learner thread runs
//! the same pose pipeline as `mneme replay`, publishes learner events and writes snapshots
//! (periodically, on request and at shutdown). A gap in time longer than `gap` seconds closes the
//! open segment. SIGINT/SIGTERM: stop ingest, learn what is queued, close the open segment, write a
//! snapshot, exit 0. On start the newest valid snapshot in the memory directory is restored (or an
//! empty memory made at `rate`).
//!
//! Queries (`<prefix>/query`: a primitive, the tree, the graph) are answered by the learner thread
//! from its memory between frames, as compact JSON. Generate requests (`<prefix>/generate`) are handed to the learner thread, which gives a copy of
//! the memory to a generator thread: it walks the motion graph, performs the motion on the physics
//! humanoid (`mneme-playback`) and writes a playback MCAP under `<memory_dir>/generated/`; the
//! reply (walk, tracking, path) goes back through the ingest thread. Neither ingest nor learning
//! waits for it.
//!
//! Settings: embedded defaults, then a TOML file (`--config`, same keys, plus a `[learner]` table of
//! `LearnerConfig`), then flags.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use mneme_bus::{
    BUS_VERSION, GenerateReply, GenerateRequest, MarkerFrame, PoseFrame, QueryReply, QueryRequest, ServiceNames,
    StatusReply, control, generate_status, query, query_status, reject, root_mode,
};
use mneme_kinematics::nalgebra::Point3;
use mneme_kinematics::{IkConfig, IkSolver, MarkerSet, Model, Pose};
use mneme_learner::{Learner, LearnerConfig, LearnerEvent, Memory, PosePipeline, WalkMode};
use mneme_mcap::SnapshotStore;
use serde::Deserialize;

/// What happens when the learner falls behind and the queue is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ValueEnum)]
#[serde(rename_all = "kebab-case")]
enum Policy {
    /// Drop the oldest queued frame (ingest never waits).
    DropOldest,
    /// Drop the incoming frame (ingest never waits).
    DropNewest,
    /// Wait for room (back-pressure up to the publishers).
    Block,
}

/// Daemon settings (TOML keys = these field names).
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct Settings {
    /// Service prefix.
    prefix: String,
    /// Snapshot directory.
    memory_dir: PathBuf,
    /// Frame rate of the poses (Hz), for an empty memory.
    rate: f64,
    /// Seconds between periodic snapshots (0: only on request and at shutdown).
    snapshot_every: f64,
    /// Snapshots kept.
    keep_snapshots: usize,
    /// Queue capacity (frames).
    queue: usize,
    /// Queue policy.
    policy: Policy,
    /// A pause longer than this (s) closes the open segment.
    gap: f64,
    /// Seconds between status log lines (0: none).
    status_every: f64,
    /// Longest sleep of the ingest loop between polls of the input services (µs): the bound on
    /// the latency it adds to a frame, traded against the CPU the polling costs.
    poll_us: u64,
    /// The ingest loop busy-polls from this long (µs) before the next frame is due (by the
    /// stream's schedule: see `SpinWindow`) until this long after it, instead of sleeping on the wake-up
    /// event, whose wake-up takes 40-400 µs on a virtual machine; 0 never spins. A stream at 1 kHz
    /// keeps one core spinning, one at 240 Hz about a third of one; a paused stream none.
    spin_us: u64,
    /// Nice value of the learner and generator threads (0-19): higher lets the ingest thread and
    /// the rig's publisher take the CPU from them at once when both cores are busy.
    learner_nice: i32,
    /// Real-time priority of the ingest thread (`SCHED_FIFO`, 1-99; 0: normal scheduling). No
    /// thread of normal priority (the learner, the rig's publisher, other programs) then takes its
    /// core while it waits for a frame; on the test VM this took the 240 Hz marker p99 from 33 µs to
    /// 12-18 µs. Needs `CAP_SYS_NICE` or an `RLIMIT_RTPRIO` of at least this; without, ingest runs
    /// at normal priority (logged). The thread drops to normal priority while it is busy most of
    /// the time (a 1 kHz stream, which it spins for throughout): see `RealtimeGuard`.
    ingest_rt_priority: i32,
    /// Learner parameters for an empty memory (`rate` is taken from above).
    learner: LearnerConfig,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            prefix: "mneme".into(),
            memory_dir: PathBuf::from("mneme-memory"),
            rate: 60.0,
            snapshot_every: 60.0,
            keep_snapshots: 5,
            queue: 8192,
            policy: Policy::DropOldest,
            gap: 0.5,
            status_every: 10.0,
            poll_us: 200,
            spin_us: 1000,
            learner_nice: 10,
            ingest_rt_priority: 10,
            learner: LearnerConfig::default(),
        }
    }
}

/// Learns motion primitives on-line from poses on iceoryx2.
#[derive(Parser, Debug)]
#[command(name = "mnemed", version, about)]
struct Args {
    /// TOML settings (keys: prefix, memory_dir, rate, snapshot_every, keep_snapshots, queue, policy,
    /// gap, status_every, poll_us, spin_us, learner_nice, ingest_rt_priority, and a [learner] table).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Service prefix.
    #[arg(long)]
    prefix: Option<String>,
    /// Snapshot directory.
    #[arg(long)]
    memory_dir: Option<PathBuf>,
    /// Pose rate (Hz) for an empty memory.
    #[arg(long)]
    rate: Option<f64>,
    /// Seconds between snapshots.
    #[arg(long)]
    snapshot_every: Option<f64>,
    /// Queue capacity.
    #[arg(long)]
    queue: Option<usize>,
    /// Queue policy.
    #[arg(long, value_enum)]
    policy: Option<Policy>,
    /// Gap (s) that closes the open segment.
    #[arg(long)]
    gap: Option<f64>,
    /// Seconds between status log lines (0: none).
    #[arg(long)]
    status_every: Option<f64>,
    /// Longest sleep between polls of the input services (µs).
    #[arg(long)]
    poll_us: Option<u64>,
    /// Busy-poll from this long before the next frame is due until this long after (µs; 0: never).
    #[arg(long)]
    spin_us: Option<u64>,
    /// Real-time (SCHED_FIFO) priority of the ingest thread, 1-99 (0: normal scheduling).
    #[arg(long)]
    ingest_rt_priority: Option<i32>,
    /// Log filter.
    #[arg(long, default_value = "info", env = "MNEME_LOG")]
    log: String,
}

#[derive(Default)]
struct Counters {
    received: AtomicU64,
    queued: AtomicU64,
    learned: AtomicU64,
    dropped: AtomicU64,
    rejected: [AtomicU64; reject::COUNT],
    gaps: AtomicU64,
    long_gaps: AtomicU64,
    segments: AtomicU64,
    primitives: AtomicU64,
    edges: AtomicU64,
    snapshots: AtomicU64,
    last_snapshot: AtomicU64,
}

// Frames are kept inline (not boxed) so that the preallocated queue never allocates per frame.
#[allow(clippy::large_enum_variant)]
enum Item {
    Frame(PoseFrame),
    /// Markers, solved to a pose by on-line IK in the learner thread.
    Markers(MarkerFrame),
    /// A long gap: close the open segment.
    Break,
}

/// Bounded queue between ingest and learning; allocates only at construction.
struct FrameQueue {
    items: Mutex<VecDeque<Item>>,
    ready: Condvar,
    room: Condvar,
    capacity: usize,
    closed: AtomicBool,
}

impl FrameQueue {
    fn new(capacity: usize) -> Self {
        Self {
            items: Mutex::new(VecDeque::with_capacity(capacity.max(1))),
            ready: Condvar::new(),
            room: Condvar::new(),
            capacity: capacity.max(1),
            closed: AtomicBool::new(false),
        }
    }

    /// Queues `item`; returns how many frames the policy dropped (0 or 1).
    fn push(&self, item: Item, policy: Policy) -> u64 {
        let mut q = self.items.lock().unwrap_or_else(|p| p.into_inner());
        let mut dropped = 0;
        if q.len() >= self.capacity {
            match policy {
                Policy::DropOldest => {
                    // The oldest frame, never a queued segment break.
                    let oldest = q.iter().position(|it| !matches!(it, Item::Break)).unwrap_or(0);
                    q.remove(oldest);
                    dropped = 1;
                }
                Policy::DropNewest => return 1,
                Policy::Block => {
                    while q.len() >= self.capacity && !self.closed.load(Ordering::Relaxed) {
                        q = self
                            .room
                            .wait_timeout(q, Duration::from_millis(10))
                            .map(|r| r.0)
                            .unwrap_or_else(|p| p.into_inner().0);
                    }
                }
            }
        }
        q.push_back(item);
        self.ready.notify_one();
        dropped
    }

    fn pop(&self, timeout: Duration) -> Option<Item> {
        let mut q = self.items.lock().unwrap_or_else(|p| p.into_inner());
        if q.is_empty() {
            q = self.ready.wait_timeout(q, timeout).map(|r| r.0).unwrap_or_else(|p| p.into_inner().0);
        }
        let item = q.pop_front();
        if item.is_some() {
            self.room.notify_one();
        }
        item
    }

    fn len(&self) -> usize {
        self.items.lock().map(|q| q.len()).unwrap_or(0)
    }
}

fn settings(args: &Args) -> Result<Settings> {
    let mut s = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?
        }
        None => Settings::default(),
    };
    if let Some(v) = &args.prefix {
        s.prefix = v.clone();
    }
    if let Some(v) = &args.memory_dir {
        s.memory_dir = v.clone();
    }
    if let Some(v) = args.rate {
        s.rate = v;
    }
    if let Some(v) = args.snapshot_every {
        s.snapshot_every = v;
    }
    if let Some(v) = args.queue {
        s.queue = v;
    }
    if let Some(v) = args.policy {
        s.policy = v;
    }
    if let Some(v) = args.gap {
        s.gap = v;
    }
    if let Some(v) = args.status_every {
        s.status_every = v;
    }
    if let Some(v) = args.poll_us {
        s.poll_us = v;
    }
    if let Some(v) = args.spin_us {
        s.spin_us = v;
    }
    if let Some(v) = args.ingest_rt_priority {
        s.ingest_rt_priority = v;
    }
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if !positive(s.rate)
        || !positive(s.gap)
        || s.queue == 0
        || s.poll_us == 0
        || s.poll_us > 100_000
        || s.spin_us > 100_000
        || !(0..=19).contains(&s.learner_nice)
        || !(0..=99).contains(&s.ingest_rt_priority)
    {
        bail!(
            "settings: rate and gap must be positive, the queue non-empty, poll_us in 1..=100000, spin_us in 0..=100000, learner_nice in 0..=19 and ingest_rt_priority in 0..=99"
        );
    }
    Ok(s)
}

/// Lowers the calling thread's priority to `nice` (Linux: per thread); a failure is logged only.
fn lower_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: setpriority reads no memory of ours; `0` names the calling thread.
        let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) };
        if r != 0 {
            tracing::warn!("could not set nice {nice}: {}", std::io::Error::last_os_error());
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = nice;
}

/// Keeps the ingest thread at real-time priority while it leaves its core idle most of the time,
/// and at normal priority while it does not. A `SCHED_FIFO` thread that never blocks is stopped by
/// the kernel's real-time throttling (by default for 50 ms of every second, once it has run 950
/// ms): at 1 kHz, where the loop spins throughout, that stalled ingest for 50 ms each second (p99
/// 29 ms in a trial). So the loop's busy fraction is measured over periods of [`Self::PERIOD`]:
/// above [`Self::HIGH`] the thread drops to normal priority, after a period below [`Self::LOW`] it
/// takes real-time priority again. A loop that turns busy stays at real-time priority for at most
/// one more period.
struct RealtimeGuard {
    /// `SCHED_FIFO` priority; 0 when off or refused.
    priority: i32,
    /// Whether the thread runs at real-time priority now.
    realtime: bool,
    period_start: Instant,
    /// Time the loop slept (waited, not spinning) in the current period.
    slept: Duration,
    /// Time spent at real-time priority, for the final log line.
    realtime_total: Duration,
}

impl RealtimeGuard {
    const PERIOD: Duration = Duration::from_millis(100);
    const HIGH: f64 = 0.6;
    const LOW: f64 = 0.4;

    /// A guard that starts at real-time priority `priority` (0: never).
    fn new(priority: i32, now: Instant) -> Self {
        Self {
            priority,
            realtime: priority > 0,
            period_start: now,
            slept: Duration::ZERO,
            realtime_total: Duration::ZERO,
        }
    }

    /// The loop slept for `d`.
    fn slept(&mut self, d: Duration) {
        self.slept += d;
    }

    /// Closes the period if it is over: `Some(true)` to take real-time priority, `Some(false)` to
    /// drop it, `None` to stay as is.
    fn tick(&mut self, now: Instant) -> Option<bool> {
        let elapsed = now.saturating_duration_since(self.period_start);
        if self.priority == 0 || elapsed < Self::PERIOD {
            return None;
        }
        let busy = 1.0 - (self.slept.as_secs_f64() / elapsed.as_secs_f64()).min(1.0);
        if self.realtime {
            self.realtime_total += elapsed;
        }
        self.period_start = now;
        self.slept = Duration::ZERO;
        let want = if self.realtime { busy <= Self::HIGH } else { busy < Self::LOW };
        (want != self.realtime).then(|| {
            self.realtime = want;
            want
        })
    }

    /// Real-time priority was refused: stay at normal priority from now on.
    fn disable(&mut self) {
        self.priority = 0;
        self.realtime = false;
    }
}

/// Puts the calling thread under `SCHED_FIFO` at `priority` (threads it starts later get normal
/// scheduling), or back under normal scheduling when `priority` is 0.
fn set_realtime(priority: i32) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        let policy = if priority > 0 { libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK } else { libc::SCHED_OTHER };
        let param = libc::sched_param { sched_priority: priority };
        // SAFETY: `param` is a valid sched_param that outlives the call; `0` names the calling thread.
        if unsafe { libc::sched_setscheduler(0, policy, &param) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        Err(std::io::Error::new(std::io::ErrorKind::Unsupported, "real-time priority is implemented for Linux only"))
    }
}

/// When the ingest loop busy-polls rather than sleeps: from `width` before the next frame is due
/// until `width` after, or until [`SpinWindow::LATE_FRAMES`] intervals after (at most
/// [`SpinWindow::LATE_SPIN`]) when that is longer. Waking a sleeping thread costs tens to hundreds
/// of microseconds on a virtual machine; a spinning one sees a frame within a few. A frame that is
/// late (a publisher that lost its core) mostly arrives soon after, so the loop keeps spinning for
/// it; a stream that pauses longer lets the loop sleep.
///
/// The due time follows the stream's schedule, not the last arrival: frames leave the rig on a
/// regular clock and reach us with a delay of zero or more, so the schedule's phase is the lower
/// envelope of the arrivals (counted in sequence numbers). One frame found late (a publisher or
/// the ingest thread that lost its core for a moment) then does not shift the window for the next.
struct SpinWindow {
    width: Duration,
    /// The last arrival and its sequence number (for the interval between arrivals).
    last: Option<(Instant, u64)>,
    /// Exponential mean of the interval between consecutive frames (ns); pauses over a second are
    /// left out.
    interval_ns: f64,
    /// Where the schedule puts the frame with this sequence number: the phase.
    anchor: Option<(Instant, u64)>,
}

/// What the ingest loop does until the next frame.
#[derive(Debug, PartialEq)]
enum IngestWait {
    /// Busy-poll until this instant.
    Spin(Instant),
    /// `Some`: sleep this long, until the spin window opens (the loop caps it at the poll
    /// period); `None`: no frame is due, wait on the wake-up event.
    Sleep(Option<Duration>),
}

impl SpinWindow {
    /// Sequence numbers further apart than this (or going back) start a new schedule: a publisher
    /// that restarted, or one whose numbering cannot be trusted.
    const MAX_STEP: u64 = 1024;
    /// A frame is waited for spinning until this many intervals after it was due...
    const LATE_FRAMES: u32 = 4;
    /// ...but no longer than this after it was due (unless the window is wider).
    const LATE_SPIN: Duration = Duration::from_millis(4);

    fn new(width: Duration) -> Self {
        Self { width, last: None, interval_ns: 0.0, anchor: None }
    }

    /// A frame with `sequence` arrived at `now`.
    fn arrived(&mut self, now: Instant, sequence: u64) {
        let step = |from: u64| sequence.checked_sub(from).filter(|d| (1..=Self::MAX_STEP).contains(d));
        let mut paused = true;
        if let Some((last, last_sequence)) = self.last
            && let Some(frames) = step(last_sequence)
        {
            let gap = now.saturating_duration_since(last).as_nanos() as f64;
            if gap < 1e9 {
                paused = false;
                let per_frame = gap / frames as f64;
                // The first interval seeds the mean, so that a regular stream is caught from its
                // third frame on.
                self.interval_ns = if self.interval_ns == 0.0 {
                    per_frame
                } else {
                    self.interval_ns + (per_frame - self.interval_ns) / 16.0
                };
            }
        }
        self.last = Some((now, sequence));
        self.anchor = match self.anchor {
            Some((anchor, anchor_sequence)) if !paused && self.interval_ns > 0.0 => match step(anchor_sequence) {
                Some(frames) => {
                    let due = anchor + Duration::from_nanos((self.interval_ns * frames as f64) as u64);
                    // Earlier than the schedule said: the phase was late, take this arrival. Later:
                    // mostly delay, so the phase follows by a sixteenth (a clock that drifts).
                    let phase = if now <= due { now } else { due + (now - due) / 16 };
                    Some((phase, sequence))
                }
                None => Some((now, sequence)),
            },
            _ => Some((now, sequence)),
        };
    }

    /// What to do at `now`.
    fn plan(&self, now: Instant) -> IngestWait {
        let Some((anchor, _)) = self.anchor.filter(|_| !self.width.is_zero() && self.interval_ns > 0.0) else {
            return IngestWait::Sleep(None);
        };
        let interval = Duration::from_nanos(self.interval_ns as u64);
        let due = anchor + interval;
        let open = due.checked_sub(self.width).unwrap_or(due);
        let close = due + self.width.max((interval * Self::LATE_FRAMES).min(Self::LATE_SPIN));
        if now >= close {
            IngestWait::Sleep(None)
        } else if now >= open {
            IngestWait::Spin(close)
        } else {
            IngestWait::Sleep(Some(open - now))
        }
    }
}

/// Publish-to-ingest latencies in 1/8-octave buckets (≤ 12.5 % resolution) from 1 ns to 2⁶⁴ ns;
/// recording allocates nothing.
struct LatencyHistogram {
    buckets: Vec<u64>,
    count: u64,
    max: u64,
}

impl LatencyHistogram {
    const SUB: u32 = 8;

    fn new() -> Self {
        Self { buckets: vec![0; (64 * Self::SUB) as usize], count: 0, max: 0 }
    }

    /// Values below 8 ns have a bucket each; above, each octave `[2^k, 2^(k+1))` has 8.
    fn bucket(ns: u64) -> usize {
        if ns < 8 {
            return ns as usize;
        }
        let octave = 63 - ns.leading_zeros(); // >= 3
        let fraction = (ns >> (octave - 3)) & 7;
        8 + ((octave - 3) * Self::SUB) as usize + fraction as usize
    }

    /// Upper edge of a bucket (ns).
    fn upper(bucket: usize) -> u64 {
        if bucket < 8 {
            return bucket as u64;
        }
        let (octave, fraction) = (3 + (bucket as u32 - 8) / Self::SUB, (bucket as u64 - 8) % Self::SUB as u64);
        let base = 1u128 << octave;
        (base + base / Self::SUB as u128 * (fraction as u128 + 1) - 1).min(u64::MAX as u128) as u64
    }

    fn record(&mut self, ns: u64) {
        self.buckets[Self::bucket(ns)] += 1;
        self.count += 1;
        self.max = self.max.max(ns);
    }

    /// The `q` quantile (0..=1), as the upper edge of its bucket (never above the maximum seen).
    fn quantile(&self, q: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (i, &n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Self::upper(i).min(self.max);
            }
        }
        self.max
    }
}

/// Takes the request waiting under `id` out of `pending` (requests answered by another thread).
fn take_pending<T>(pending: &mut Vec<(u64, T)>, id: u64) -> Option<T> {
    let i = pending.iter().position(|(p, _)| *p == id)?;
    Some(pending.swap_remove(i).1)
}

/// Nanoseconds since the Unix epoch.
fn wall_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Resident memory from /proc/self/status (`VmRSS`), 0 where that is not available.
fn rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024)
}

fn status(c: &Counters, queue: &FrameQueue, started: Instant, latency: &LatencyHistogram) -> StatusReply {
    let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
    let mut rejected = [0u64; 8];
    for (r, a) in rejected.iter_mut().zip(&c.rejected) {
        *r = g(a);
    }
    StatusReply {
        version: BUS_VERSION,
        reserved: 0,
        ok: 1,
        received: g(&c.received),
        queued: g(&c.queued),
        learned: g(&c.learned),
        dropped: g(&c.dropped),
        rejected,
        gaps: g(&c.gaps),
        long_gaps: g(&c.long_gaps),
        queue_len: queue.len() as u64,
        segments: g(&c.segments),
        primitives: g(&c.primitives),
        edges: g(&c.edges),
        snapshots: g(&c.snapshots),
        last_snapshot: g(&c.last_snapshot),
        uptime_s: started.elapsed().as_secs_f64(),
        latency_samples: latency.count,
        latency_p50_ns: latency.quantile(0.5),
        latency_p99_ns: latency.quantile(0.99),
        latency_p999_ns: latency.quantile(0.999),
        latency_max_ns: latency.max,
        rss_bytes: rss_bytes(),
    }
}

/// The learner thread: queue -> pose pipeline -> events and snapshots.
/// A request the learner thread answers from its memory, with its id at the ingest thread.
enum Job {
    /// Hand a copy of the memory to the generator.
    Generate(u64, GenerateRequest),
    /// Answer from the memory now (a small JSON document).
    Query(u64, QueryRequest),
}

/// The answer to a query, from the memory as it is.
fn answer(memory: &Memory, request: &QueryRequest) -> QueryReply {
    if request.version != BUS_VERSION {
        return QueryReply::with_text(
            query_status::BAD_REQUEST,
            &format!("version {} (expected {BUS_VERSION})", request.version),
        );
    }
    let doc = match request.kind {
        query::PRIMITIVE => match memory.primitive_summary(request.id) {
            Some(p) => serde_json::to_string(&p),
            None => return QueryReply::with_text(query_status::UNKNOWN_ID, &format!("no primitive {}", request.id)),
        },
        query::TREE => serde_json::to_string(&memory.tree_summary()),
        query::GRAPH => serde_json::to_string(&memory.graph_summary()),
        other => return QueryReply::with_text(query_status::BAD_REQUEST, &format!("unknown query kind {other}")),
    };
    match doc {
        Ok(text) => QueryReply::with_text(query_status::OK, &text),
        Err(e) => QueryReply::with_text(query_status::BAD_REQUEST, &e.to_string()),
    }
}

#[allow(clippy::too_many_arguments)]
fn learn(
    mut pipeline: PosePipeline,
    queue: Arc<FrameQueue>,
    counters: Arc<Counters>,
    snapshot_now: Arc<AtomicBool>,
    store: SnapshotStore,
    names: ServiceNames,
    every: f64,
    jobs: Receiver<Job>,
    generator: Sender<(u64, GenerateRequest, Box<Memory>)>,
    answers: Sender<(u64, Box<QueryReply>)>,
) -> Result<()> {
    let node = mneme_bus::node(false)?;
    let events_service = mneme_bus::event_service(&node, &names)?;
    let publisher = events_service.publisher_builder().create().map_err(mneme_bus::BusError::ipc)?;
    let model: Model = pipeline.model().clone();
    let mut pose = Pose::rest(&model);
    let markers = MarkerSet::from_collision_geometry(&model)?;
    let mut solver = IkSolver::new(&model, markers.clone(), IkConfig::default());
    let mut targets = vec![Point3::origin(); markers.len()];
    let mut valid = vec![false; markers.len()];
    let mut events: Vec<LearnerEvent> = Vec::with_capacity(64);
    let mut since_flush = 0u64;
    let mut last_save = Instant::now();
    let mut last_time_ns = 0u64;
    let save = |pipeline: &PosePipeline, counters: &Counters| -> Result<()> {
        let (seq, path) = store.save(pipeline.learner().memory())?;
        counters.snapshots.fetch_add(1, Ordering::Relaxed);
        counters.last_snapshot.store(seq, Ordering::Relaxed);
        tracing::info!("snapshot {seq} written to {}", path.display());
        Ok(())
    };
    loop {
        while let Ok(job) = jobs.try_recv() {
            match job {
                // A copy of the memory as it is now; the generator thread does the rest.
                Job::Generate(id, request) => {
                    let _ = generator.send((id, request, Box::new(pipeline.learner().memory().clone())));
                }
                Job::Query(id, request) => {
                    let _ = answers.send((id, Box::new(answer(pipeline.learner().memory(), &request))));
                }
            }
        }
        let item = queue.pop(Duration::from_millis(20));
        let epoch = pipeline.learner().memory().epochs;
        // The pose of a frame: as sent, or solved from the markers by on-line IK; with the
        // rejection reason a failure counts under.
        let framed = match item {
            Some(Item::Frame(f)) => {
                let posed = f.to_pose(&model, &mut pose).map_err(|e| e.to_string());
                Some((f.sequence, f.timestamp_ns, posed, reject::SIZE))
            }
            Some(Item::Markers(m)) if m.count as usize != markers.len() => {
                let wrong = Err(format!("{} markers, the marker set has {}", m.count, markers.len()));
                Some((m.sequence, m.timestamp_ns, wrong, reject::SIZE))
            }
            Some(Item::Markers(m)) => {
                for i in 0..markers.len() {
                    targets[i] = Point3::from(m.positions[i]);
                    valid[i] = m.valid[i] != 0;
                }
                let solved =
                    solver.solve(&model, &targets, Some(&valid), &mut pose).map(|_| ()).map_err(|e| e.to_string());
                Some((m.sequence, m.timestamp_ns, solved, reject::NON_FINITE))
            }
            Some(Item::Break) => {
                if since_flush > 0 {
                    pipeline.flush(&mut events)?;
                    publish(&publisher, &mut events, epoch, since_flush, last_time_ns, &counters, &pipeline);
                    since_flush = 0;
                    solver.reset();
                }
                None
            }
            None if queue.closed.load(Ordering::Relaxed) && queue.len() == 0 => break,
            None => None,
        };
        if let Some((sequence, time_ns, posed, reason)) = framed {
            let frame_index = since_flush;
            let pushed = posed
                .and_then(|()| pipeline.push(time_ns as f64 * 1e-9, &pose, &mut events).map_err(|e| e.to_string()));
            match pushed {
                Ok(()) => {
                    since_flush += 1;
                    last_time_ns = time_ns;
                    counters.learned.fetch_add(1, Ordering::Relaxed);
                }
                Err(e) => {
                    counters.rejected[reason].fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("frame {sequence} rejected by the learner: {e}");
                }
            }
            publish(&publisher, &mut events, epoch, frame_index, time_ns, &counters, &pipeline);
        }
        let due = every > 0.0 && last_save.elapsed().as_secs_f64() >= every;
        if due || snapshot_now.swap(false, Ordering::Relaxed) {
            save(&pipeline, &counters)?;
            last_save = Instant::now();
        }
    }
    if since_flush > 0 {
        let epoch = pipeline.learner().memory().epochs;
        pipeline.flush(&mut events)?;
        publish(&publisher, &mut events, epoch, since_flush, last_time_ns, &counters, &pipeline);
    }
    save(&pipeline, &counters)?;
    Ok(())
}

/// Generates the motion a request asks for from `memory`, performs it on the physics humanoid and
/// writes the playback MCAP under `dir`; every failure becomes a reply with a message.
fn generate(
    model: &Model,
    memory: &Memory,
    request: &GenerateRequest,
    dir: &std::path::Path,
    id: u64,
) -> GenerateReply {
    let mut reply = GenerateReply::default();
    let fail = |mut reply: GenerateReply, status: u32, message: String| {
        tracing::warn!("generate request {id}: {message}");
        reply.status = status;
        mneme_bus::set_text(&mut reply.message, &message);
        reply
    };
    let root = match request.root {
        root_mode::FIXED => mneme_playback::RootMode::Fixed,
        root_mode::KINEMATIC => mneme_playback::RootMode::Kinematic,
        root_mode::FREE => mneme_playback::RootMode::Free,
        other => return fail(reply, generate_status::BAD_REQUEST, format!("unknown root mode {other}")),
    };
    if request.version != BUS_VERSION || request.steps == 0 || request.steps > 1000 {
        let message =
            format!("version {} (expected {BUS_VERSION}), steps {} (1..=1000)", request.version, request.steps);
        return fail(reply, generate_status::BAD_REQUEST, message);
    }
    let start = if request.start == u64::MAX { memory.busiest_primitive() } else { Some(request.start) };
    let Some(start) = start else {
        return fail(reply, generate_status::NOTHING_LEARNED, "no transitions learned yet".into());
    };
    if !memory.graph.primitives().any(|p| p == start) {
        return fail(reply, generate_status::BAD_REQUEST, format!("unknown primitive {start}"));
    }
    let mode = if request.seed == u64::MAX { WalkMode::MostProbable } else { WalkMode::Sampled(request.seed) };
    let run = || -> Result<(mneme_learner::GeneratedMotion, mneme_playback::Reference, mneme_playback::PlaybackResult, f64, PathBuf)> {
        let motion = memory.generate_poses(model, start, request.steps as usize, mode, 0.3)?;
        let reference = mneme_playback::Reference::at_rate(model, motion.rate, motion.poses.clone())?;
        let config = mneme_playback::PlaybackConfig { root, ..Default::default() };
        let started = Instant::now();
        let result = mneme_playback::play(model, &reference, &config)?;
        let wall = started.elapsed().as_secs_f64();
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis()).unwrap_or(0);
        let path = dir.join(format!("generated-{stamp}-{id}.mcap"));
        let file = std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut w = mneme_mcap::McapWriter::new(std::io::BufWriter::new(file), mneme_mcap::WriterOptions::default())?;
        mneme_mcap::write_playback(&mut w, model, &reference, &result, Some(&motion.primitives), 60.0)?;
        w.finish()?.into_inner().map_err(|e| anyhow::anyhow!("flushing {}: {}", path.display(), e.error()))?;
        Ok((motion, reference, result, wall, path))
    };
    match run() {
        Ok((motion, reference, result, wall, path)) => {
            reply.status = generate_status::OK;
            reply.walk_len = motion.walk.len() as u32;
            for (slot, p) in reply.walk.iter_mut().zip(&motion.walk) {
                *slot = *p;
            }
            reply.steps = result.frames.len() as u64;
            reply.duration_s = reference.duration();
            reply.mean_rms = result.mean_rms;
            reply.root_rms = result.root_rms;
            reply.fell_at_s = result.fell_at.unwrap_or(-1.0);
            reply.realtime_factor = reference.duration() / wall.max(1e-9);
            mneme_bus::set_text(&mut reply.path, &path.display().to_string());
            tracing::info!(
                "generate request {id}: {} primitives, {:.1} s, mean joint RMS {:.4} rad, written to {}",
                motion.walk.len(),
                reference.duration(),
                result.mean_rms,
                path.display()
            );
            reply
        }
        Err(e) => fail(reply, generate_status::FAILED, format!("{e:#}")),
    }
}

fn publish(
    publisher: &mneme_bus::EventPublisher,
    events: &mut Vec<LearnerEvent>,
    epoch: u32,
    frame: u64,
    timestamp_ns: u64,
    counters: &Counters,
    pipeline: &PosePipeline,
) {
    if events.is_empty() {
        return;
    }
    for e in events.drain(..) {
        if matches!(e, LearnerEvent::SegmentClosed { .. }) {
            counters.segments.fetch_add(1, Ordering::Relaxed);
        }
        if let Err(err) = publisher.send_copy(mneme_bus::EventFrame::of(&e, epoch, frame, timestamp_ns)) {
            tracing::warn!("event not published: {err:?}");
        }
    }
    let memory = pipeline.learner().memory();
    counters.primitives.store(memory.tree.primitives().len() as u64, Ordering::Relaxed);
    counters.edges.store(memory.graph.edges().len() as u64, Ordering::Relaxed);
}

/// The order checks and queueing shared by pose and marker frames (one sequence and time line).
struct Ingest<'a> {
    queue: &'a FrameQueue,
    counters: &'a Counters,
    policy: Policy,
    gap_ns: u64,
    last_sequence: Option<u64>,
    last_time: Option<u64>,
}

impl Ingest<'_> {
    /// Counts a received frame; rejects it for `content` (a [`reject`] reason found in its payload)
    /// or for its sequence number or time; else counts missing sequence numbers, closes the segment
    /// after a long pause, and queues `item()` under the policy.
    fn admit(&mut self, content: Option<usize>, sequence: u64, time_ns: u64, item: impl FnOnce() -> Item) {
        let c = self.counters;
        c.received.fetch_add(1, Ordering::Relaxed);
        let reason = content
            .or_else(|| self.last_sequence.is_some_and(|s| sequence <= s).then_some(reject::DUPLICATE))
            .or_else(|| self.last_time.is_some_and(|t| time_ns <= t).then_some(reject::TIME_BACKWARDS));
        if let Some(r) = reason {
            c.rejected[r].fetch_add(1, Ordering::Relaxed);
            return;
        }
        if let Some(s) = self.last_sequence
            && sequence > s + 1
        {
            c.gaps.fetch_add(sequence - s - 1, Ordering::Relaxed);
        }
        if let Some(t) = self.last_time
            && time_ns - t > self.gap_ns
        {
            c.long_gaps.fetch_add(1, Ordering::Relaxed);
            self.queue.push(Item::Break, Policy::Block);
        }
        self.last_sequence = Some(sequence);
        self.last_time = Some(time_ns);
        let dropped = self.queue.push(item(), self.policy);
        c.dropped.fetch_add(dropped, Ordering::Relaxed);
        let refused = dropped > 0 && self.policy == Policy::DropNewest;
        c.queued.fetch_add(u64::from(!refused), Ordering::Relaxed);
    }
}

fn run(args: Args) -> Result<()> {
    let s = settings(&args)?;
    let started = Instant::now();
    let model = mneme_kinematics::bundled_humanoid()?;
    let spec = PosePipeline::spec(&model);
    let store = SnapshotStore::open(&s.memory_dir, s.keep_snapshots)?;
    let learner = match store.load_latest() {
        Ok(Some(loaded)) => {
            for r in &loaded.rejected {
                tracing::warn!("skipped snapshot {}: {}", r.path.display(), r.reason);
            }
            tracing::info!(
                "restored {} ({} primitives, {} frames learned)",
                loaded.path.display(),
                loaded.memory.tree.primitives().len(),
                loaded.memory.counters.frames
            );
            Learner::from_memory(loaded.memory)?
        }
        Ok(None) => {
            tracing::info!("no snapshot in {}: empty memory at {} Hz", s.memory_dir.display(), s.rate);
            Learner::new(spec.dim(), spec.names.clone(), LearnerConfig { rate: s.rate, ..s.learner.clone() })?
        }
        Err(e) => bail!(
            "{e}; refusing to start over a memory directory whose snapshots all fail (move them away to start empty)"
        ),
    };
    let pipeline = PosePipeline::new(model.clone(), learner)?;
    let names = ServiceNames::new(&s.prefix);
    let node = mneme_bus::node(true)?;
    // Shared memory of processes that died (kill -9, power loss) stays behind: remove it.
    let cleaned = node.try_cleanup_dead_nodes();
    if cleaned.cleanups + cleaned.failed_cleanups > 0 {
        tracing::info!("removed {} dead nodes ({} could not be removed)", cleaned.cleanups, cleaned.failed_cleanups);
    }
    let poses = mneme_bus::pose_service(&node, &names)?;
    let subscriber = mneme_bus::pose_subscriber(&poses)?;
    let wake = mneme_bus::wake_listener(&mneme_bus::wake_service(&node, &names)?)?;
    let marker_service = mneme_bus::marker_service(&node, &names)?;
    let marker_subscriber = marker_service
        .subscriber_builder()
        .buffer_size(mneme_bus::SUBSCRIBER_BUFFER)
        .create()
        .map_err(mneme_bus::BusError::ipc)?;
    let control = mneme_bus::control_service(&node, &names)?;
    let server = control.server_builder().create().map_err(mneme_bus::BusError::ipc)?;
    let generate_service = mneme_bus::generate_service(&node, &names)?;
    let generate_server = generate_service.server_builder().create().map_err(mneme_bus::BusError::ipc)?;
    let queue = Arc::new(FrameQueue::new(s.queue));
    let counters = Arc::new(Counters::default());
    let snapshot_now = Arc::new(AtomicBool::new(false));
    let query_service = mneme_bus::query_service(&node, &names)?;
    let query_server = query_service.server_builder().create().map_err(mneme_bus::BusError::ipc)?;
    let (job_tx, job_rx) = std::sync::mpsc::channel::<Job>();
    let (answer_tx, answer_rx) = std::sync::mpsc::channel::<(u64, Box<QueryReply>)>();
    let (memory_tx, memory_rx) = std::sync::mpsc::channel::<(u64, GenerateRequest, Box<Memory>)>();
    let (reply_tx, reply_rx) = std::sync::mpsc::channel::<(u64, GenerateReply)>();
    let learner_thread = {
        let (q, c, f, n, every, nice) =
            (queue.clone(), counters.clone(), snapshot_now.clone(), names.clone(), s.snapshot_every, s.learner_nice);
        std::thread::Builder::new().name("learner".into()).spawn(move || {
            lower_priority(nice);
            learn(pipeline, q, c, f, store, n, every, job_rx, memory_tx, answer_tx)
        })?
    };
    // The generator: one request at a time, each on its own copy of the memory.
    {
        let (model, dir) = (model.clone(), s.memory_dir.join("generated"));
        let nice = s.learner_nice;
        std::thread::Builder::new().name("generator".into()).spawn(move || {
            lower_priority(nice);
            for (id, request, memory) in memory_rx {
                let reply = generate(&model, &memory, &request, &dir, id);
                if reply_tx.send((id, reply)).is_err() {
                    break;
                }
            }
        })?;
    }
    let mut pending_generate = Vec::new();
    let mut pending_query = Vec::new();
    let mut next_job_id = 0u64;
    tracing::info!(
        "listening on {} (control {}, query {}, generate {}, events {})",
        names.poses,
        names.control,
        names.query,
        names.generate,
        names.events
    );
    let mut ingest = Ingest {
        queue: &queue,
        counters: &counters,
        policy: s.policy,
        gap_ns: (s.gap * 1e9) as u64,
        last_sequence: None,
        last_time: None,
    };
    let mut last_status = Instant::now();
    let mut latency = LatencyHistogram::new();
    // A frame stamped with a wall-clock time (within a minute of ours) measures the latency.
    let record_latency = |h: &mut LatencyHistogram, stamp: u64| {
        let now = wall_ns();
        if stamp <= now && now - stamp < 60_000_000_000 {
            h.record(now - stamp);
        }
    };
    let n_values = 7 + model.num_values;
    let poll = Duration::from_micros(s.poll_us);
    let mut signals_checked = Instant::now();
    let mut window = SpinWindow::new(Duration::from_micros(s.spin_us));
    // Frames found while spinning and after sleeping (logged at the end: how well the window fits).
    let (mut found_spinning, mut found_sleeping) = (0u64, 0u64);
    // Real-time priority from here on: every other thread has been started, at normal priority.
    let mut realtime = RealtimeGuard::new(s.ingest_rt_priority, Instant::now());
    if s.ingest_rt_priority > 0 {
        match set_realtime(s.ingest_rt_priority) {
            Ok(()) => tracing::info!("ingest at real-time priority {} (SCHED_FIFO)", s.ingest_rt_priority),
            Err(e) => {
                tracing::info!(
                    "ingest at normal priority: real-time priority {} refused ({e}; it needs CAP_SYS_NICE or RLIMIT_RTPRIO)",
                    s.ingest_rt_priority
                );
                realtime.disable();
            }
        }
    }
    loop {
        let now = Instant::now();
        if let Some(want) = realtime.tick(now) {
            let priority = if want { s.ingest_rt_priority } else { 0 };
            match set_realtime(priority) {
                Ok(()) => tracing::debug!("ingest at {} priority", if want { "real-time" } else { "normal" }),
                Err(e) => {
                    tracing::warn!("ingest priority {priority} refused ({e}); normal priority from now on");
                    let _ = set_realtime(0);
                    realtime.disable();
                }
            }
        }
        let plan = window.plan(now);
        let spinning = matches!(plan, IngestWait::Spin(_));
        match plan {
            IngestWait::Spin(until) => {
                while !(subscriber.has_samples().map_err(mneme_bus::BusError::ipc)?
                    || marker_subscriber.has_samples().map_err(mneme_bus::BusError::ipc)?)
                    && Instant::now() < until
                {
                    std::hint::spin_loop();
                }
            }
            // Until the spin window opens, polling meanwhile: a sleep ends on time (a high-resolution
            // timer), where the wake-up event's timeout would round up to a scheduler tick (4 ms).
            IngestWait::Sleep(Some(open)) => std::thread::sleep(open.min(poll)),
            // No frame due: until a publisher wakes us (`<prefix>/wake`) or, for publishers that do
            // not notify, a poll period (at least a tick) has passed; a signal is handled below.
            IngestWait::Sleep(None) => {
                if let Err(e) = wake.timed_wait(|_| {}, poll)
                    && e != mneme_bus::iceoryx2::port::listener::ListenerWaitError::InterruptSignal
                {
                    tracing::warn!("waiting for input failed ({e:?}); polling instead");
                    std::thread::sleep(poll);
                }
            }
        }
        if !spinning {
            realtime.slept(now.elapsed());
        }
        let before = counters.received.load(Ordering::Relaxed);
        while let Some(sample) = subscriber.receive().map_err(mneme_bus::BusError::ipc)? {
            let f: &PoseFrame = &sample;
            window.arrived(Instant::now(), f.sequence);
            record_latency(&mut latency, f.timestamp_ns);
            let content = if f.version != BUS_VERSION {
                Some(reject::VERSION)
            } else if f.len as usize != n_values {
                Some(reject::SIZE)
            } else if f.values[..n_values].iter().any(|v| !v.is_finite()) || f.values[3..7].iter().all(|v| *v == 0.0) {
                Some(reject::NON_FINITE)
            } else {
                None
            };
            ingest.admit(content, f.sequence, f.timestamp_ns, || Item::Frame(*f));
        }
        while let Some(sample) = marker_subscriber.receive().map_err(mneme_bus::BusError::ipc)? {
            let m: &MarkerFrame = &sample;
            window.arrived(Instant::now(), m.sequence);
            record_latency(&mut latency, m.timestamp_ns);
            let count = m.count as usize;
            let content = if m.version != BUS_VERSION {
                Some(reject::VERSION)
            } else if count > mneme_bus::MAX_MARKERS {
                Some(reject::SIZE)
            } else if (0..count).any(|i| m.valid[i] != 0 && m.positions[i].iter().any(|v| !v.is_finite())) {
                Some(reject::NON_FINITE)
            } else {
                None
            };
            ingest.admit(content, m.sequence, m.timestamp_ns, || Item::Markers(*m));
        }
        let found = counters.received.load(Ordering::Relaxed) - before;
        if spinning {
            found_spinning += found;
        } else {
            found_sleeping += found;
        }
        while let Some(request) = server.receive().map_err(mneme_bus::BusError::ipc)? {
            let kind = request.kind;
            if request.version == BUS_VERSION && kind == control::SNAPSHOT {
                snapshot_now.store(true, Ordering::Relaxed);
            }
            let mut reply = status(&counters, &queue, started, &latency);
            reply.ok =
                u32::from(request.version == BUS_VERSION && (kind == control::STATUS || kind == control::SNAPSHOT));
            if let Err(e) = request.send_copy(reply) {
                tracing::warn!("status reply not sent: {e:?}");
            }
        }
        while let Some(request) = generate_server.receive().map_err(mneme_bus::BusError::ipc)? {
            next_job_id += 1;
            if job_tx.send(Job::Generate(next_job_id, *request.payload())).is_ok() {
                pending_generate.push((next_job_id, request));
            }
        }
        while let Some(request) = query_server.receive().map_err(mneme_bus::BusError::ipc)? {
            next_job_id += 1;
            if job_tx.send(Job::Query(next_job_id, *request.payload())).is_ok() {
                pending_query.push((next_job_id, request));
            }
        }
        while let Ok((id, reply)) = answer_rx.try_recv() {
            if let Some(request) = take_pending(&mut pending_query, id)
                && let Err(e) = request.send_copy(*reply)
            {
                tracing::warn!("query reply not sent: {e:?}");
            }
        }
        while let Ok((id, reply)) = reply_rx.try_recv() {
            if let Some(request) = take_pending(&mut pending_generate, id)
                && let Err(e) = request.send_copy(reply)
            {
                tracing::warn!("generate reply not sent: {e:?}");
            }
        }
        if s.status_every > 0.0 && last_status.elapsed().as_secs_f64() >= s.status_every {
            let st = status(&counters, &queue, started, &latency);
            tracing::info!(
                "status: {} received, {} learned, {} dropped, {} rejected, {} segments, {} primitives, queue {}, latency p50 {} ns p99 {} ns, rss {:.1} MB",
                st.received,
                st.learned,
                st.dropped,
                st.rejected.iter().sum::<u64>(),
                st.segments,
                st.primitives,
                st.queue_len,
                st.latency_p50_ns,
                st.latency_p99_ns,
                st.rss_bytes as f64 / 1e6
            );
            last_status = Instant::now();
        }
        if learner_thread.is_finished() {
            break;
        }
        // Termination requests (SIGTERM, SIGINT), checked every 10 ms: the check sleeps for 0 s.
        if signals_checked.elapsed() >= Duration::from_millis(10) {
            if node.wait(Duration::ZERO).is_err() {
                break;
            }
            signals_checked = Instant::now();
        }
    }
    tracing::info!("stopping: learning what is queued, then a final snapshot");
    queue.closed.store(true, Ordering::Relaxed);
    match learner_thread.join() {
        Ok(r) => r?,
        Err(_) => bail!("the learner thread panicked"),
    }
    let st = status(&counters, &queue, started, &latency);
    tracing::info!("stopped: {} received, {} learned, {} snapshots", st.received, st.learned, st.snapshots);
    tracing::info!(
        "ingest: {found_spinning} frames found while spinning, {found_sleeping} after sleeping; {:.1} s at real-time priority",
        realtime.realtime_total.as_secs_f64()
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let filter = tracing_subscriber::EnvFilter::try_new(&args.log)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    match run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mnemed: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_load_from_toml_with_a_learner_table_and_reject_unknown_keys() {
        let s: Settings = toml::from_str(
            "prefix = \"lab\"\nrate = 120.0\npolicy = \"drop-newest\"\nqueue = 16\n[learner]\nconsolidate_every = 3\n[learner.tree]\nmin_cluster = 4\n",
        )
        .unwrap();
        assert_eq!((s.prefix.as_str(), s.rate, s.policy, s.queue), ("lab", 120.0, Policy::DropNewest, 16));
        assert_eq!(s.learner.consolidate_every, 3);
        assert_eq!(s.learner.tree.min_cluster, 4);
        assert_eq!(s.gap, Settings::default().gap, "absent keys keep their defaults");
        assert!(toml::from_str::<Settings>("prefx = \"typo\"\n").is_err());
        assert!(toml::from_str::<Settings>("[learner]\nconsolidate_evry = 3\n").is_err());
        // Flags override the file.
        let dir = std::env::temp_dir().join(format!("mnemed-settings-{}", std::process::id()));
        std::fs::write(&dir, "prefix = \"lab\"\nqueue = 16\n").unwrap();
        let args = Args::parse_from(["mnemed", "--config", dir.to_str().unwrap(), "--queue", "32"]);
        let s = settings(&args).unwrap();
        assert_eq!((s.prefix.as_str(), s.queue), ("lab", 32));
        std::fs::remove_file(&dir).unwrap();
        let bad = Args::parse_from(["mnemed", "--rate", "0"]);
        assert!(settings(&bad).is_err());
    }

    #[test]
    fn latency_histogram_quantiles_are_within_a_bucket() {
        let mut h = LatencyHistogram::new();
        assert_eq!(h.quantile(0.5), 0);
        for ns in 1..=10_000u64 {
            h.record(ns * 10);
        }
        for (q, exact) in [(0.5, 50_000.0), (0.99, 99_000.0), (0.999, 99_900.0)] {
            let got = h.quantile(q) as f64;
            assert!(got >= exact && got <= exact * 1.126, "q {q}: {got} vs {exact}");
        }
        assert_eq!(h.quantile(1.0), 100_000, "capped at the maximum");
        for ns in [1u64, 2, 3, 7, 8, 9, 1 << 40, u64::MAX] {
            let b = LatencyHistogram::bucket(ns);
            assert!(LatencyHistogram::upper(b) >= ns, "{ns} above its bucket's edge");
            assert!(b == 0 || LatencyHistogram::upper(b - 1) < ns, "{ns} belongs to a lower bucket");
        }
    }

    #[test]
    fn the_ingest_spins_around_the_next_frame_and_sleeps_otherwise() {
        let ms = Duration::from_millis;
        let us = Duration::from_micros;
        let width = us(500);
        let mut w = SpinWindow::new(width);
        let t0 = Instant::now();
        assert_eq!(w.plan(t0), IngestWait::Sleep(None), "nothing seen yet");
        // Frames every 4 ms: the first interval seeds the mean, which stays there.
        w.arrived(t0, 0);
        w.arrived(t0 + ms(4), 1);
        assert_eq!(w.interval_ns, 4e6);
        for k in 2..200 {
            w.arrived(t0 + ms(4 * k), k);
        }
        let last = t0 + ms(4 * 199);
        assert!((w.interval_ns - 4e6).abs() < 1e3, "{}", w.interval_ns);
        let due = last + Duration::from_nanos(w.interval_ns as u64);
        assert_eq!(w.plan(last + ms(1)), IngestWait::Sleep(Some(due - width - (last + ms(1)))));
        // Every 4 ms, four intervals are longer than the cap: a late frame is waited for 4 ms.
        let close = due + SpinWindow::LATE_SPIN;
        assert_eq!(w.plan(due - width), IngestWait::Spin(close));
        assert_eq!(w.plan(due), IngestWait::Spin(close));
        assert_eq!(w.plan(due + width), IngestWait::Spin(close), "a late frame: still spinning");
        assert_eq!(w.plan(close), IngestWait::Sleep(None), "a pause: back to the wake-up event");
        // A pause of minutes does not move the mean; a stream faster than the window spins throughout.
        w.arrived(last + ms(120_000), 200);
        assert!((w.interval_ns - 4e6).abs() < 1e3);
        let mut fast = SpinWindow::new(us(1000));
        for k in 0..100 {
            fast.arrived(t0 + ms(k), k);
        }
        assert!(matches!(fast.plan(t0 + ms(99)), IngestWait::Spin(_)));
        // At 1 kHz a frame is waited for four intervals: one found 3 ms late was spun for.
        assert_eq!(fast.plan(t0 + ms(102)), IngestWait::Spin(t0 + ms(104)));
        assert_eq!(fast.plan(t0 + ms(104)), IngestWait::Sleep(None));
        assert_eq!(SpinWindow::new(Duration::ZERO).plan(t0), IngestWait::Sleep(None));
        let mut never = SpinWindow::new(Duration::ZERO);
        never.arrived(t0, 0);
        assert_eq!(never.plan(t0), IngestWait::Sleep(None), "spin_us = 0 never spins");
    }

    #[test]
    fn the_ingest_thread_is_real_time_only_while_it_leaves_its_core_idle() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        // A 240 Hz stream: the loop sleeps about three quarters of each period.
        let mut g = RealtimeGuard::new(10, t0);
        assert!(g.realtime);
        g.slept(ms(50));
        assert_eq!(g.tick(t0 + ms(60)), None, "a period is not over before 100 ms");
        g.slept(ms(25));
        assert_eq!(g.tick(t0 + ms(100)), None, "25 % busy: stays real-time");
        // A 1 kHz stream: spinning throughout drops to normal priority after one period...
        assert_eq!(g.tick(t0 + ms(200)), Some(false), "busy throughout: normal priority");
        assert!(!g.realtime);
        // ...and stays there while it goes on, or is half busy (hysteresis).
        assert_eq!(g.tick(t0 + ms(300)), None);
        g.slept(ms(50));
        assert_eq!(g.tick(t0 + ms(400)), None, "50 % busy: not idle enough to go back");
        // The stream slows down: real-time again.
        g.slept(ms(70));
        assert_eq!(g.tick(t0 + ms(500)), Some(true));
        assert_eq!(g.realtime_total, ms(200), "real-time for the first two periods");
        // Just under the upper threshold stays; just over it drops.
        g.slept(ms(41));
        assert_eq!(g.tick(t0 + ms(600)), None, "59 % busy");
        g.slept(ms(39));
        assert_eq!(g.tick(t0 + ms(700)), Some(false), "61 % busy");
        // A clock that does not move, or sleep longer than the period, never yields NaN or a change.
        assert_eq!(g.tick(t0 + ms(700)), None);
        g.slept(ms(500));
        assert_eq!(g.tick(t0 + ms(800)), Some(true), "all asleep: idle");
        // Off, or refused: never real-time.
        let mut off = RealtimeGuard::new(0, t0);
        assert!(!off.realtime);
        off.slept(ms(100));
        assert_eq!(off.tick(t0 + ms(200)), None);
        g.disable();
        g.slept(ms(100));
        assert_eq!(g.tick(t0 + ms(1000)), None);
        assert!(!g.realtime);
    }

    #[test]
    fn the_spin_window_follows_the_schedule_not_the_last_late_arrival() {
        let ms = Duration::from_millis;
        let us = Duration::from_micros;
        let width = us(1000);
        let t0 = Instant::now();
        // 240 Hz-like: every 4 ms, with up to 150 µs of delay.
        let mut w = SpinWindow::new(width);
        let delay = |k: u64| us((k * 37) % 150);
        for k in 0..100 {
            w.arrived(t0 + ms(4 * k) + delay(k), k);
        }
        // Frame 100 is found 1.6 ms late (the ingest thread lost its core): frame 101 is still
        // expected on the schedule, at 404 ms, so it falls inside the window (a window after the
        // late arrival, 405.6 ± 1 ms, would open after it).
        w.arrived(t0 + ms(400) + us(1600), 100);
        let next = t0 + ms(404) + us(50);
        assert!(matches!(w.plan(next - us(10)), IngestWait::Spin(_)), "{:?}", w.plan(next - us(10)));
        assert!(matches!(w.plan(t0 + ms(402) + us(800)), IngestWait::Sleep(Some(_))));
        // An arrival earlier than the schedule moves the phase to it at once.
        w.arrived(t0 + ms(404) - us(300), 101);
        let (anchor, sequence) = w.anchor.unwrap();
        assert_eq!((anchor, sequence), (t0 + ms(404) - us(300), 101));
        // A frame two numbers on (one lost) is due two intervals on, not one.
        w.arrived(t0 + ms(412), 103);
        assert!(w.anchor.unwrap().0 <= t0 + ms(412) && w.anchor.unwrap().0 >= t0 + ms(412) - us(400));
        // A publisher that starts again at sequence 0 starts a new schedule.
        w.arrived(t0 + ms(413), 0);
        assert_eq!(w.anchor.unwrap(), (t0 + ms(413), 0));
        assert!((w.interval_ns - 4e6).abs() < 0.1e6, "{}", w.interval_ns);
        let due = t0 + ms(413) + Duration::from_nanos(w.interval_ns as u64);
        assert_eq!(w.plan(due), IngestWait::Spin(due + SpinWindow::LATE_SPIN));
    }

    #[test]
    fn the_queue_applies_its_policy() {
        let frame = || Item::Frame(PoseFrame::default());
        let q = FrameQueue::new(2);
        assert_eq!(q.push(frame(), Policy::DropOldest), 0);
        assert_eq!(q.push(frame(), Policy::DropOldest), 0);
        assert_eq!(q.push(frame(), Policy::DropOldest), 1);
        assert_eq!(q.len(), 2);
        assert_eq!(q.push(frame(), Policy::DropNewest), 1);
        assert_eq!(q.len(), 2);
        assert!(q.pop(Duration::from_millis(1)).is_some());
        assert!(q.pop(Duration::from_millis(1)).is_some());
        assert!(q.pop(Duration::from_millis(1)).is_none());
        // A queued break survives drop-oldest.
        q.push(Item::Break, Policy::DropOldest);
        q.push(frame(), Policy::DropOldest);
        q.push(frame(), Policy::DropOldest);
        assert!(matches!(q.pop(Duration::from_millis(1)), Some(Item::Break)));
    }
}
