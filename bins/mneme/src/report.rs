//! `mneme report`: one self-contained HTML page (inline SVG, no scripts, no network) from a replay
//! result: the segmentation timeline against ground truth, the primitive tree, the motion graph
//! and each primitive's joint trajectories (mean and spread over its exemplars).

use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use mneme_eval::{Detection, cluster_scores, count_boundaries};
use mneme_learner::Memory;
use mneme_mcap::messages::{GroundTruthSegment, SegmentMessage};
use mneme_mcap::{GroundTruth, decode_snapshot, primitive_color, read_mcap, topics};

/// Arguments of `mneme report`.
#[derive(Args, Debug)]
pub struct ReportArgs {
    /// A replay result (from `mneme replay`).
    pub result: PathBuf,
    /// Output HTML file.
    #[arg(long)]
    pub out: PathBuf,
    /// Channels plotted per primitive (those that vary most).
    #[arg(long, default_value_t = 4)]
    pub channels: usize,
}

/// What the page shows.
pub(crate) struct ReportData {
    pub title: String,
    pub rate: f64,
    pub frames: usize,
    pub memory: Memory,
    /// Last epoch's segments (start, end, primitive).
    pub segments: Vec<(usize, usize, Option<u64>)>,
    /// Detected boundaries (frame, decided_at) of the last epoch.
    pub detections: Vec<Detection>,
    pub truth: Option<GroundTruth>,
    pub channels_per_primitive: usize,
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn rgb(c: [f64; 3]) -> String {
    format!("rgb({},{},{})", (c[0] * 255.0) as u8, (c[1] * 255.0) as u8, (c[2] * 255.0) as u8)
}

fn label_color(k: usize) -> String {
    // A second palette (pastel-dark) so that truth and learned colours are not confused.
    const P: [&str; 12] = [
        "#8dd3c7", "#fdb462", "#bebada", "#fb8072", "#80b1d3", "#b3de69", "#fccde5", "#bc80bd", "#ccebc5", "#ffed6f",
        "#d9d9d9", "#9ecae1",
    ];
    P[k % P.len()].to_string()
}

fn timeline(d: &ReportData) -> String {
    let (w, left, row) = (1000.0, 110.0, 34.0);
    let rows = if d.truth.is_some() { 2.0 } else { 1.0 };
    let h = 30.0 + rows * (row + 10.0) + 30.0;
    let span = d.frames.max(1) as f64;
    let x = |f: usize| left + (w - left - 10.0) * f as f64 / span;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg class="figure" id="timeline" viewBox="0 0 {w} {h}" width="100%" role="img"><title>segmentation timeline</title>"#
    );
    let mut y = 20.0;
    if let Some(GroundTruth { names, segments: segs }) = &d.truth {
        let _ = write!(s, r#"<text x="4" y="{}" class="lab">ground truth</text>"#, y + row * 0.6);
        for &(a, b, l) in segs {
            let name = names.get(l).map_or(String::new(), |n| esc(n));
            let _ = write!(
                s,
                r##"<rect class="truth" x="{:.1}" y="{y}" width="{:.1}" height="{row}" fill="{}" stroke="#fff"><title>{name}: frames {a}-{b}</title></rect>"##,
                x(a),
                (x(b) - x(a)).max(0.5),
                label_color(l)
            );
            if x(b) - x(a) > 40.0 {
                let _ = write!(s, r#"<text x="{:.1}" y="{:.1}" class="in">{name}</text>"#, x(a) + 3.0, y + row * 0.62);
            }
        }
        y += row + 10.0;
    }
    let _ = write!(s, r#"<text x="4" y="{}" class="lab">learned</text>"#, y + row * 0.6);
    for &(a, b, p) in &d.segments {
        let (fill, name) = match p {
            Some(p) => (rgb(primitive_color(p)), format!("primitive {p}")),
            None => ("#cccccc".to_string(), "unassigned".to_string()),
        };
        let _ = write!(
            s,
            r##"<rect class="learned" x="{:.1}" y="{y}" width="{:.1}" height="{row}" fill="{fill}" stroke="#fff"><title>{name}: frames {a}-{b}</title></rect>"##,
            x(a),
            (x(b) - x(a)).max(0.5)
        );
        if let Some(p) = p
            && x(b) - x(a) > 22.0
        {
            let _ = write!(s, r#"<text x="{:.1}" y="{:.1}" class="in w">{p}</text>"#, x(a) + 3.0, y + row * 0.62);
        }
    }
    y += row + 18.0;
    let seconds = span / d.rate;
    let step = [1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0]
        .into_iter()
        .find(|s| seconds / s <= 12.0)
        .unwrap_or(1200.0);
    let mut t = 0.0;
    while t <= seconds {
        let xx = x((t * d.rate) as usize);
        let _ = write!(
            s,
            r##"<line x1="{xx:.1}" x2="{xx:.1}" y1="{:.1}" y2="{:.1}" stroke="#555"/><text x="{xx:.1}" y="{:.1}" class="tick">{t} s</text>"##,
            y - 8.0,
            y - 3.0,
            y + 9.0
        );
        t += step;
    }
    s.push_str("</svg>");
    s
}

fn tree_figure(m: &Memory) -> String {
    let tree = &m.tree;
    // Tidy layout: leaves left to right, parents centred over their children.
    let mut xs: BTreeMap<u64, f64> = BTreeMap::new();
    let mut next_leaf = 0.0;
    fn place(tree: &mneme_tree::PrimitiveTree, id: u64, xs: &mut BTreeMap<u64, f64>, next: &mut f64) -> f64 {
        let node = &tree.nodes()[&id];
        let x = if node.children.is_empty() {
            *next += 1.0;
            *next - 1.0
        } else {
            let c: Vec<f64> = node.children.iter().map(|&c| place(tree, c, xs, next)).collect();
            (c[0] + c[c.len() - 1]) / 2.0
        };
        xs.insert(id, x);
        x
    }
    place(tree, mneme_tree::ROOT, &mut xs, &mut next_leaf);
    let depth = tree.nodes().values().map(|n| n.depth).max().unwrap_or(0) as f64;
    let (w, dy) = ((next_leaf.max(1.0) * 80.0).max(500.0), 80.0);
    let h = depth * dy + 70.0;
    let px = |x: f64| 28.0 + x * (w - 56.0) / (next_leaf - 1.0).max(1.0);
    let py = |d: usize| 24.0 + d as f64 * dy;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg class="figure" id="tree" viewBox="0 0 {w:.0} {h:.0}" width="100%" style="max-width:{w:.0}px" role="img"><title>primitive tree</title>"#
    );
    for n in tree.nodes().values() {
        if let Some(p) = n.parent {
            let _ = write!(
                s,
                r##"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#888"/>"##,
                px(xs[&p]),
                py(tree.nodes()[&p].depth),
                px(xs[&n.id]),
                py(n.depth)
            );
        }
    }
    for n in tree.nodes().values() {
        let (cx, cy) = (px(xs[&n.id]), py(n.depth));
        let below = tree.subtree_exemplars(n.id);
        let r = 7.0 + (below as f64).sqrt() * 1.6;
        let (fill, kind) = if n.id == mneme_tree::ROOT {
            ("#444".to_string(), "root")
        } else if tree.is_primitive(n.id) {
            (rgb(primitive_color(n.id)), "primitive")
        } else {
            ("#bbb".to_string(), "group")
        };
        let _ = write!(
            s,
            r##"<circle class="node" cx="{cx:.1}" cy="{cy:.1}" r="{r:.1}" fill="{fill}" stroke="#222"><title>{kind} {}: {} exemplars here, {below} below</title></circle><text x="{cx:.1}" y="{:.1}" class="nid">{}</text><text x="{cx:.1}" y="{:.1}" class="tick">{below}</text>"##,
            n.id,
            n.exemplars.len(),
            cy + 4.0,
            n.id,
            cy + r + 12.0
        );
    }
    s.push_str("</svg>");
    s
}

fn graph_figure(m: &Memory) -> String {
    let prims = m.tree.primitives();
    let n = prims.len().max(1) as f64;
    let (w, h, r) = (620.0, 520.0, 200.0);
    let pos: BTreeMap<u64, (f64, f64)> = prims
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            let a = std::f64::consts::TAU * i as f64 / n - std::f64::consts::FRAC_PI_2;
            (p, (w / 2.0 + r * a.cos(), h / 2.0 + r * a.sin()))
        })
        .collect();
    let mut s = String::new();
    let _ = write!(
        s,
        r##"<svg class="figure" id="graph" viewBox="0 0 {w} {h}" width="100%" style="max-width:{w}px" role="img"><title>motion graph</title><defs><marker id="arrow" viewBox="0 0 10 10" refX="9" refY="5" markerUnits="userSpaceOnUse" markerWidth="11" markerHeight="11" orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z" fill="#555"/></marker></defs>"##
    );
    for e in m.graph.edges() {
        let (Some(&(x1, y1)), Some(&(x2, y2))) = (pos.get(&e.from), pos.get(&e.to)) else { continue };
        let width = 0.8 + 5.0 * e.probability;
        if e.from == e.to {
            let _ = write!(
                s,
                r##"<path class="edge" d="M{x1:.1},{:.1} c -30,-45 30,-45 0,0" fill="none" stroke="#555" stroke-width="{width:.2}" marker-end="url(#arrow)"><title>{} -> {}: p = {:.2} ({} times)</title></path>"##,
                y1 - 16.0,
                e.from,
                e.to,
                e.probability,
                e.count
            );
            continue;
        }
        // Curved so that a -> b and b -> a do not overlap; stop at the node's rim.
        let (dx, dy) = (x2 - x1, y2 - y1);
        let len = (dx * dx + dy * dy).sqrt().max(1e-9);
        let (ux, uy) = (dx / len, dy / len);
        let (sx, sy, ex, ey) = (x1 + 18.0 * ux, y1 + 18.0 * uy, x2 - 20.0 * ux, y2 - 20.0 * uy);
        let (cx, cy) = ((sx + ex) / 2.0 - 0.18 * len * uy, (sy + ey) / 2.0 + 0.18 * len * ux);
        let _ = write!(
            s,
            r##"<path class="edge" d="M{sx:.1},{sy:.1} Q{cx:.1},{cy:.1} {ex:.1},{ey:.1}" fill="none" stroke="#555" stroke-opacity="0.8" stroke-width="{width:.2}" marker-end="url(#arrow)"><title>{} -> {}: p = {:.2} ({} times)</title></path><text x="{:.1}" y="{:.1}" class="tick">{:.2}</text>"##,
            e.from,
            e.to,
            e.probability,
            e.count,
            (sx + ex) / 4.0 + cx / 2.0,
            (sy + ey) / 4.0 + cy / 2.0,
            e.probability
        );
    }
    for (&p, &(x, y)) in &pos {
        let _ = write!(
            s,
            r##"<circle class="gnode" cx="{x:.1}" cy="{y:.1}" r="16" fill="{}" stroke="#222"><title>primitive {p}</title></circle><text x="{x:.1}" y="{:.1}" class="nid w">{p}</text>"##,
            rgb(primitive_color(p)),
            y + 4.0
        );
    }
    s.push_str("</svg>");
    s
}

/// Per channel, mean and standard deviation over a primitive's exemplars in normalised time.
struct Profile {
    mean: Vec<Vec<f64>>,
    sd: Vec<Vec<f64>>,
    exemplars: usize,
}

/// The [`Profile`] of `p` at `points` samples, in feature units.
fn primitive_profile(m: &Memory, p: u64, points: usize) -> Option<Profile> {
    let tree = &m.tree;
    let dim = m.dim;
    let ids = tree.subtree_exemplar_ids(p);
    let ex: Vec<_> = ids.iter().filter_map(|id| tree.exemplars().get(id)).filter(|e| e.len >= 2).collect();
    if ex.is_empty() {
        return None;
    }
    let std = m.calibration.as_ref().map(|c| &c.standardizer);
    let mut sum = vec![vec![0.0; points]; dim];
    let mut sq = vec![vec![0.0; points]; dim];
    for e in &ex {
        for k in 0..points {
            let u = k as f64 / (points - 1) as f64 * (e.len - 1) as f64;
            let (i, f) = (u.floor() as usize, u - u.floor());
            let j = (i + 1).min(e.len - 1);
            for c in 0..dim {
                let mut v = e.frames[i * dim + c] * (1.0 - f) + e.frames[j * dim + c] * f;
                if let Some(s) = std {
                    v = v * s.scale[c] + s.mean[c];
                }
                sum[c][k] += v;
                sq[c][k] += v * v;
            }
        }
    }
    let n = ex.len() as f64;
    let mean: Vec<Vec<f64>> = sum.iter().map(|r| r.iter().map(|v| v / n).collect()).collect();
    let sd: Vec<Vec<f64>> = sq
        .iter()
        .zip(&mean)
        .map(|(r, mu)| r.iter().zip(mu).map(|(q, m)| (q / n - m * m).max(0.0).sqrt()).collect())
        .collect();
    Some(Profile { mean, sd, exemplars: ex.len() })
}

fn trajectories(m: &Memory, per: usize) -> String {
    let mut s = String::from(r#"<div class="grid">"#);
    for p in m.tree.primitives() {
        let Some(Profile { mean, sd, exemplars: n }) = primitive_profile(m, p, 50) else { continue };
        // The channels whose mean moves most.
        // Joint channels only (root height and velocities have other units), unless there are none.
        let joints: Vec<usize> =
            (0..m.dim).filter(|&c| m.channels.get(c).is_some_and(|n| !n.starts_with("root"))).collect();
        let mut order: Vec<usize> = if joints.is_empty() { (0..m.dim).collect() } else { joints };
        let range = |c: usize| {
            let (lo, hi) = mean[c].iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            hi - lo
        };
        order.sort_by(|&a, &b| range(b).total_cmp(&range(a)));
        let chosen: Vec<usize> = order.into_iter().take(per).collect();
        let (w, h) = (300.0, 170.0);
        let lo = chosen.iter().flat_map(|&c| mean[c].iter().zip(&sd[c]).map(|(m, s)| m - s)).fold(f64::MAX, f64::min);
        let hi = chosen.iter().flat_map(|&c| mean[c].iter().zip(&sd[c]).map(|(m, s)| m + s)).fold(f64::MIN, f64::max);
        let span = (hi - lo).max(1e-9);
        let x = |k: usize| 8.0 + (w - 16.0) * k as f64 / 49.0;
        let y = |v: f64| 18.0 + (h - 44.0) * (1.0 - (v - lo) / span);
        let _ = write!(
            s,
            r#"<figure><svg class="figure traj" viewBox="0 0 {w} {h}" width="100%" role="img"><title>primitive {p} trajectories</title><text x="8" y="12" class="lab">primitive {p} ({n} exemplars)</text>"#
        );
        for (ci, &c) in chosen.iter().enumerate() {
            let color = label_color(ci * 3 + 4);
            let upper: Vec<String> = (0..50).map(|k| format!("{:.1},{:.1}", x(k), y(mean[c][k] + sd[c][k]))).collect();
            let lower: Vec<String> =
                (0..50).rev().map(|k| format!("{:.1},{:.1}", x(k), y(mean[c][k] - sd[c][k]))).collect();
            let line: Vec<String> = (0..50).map(|k| format!("{:.1},{:.1}", x(k), y(mean[c][k]))).collect();
            let name = m.channels.get(c).map_or(format!("channel {c}"), |n| esc(n));
            let _ = write!(
                s,
                r#"<polygon class="band" points="{} {}" fill="{color}" fill-opacity="0.35"/><polyline class="mean" points="{}" fill="none" stroke="{color}" stroke-width="2"><title>{name}</title></polyline><text x="{:.1}" y="{:.1}" class="leg" fill="{color}">{name}</text>"#,
                upper.join(" "),
                lower.join(" "),
                line.join(" "),
                10.0 + (ci % 2) as f64 * (w - 20.0) / 2.0,
                h - 16.0 + (ci / 2) as f64 * 11.0
            );
        }
        s.push_str("</svg></figure>");
    }
    s.push_str("</div>");
    s
}

/// The HTML page.
pub(crate) fn render(d: &ReportData) -> String {
    let m = &d.memory;
    let mut scores = String::new();
    if let Some(GroundTruth { segments: segs, .. }) = &d.truth {
        let truth_bounds: Vec<usize> = segs.iter().map(|s| s.0).filter(|&f| f > 0).collect();
        let f1 = count_boundaries(&truth_bounds, &d.detections, d.rate, 0.5, d.frames).scores(0.5);
        let mut truth_labels = vec![usize::MAX; d.frames];
        for &(a, b, l) in segs {
            for t in truth_labels.iter_mut().take(b.min(d.frames)).skip(a) {
                *t = l;
            }
        }
        let mut predicted = vec![None; d.frames];
        for &(a, b, p) in &d.segments {
            for q in predicted.iter_mut().take(b.min(d.frames)).skip(a) {
                *q = p;
            }
        }
        let keep: Vec<usize> = (0..d.frames).filter(|&i| truth_labels[i] != usize::MAX).collect();
        let c = cluster_scores(
            &keep.iter().map(|&i| truth_labels[i]).collect::<Vec<_>>(),
            &keep.iter().map(|&i| predicted[i]).collect::<Vec<_>>(),
        );
        let _ = write!(
            scores,
            "<p class=\"scores\">Against the ground truth: boundary F1 {:.2} (±0.5 s; precision {:.2}, recall {:.2}), frame purity {:.2}, NMI {:.2}, matched accuracy {:.2}.</p>",
            f1.f1, f1.precision, f1.recall, c.purity, c.nmi, c.matched_accuracy
        );
    }
    let mut html = String::new();
    let _ = write!(
        html,
        r#"<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>mneme report: {title}</title><style>
body{{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:24px auto;max-width:1100px;color:#222;padding:0 16px}}
h1{{font-size:1.5em}} h2{{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ddd}}
.lab{{font-size:12px;font-weight:600}} .leg{{font-size:10px;font-weight:600}} .tick{{font-size:10px;fill:#444;text-anchor:middle}} .in{{font-size:11px}}
.w{{fill:#fff}} .nid{{font-size:11px;text-anchor:middle;font-weight:600}} .grid{{display:grid;grid-template-columns:repeat(auto-fill,minmax(300px,1fr));gap:12px}}
figure{{margin:0;border:1px solid #eee;border-radius:4px}} .scores{{background:#f5f5f5;padding:8px}}
</style></head><body><h1>mneme report: {title}</h1>
<p>{frames} frames at {rate} Hz ({secs:.1} s per epoch), {epochs} epochs learned; {prims} primitives in a tree of {nodes} nodes, {edges} transitions.</p>{scores}
<h2>Segmentation (last epoch)</h2>{timeline}
<h2>Primitive tree</h2><p>Node size grows with the exemplars below it; the number under a node is that count. Leaves are the primitives.</p>{tree}
<h2>Motion graph</h2><p>Edge width and label: transition probability.</p>{graph}
<h2>Primitive trajectories</h2><p>Mean (line) and one standard deviation (band) over each primitive's exemplars, in normalised time, for the channels that move most.</p>{traj}
</body></html>
"#,
        title = esc(&d.title),
        frames = d.frames,
        rate = d.rate,
        secs = d.frames as f64 / d.rate,
        epochs = m.epochs,
        prims = m.tree.primitives().len(),
        nodes = m.tree.nodes().len(),
        edges = m.graph.edges().len(),
        timeline = timeline(d),
        tree = tree_figure(m),
        graph = graph_figure(m),
        traj = trajectories(m, d.channels_per_primitive.max(1)),
    );
    html
}

/// Runs `mneme report`.
pub fn run(args: ReportArgs) -> Result<()> {
    let bytes = std::fs::read(&args.result).with_context(|| format!("reading {}", args.result.display()))?;
    let contents = read_mcap(&bytes).with_context(|| format!("reading {}", args.result.display()))?;
    let memory = decode_snapshot(&bytes).with_context(|| format!("loading the memory in {}", args.result.display()))?;
    let replay = contents.metadata.iter().rev().find(|(n, _)| n == "mneme.replay").map(|(_, m)| m.clone());
    let Some(replay) = replay else {
        bail!("{} is not a replay result (no mneme.replay metadata)", args.result.display())
    };
    let frames: usize = replay.get("frames").and_then(|v| v.parse().ok()).context("mneme.replay: frames")?;
    let rate: f64 = replay.get("rate").and_then(|v| v.parse().ok()).context("mneme.replay: rate")?;
    let last_epoch = memory.epochs.saturating_sub(1);
    let segs: Vec<SegmentMessage> = contents.decode_json(topics::SEGMENTS)?;
    let last: Vec<&SegmentMessage> = segs.iter().filter(|s| s.epoch == last_epoch).collect();
    // Primitive ids under the final tree (the memory's records are re-attributed through splits and merges).
    let labels = memory.frame_labels(last_epoch, frames);
    let segments: Vec<(usize, usize, Option<u64>)> = last
        .iter()
        .map(|s| {
            let (a, b) = (s.start as usize, (s.end as usize).min(frames));
            let p = labels.get(a).copied().filter(|&l| l >= 0).map(|l| l as u64);
            (a, b, p)
        })
        .collect();
    let detections = last
        .iter()
        .filter(|s| s.start > 0)
        .map(|s| Detection { frame: s.start as usize, decided_at: s.decided_at as usize })
        .collect();
    let truth = contents.channel(topics::GROUND_TRUTH).map(|c| {
        let names: Vec<String> =
            c.metadata.get("labels").and_then(|l| serde_json::from_str(l).ok()).unwrap_or_default();
        let gt: Vec<GroundTruthSegment> = contents.decode_json(topics::GROUND_TRUTH).unwrap_or_default();
        GroundTruth {
            names,
            segments: gt.iter().map(|g| (g.start as usize, g.end as usize, g.label as usize)).collect(),
        }
    });
    let title = replay.get("recording").cloned().unwrap_or_else(|| args.result.display().to_string());
    let data =
        ReportData { title, rate, frames, memory, segments, detections, truth, channels_per_primitive: args.channels };
    let html = render(&data);
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&args.out, &html).with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {} ({:.0} kB)", args.out.display(), html.len() as f64 / 1e3);
    Ok(())
}
