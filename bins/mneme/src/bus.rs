//! `mneme publish` and `mneme status`: clients of a running `mnemed`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use clap::Args;
use mneme_bus::{PoseFrame, ServiceNames, control};

/// Arguments of `mneme publish`.
#[derive(Args, Debug)]
pub struct PublishArgs {
    /// Pose recording (MCAP).
    pub recording: PathBuf,
    /// Service prefix of the daemon.
    #[arg(long, default_value = "mneme")]
    pub prefix: String,
    /// Speed: a factor of the recorded rate (1.0 = real time), or `max` (as fast as the daemon
    /// takes them; no frame is lost).
    #[arg(long, default_value = "1.0")]
    pub speed: String,
    /// Start over at the end (a new stream each time, after a pause that closes the open segment).
    #[arg(long)]
    pub r#loop: bool,
    /// Subject id written into the frames.
    #[arg(long, default_value_t = 0)]
    pub subject: u32,
    /// Publish the poses' virtual markers (by forward kinematics) on `<prefix>/markers` instead of
    /// the poses: the daemon solves them back with on-line IK.
    #[arg(long)]
    pub markers: bool,
    /// Seconds to wait for a subscriber before giving up.
    #[arg(long, default_value_t = 10.0)]
    pub wait: f64,
    /// Stamp every frame with the wall-clock time of its sending (ns since the Unix epoch) instead
    /// of its recorded time, so that the daemon measures publish-to-ingest latency.
    #[arg(long)]
    pub stamp_now: bool,
}

/// Runs `mneme publish`.
pub fn publish(args: PublishArgs) -> Result<()> {
    let speed: Option<f64> = match args.speed.as_str() {
        "max" => None,
        s => match s.parse::<f64>() {
            Ok(v) if v > 0.0 && v.is_finite() => Some(v),
            _ => bail!("--speed takes a positive factor or `max`, got {s}"),
        },
    };
    let model = mneme_kinematics::bundled_humanoid()?;
    let rec = crate::replay::load_recording(&args.recording, &model)?;
    let node = mneme_bus::node(true)?;
    let names = ServiceNames::new(&args.prefix);
    let publisher = mneme_bus::InputPublisher::new(&node, &names)?;
    let set = mneme_kinematics::MarkerSet::from_collision_geometry(&model)?;
    let mut links = vec![mneme_kinematics::nalgebra::Isometry3::identity(); model.links.len()];
    let mut points = vec![mneme_kinematics::nalgebra::Point3::origin(); set.len()];
    let valid = vec![true; set.len()];
    let waited = Instant::now();
    let subscribers = || {
        if args.markers { publisher.marker_subscribers() } else { publisher.pose_subscribers() }
    };
    while subscribers() == 0 {
        if waited.elapsed().as_secs_f64() > args.wait {
            bail!(
                "no subscriber on {} after {} s (is mnemed running with --prefix {}?)",
                names.poses,
                args.wait,
                args.prefix
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    publisher.settle();
    let t0 = rec.times[0];
    let period = rec.times[rec.times.len() - 1] - t0 + 1.0;
    let mut sequence = 0u64;
    let mut pass = 0u64;
    let started = Instant::now();
    // A termination request (SIGINT, SIGTERM) stops at the next frame: the node's wait reports it.
    let mut stopped = false;
    // With --stamp-now the stamp is taken in shared memory right before the send (after the
    // markers' forward kinematics and the sample's loan and copy), so that it measures
    // publish-to-ingest latency only.
    let wall = || std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    'passes: loop {
        for (t, pose) in rec.times.iter().zip(&rec.poses) {
            let at = pass as f64 * period + (t - t0);
            let wait = match speed {
                Some(speed) => Duration::from_secs_f64(at / speed).saturating_sub(started.elapsed()),
                None => Duration::ZERO,
            };
            if (speed.is_some() || sequence.is_multiple_of(1024)) && node.wait(wait).is_err() {
                stopped = true;
                break 'passes;
            }
            let ns = mneme_mcap::nanos(at)?;
            if args.markers {
                model.forward_kinematics(pose, &mut links)?;
                set.positions(&links, &mut points)?;
                let xyz: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
                let frame = mneme_bus::MarkerFrame::new(sequence, ns, args.subject, &xyz, &valid)?;
                if args.stamp_now {
                    publisher.send_markers_stamped(frame, wall)?;
                } else {
                    publisher.send_markers(frame)?;
                }
            } else {
                let frame = PoseFrame::from_pose(sequence, ns, args.subject, pose)?;
                if args.stamp_now {
                    publisher.send_pose_stamped(frame, wall)?;
                } else {
                    publisher.send_pose(frame)?;
                }
            }
            sequence += 1;
        }
        pass += 1;
        if !args.r#loop {
            break;
        }
    }
    let secs = started.elapsed().as_secs_f64();
    let (what, topic) = if args.markers { ("marker frames", &names.markers) } else { ("poses", &names.poses) };
    println!(
        "published {sequence} {what} to {topic} in {secs:.2} s ({:.0} frames/s){}",
        sequence as f64 / secs.max(1e-9),
        if stopped { "; stopped by a signal" } else { "" }
    );
    Ok(())
}

/// Arguments of `mneme status`.
#[derive(Args, Debug)]
pub struct StatusArgs {
    /// Service prefix of the daemon.
    #[arg(long, default_value = "mneme")]
    pub prefix: String,
    /// Ask for a snapshot now as well.
    #[arg(long)]
    pub snapshot: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `mneme status`.
pub fn status(args: StatusArgs) -> Result<()> {
    let kind = if args.snapshot { control::SNAPSHOT } else { control::STATUS };
    let s = mneme_bus::request_status(&args.prefix, kind, Duration::from_secs(5))?;
    let r = s.rejected;
    if args.json {
        let doc = s.to_json();
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!(
            "up {:.1} s: {} received, {} learned, {} dropped, rejected {} (version {}, size {}, non-finite {}, time {}, duplicate {}), {} missing, queue {}; {} segments, {} primitives, {} transitions; {} snapshots (last {})",
            s.uptime_s,
            s.received,
            s.learned,
            s.dropped,
            r.iter().sum::<u64>(),
            r[0],
            r[1],
            r[2],
            r[3],
            r[4],
            s.gaps,
            s.queue_len,
            s.segments,
            s.primitives,
            s.edges,
            s.snapshots,
            s.last_snapshot
        );
    }
    Ok(())
}

/// What `mneme query` asks.
#[derive(clap::Subcommand, Debug)]
pub enum QueryWhat {
    /// One primitive (or tree node): its place in the tree, successors, predecessors, segments.
    Primitive {
        /// Its id (as `mneme learn` and the events report it).
        id: u64,
    },
    /// Every node of the clustering tree.
    Tree,
    /// The motion graph: primitives and transitions.
    Graph,
}

/// Arguments of `mneme query`.
#[derive(Args, Debug)]
pub struct QueryArgs {
    /// Service prefix of the daemon.
    #[arg(long, default_value = "mneme")]
    pub prefix: String,
    /// What to ask.
    #[command(subcommand)]
    pub what: QueryWhat,
}

/// Runs `mneme query`: prints the daemon's answer (JSON).
pub fn query(args: QueryArgs) -> Result<()> {
    use mneme_bus::{QueryRequest, query, query_status};
    let (kind, id) = match args.what {
        QueryWhat::Primitive { id } => (query::PRIMITIVE, id),
        QueryWhat::Tree => (query::TREE, 0),
        QueryWhat::Graph => (query::GRAPH, 0),
    };
    let request = QueryRequest { version: mneme_bus::BUS_VERSION, reserved: 0, kind, id };
    let reply = mneme_bus::request_query(&args.prefix, request, Duration::from_secs(10))?;
    let text = reply.text();
    match reply.status {
        query_status::OK => {
            let doc: serde_json::Value = serde_json::from_str(&text)?;
            println!("{}", serde_json::to_string_pretty(&doc)?);
            Ok(())
        }
        query_status::TRUNCATED => {
            println!("{text}");
            anyhow::bail!("the answer did not fit in {} bytes and was cut", mneme_bus::QUERY_BYTES)
        }
        _ => anyhow::bail!("{text}"),
    }
}

/// Arguments of `mneme generate`.
#[derive(Args, Debug)]
pub struct GenerateArgs {
    /// Service prefix of the daemon.
    #[arg(long, default_value = "mneme")]
    pub prefix: String,
    /// Primitives to generate.
    #[arg(long, default_value_t = 10)]
    pub steps: u32,
    /// Start primitive (default: the one with the most observed transitions out).
    #[arg(long)]
    pub start: Option<u64>,
    /// Sample the walk with this seed (default: most probable transitions).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Root mode of the physics playback: fixed, kinematic or free.
    #[arg(long, default_value = "kinematic")]
    pub root: String,
    /// Seconds to wait for the reply.
    #[arg(long, default_value_t = 120.0)]
    pub timeout: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `mneme generate`: asks a running mnemed to generate motion from its current memory and
/// perform it on the physics humanoid; prints the walk, the tracking and where the MCAP is.
pub fn generate(args: GenerateArgs) -> Result<()> {
    use mneme_bus::{GenerateRequest, generate_status, root_mode};
    let root = match args.root.as_str() {
        "fixed" => root_mode::FIXED,
        "kinematic" => root_mode::KINEMATIC,
        "free" => root_mode::FREE,
        other => anyhow::bail!("unknown root mode '{other}' (fixed, kinematic, free)"),
    };
    let request = GenerateRequest {
        steps: args.steps,
        start: args.start.unwrap_or(u64::MAX),
        seed: args.seed.unwrap_or(u64::MAX),
        root,
        ..Default::default()
    };
    let r = mneme_bus::request_generate(&args.prefix, request, Duration::from_secs_f64(args.timeout.max(0.1)))?;
    let walk: Vec<u64> = r.walk[..(r.walk_len as usize).min(mneme_bus::MAX_WALK)].to_vec();
    let (path, message) = (mneme_bus::text(&r.path), mneme_bus::text(&r.message));
    if args.json {
        let doc = serde_json::json!({
            "status": r.status, "walk": walk, "walk_len": r.walk_len, "steps": r.steps, "duration_s": r.duration_s,
            "mean_rms": r.mean_rms, "root_rms": r.root_rms,
            "fell_at_s": if r.fell_at_s >= 0.0 { Some(r.fell_at_s) } else { None },
            "realtime_factor": r.realtime_factor, "path": path, "message": message,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    }
    if r.status != generate_status::OK {
        anyhow::bail!("the daemon could not generate: {message}");
    }
    if !args.json {
        let ids: Vec<String> = walk.iter().map(|p| p.to_string()).collect();
        println!("walk ({} primitives): {}", r.walk_len, ids.join(" -> "));
        println!(
            "played {:.2} s ({} steps, {:.1}x real time): mean joint rms {:.4} rad, root rms {:.4} m, {}",
            r.duration_s,
            r.steps,
            r.realtime_factor,
            r.mean_rms,
            r.root_rms,
            if r.fell_at_s >= 0.0 { format!("fell at {:.2} s", r.fell_at_s) } else { "no fall".into() }
        );
        println!("wrote {path}");
    }
    Ok(())
}

/// Arguments of `mneme watch`.
#[derive(Args, Debug)]
pub struct WatchArgs {
    /// Service prefix of the daemon.
    #[arg(long, default_value = "mneme")]
    pub prefix: String,
    /// Stop after this many events (0: until interrupted).
    #[arg(long, default_value_t = 0)]
    pub count: u64,
    /// Stop after this many seconds (0: until interrupted).
    #[arg(long, default_value_t = 0.0)]
    pub seconds: f64,
}

fn describe(e: &mneme_bus::EventFrame) -> String {
    use mneme_bus::event_kind as k;
    let p = |v: i64| if v < 0 { "-".to_string() } else { v.to_string() };
    match e.kind {
        k::SEGMENT_CLOSED => format!("segment frames {}-{} -> primitive {}", e.a, e.b, p(e.primitive)),
        k::PRIMITIVE_RECOGNIZED => format!("recognised primitive {} (distance {:.3})", e.primitive, e.value),
        k::PRIMITIVE_CREATED => format!("new primitive {} under {}", e.primitive, e.a),
        k::NODE_SPLIT => format!("node {} split: child {}", e.primitive, e.a),
        k::NODE_MERGED => format!("{} nodes merged into {}", e.a, e.primitive),
        k::TRANSITION => format!("transition {} -> {}", e.primitive, e.a),
        k::EARLY_RECOGNITION => {
            format!("after {} frames: primitive {} ({:.0} %), next {}", e.a, p(e.primitive), 100.0 * e.value, p(e.b))
        }
        other => format!("unknown event kind {other}"),
    }
}

/// Runs `mneme watch`: prints the daemon's events as they happen.
pub fn watch(args: WatchArgs) -> Result<()> {
    let node = mneme_bus::node(true)?;
    let names = ServiceNames::new(&args.prefix);
    let service = mneme_bus::event_service(&node, &names)?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(mneme_bus::SUBSCRIBER_BUFFER)
        .create()
        .map_err(mneme_bus::BusError::ipc)?;
    // On stderr, once subscribed: events published from now on will be shown.
    eprintln!("watching {}", names.events);
    let started = Instant::now();
    let mut seen = 0u64;
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    while node.wait(Duration::from_millis(1)).is_ok() {
        while let Some(sample) = subscriber.receive().map_err(mneme_bus::BusError::ipc)? {
            let e: &mneme_bus::EventFrame = &sample;
            writeln!(
                out,
                "{:>10.3} s  epoch {} frame {:>6}  {}",
                e.timestamp_ns as f64 * 1e-9,
                e.epoch,
                e.frame,
                describe(e)
            )?;
            out.flush()?;
            seen += 1;
            if args.count > 0 && seen >= args.count {
                return Ok(());
            }
        }
        if args.seconds > 0.0 && started.elapsed().as_secs_f64() >= args.seconds {
            break;
        }
    }
    Ok(())
}
