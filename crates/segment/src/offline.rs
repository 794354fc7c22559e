//! Exhaustive off-line dynamic program over the cost [`crate::KlSegmenter`] minimises, computed the
//! plain way (explicit embeddings, a full Gram matrix, Viterbi with back-pointers over every state at
//! every frame). It is the reference the on-line decoder is tested against, and small enough to read.

use crate::SegmentState;
use crate::kl::KlGeometry;

/// A known state as the decoder sees it: standardised embedded points (`n × m·D`, row-major) and
/// channel weights.
#[derive(Debug, Clone, PartialEq)]
pub struct KnownModel {
    /// Identifier.
    pub id: u64,
    /// Embedded points, row-major.
    pub points: Vec<f64>,
    /// Per-channel weights (length D).
    pub weights: Vec<f64>,
}

/// What the off-line program is given.
#[derive(Debug, Clone)]
pub struct OfflineProblem<'a> {
    /// Standardised frames.
    pub frames: &'a [Vec<f64>],
    /// Embedding, window and history (frames); `commit` and `warmup` are unused.
    pub geometry: KlGeometry,
    /// Kernel width.
    pub sigma: f64,
    /// Switching cost into a window state.
    pub switch_cost: f64,
    /// Switching cost into a known state.
    pub known_switch_cost: f64,
    /// Known states.
    pub known: &'a [KnownModel],
    /// Whether window state `s` may be used at frames before `s` (within `L`), as with
    /// [`crate::KlConfig::retrospective`]; otherwise only at `s <= t < s + L`.
    pub retrospective: bool,
}

/// A switch of the optimal path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OfflineSwitch {
    /// First frame in the new state.
    pub entry: usize,
    /// State before.
    pub previous: SegmentState,
    /// State after.
    pub next: SegmentState,
}

/// The optimal path.
#[derive(Debug, Clone, PartialEq)]
pub struct OfflineSolution {
    /// State switches in time order.
    pub switches: Vec<OfflineSwitch>,
    /// Total cost of the path (distances plus switching costs).
    pub cost: f64,
    /// State of every decoded frame, from the first full window on.
    pub states: Vec<SegmentState>,
}

/// Solves the problem exactly. Window state `s` exists at frames `t` with `s <= t < s + L`, or with
/// `|s - t| < L` when `retrospective`.
pub fn solve(p: &OfflineProblem) -> OfflineSolution {
    let (dists, n, t0) = distances(p);
    viterbi(p, &dists, n, t0)
}

/// Cost of the path that starts in `first` and follows `switches` (entries in increasing order),
/// under the same cost; infinite if the path uses a state where it does not exist.
pub fn path_cost(p: &OfflineProblem, first: SegmentState, switches: &[(usize, SegmentState)]) -> f64 {
    let (dists, n, t0) = distances(p);
    let index = |s: SegmentState| match s {
        SegmentState::Window(f) => Some(f),
        SegmentState::Known(id) => p.known.iter().position(|k| k.id == id).map(|k| n + k),
        // The off-line problem has a fixed state set: no states seen along the way.
        SegmentState::Seen(_) | SegmentState::Unassigned => None,
    };
    let Some(mut state) = index(first) else { return f64::INFINITY };
    let mut cost = 0.0;
    let mut next = 0;
    for (f, row) in dists.iter().enumerate() {
        let t = t0 + f;
        while next < switches.len() && switches[next].0 <= t {
            let Some(s) = index(switches[next].1) else { return f64::INFINITY };
            if s != state {
                cost += if s < n { p.switch_cost } else { p.known_switch_cost };
            }
            state = s;
            next += 1;
        }
        cost += row[state];
    }
    cost
}

/// Distance of every state to every decoded frame (infinite where the state does not exist).
fn distances(p: &OfflineProblem) -> (Vec<Vec<f64>>, usize, usize) {
    let geo = p.geometry;
    let dim = p.frames.first().map_or(0, |f| f.len());
    let n = p.frames.len();
    let lag0 = geo.embedding_span();
    let t0 = geo.first_window();
    let w = geo.window;
    if n <= t0 {
        return (Vec::new(), n, t0);
    }
    let inv4s2 = 1.0 / (4.0 * p.sigma * p.sigma);
    let embed = |i: usize| -> Vec<f64> {
        let mut x = Vec::with_capacity(geo.embedding * dim);
        for j in 0..geo.embedding {
            x.extend_from_slice(&p.frames[i - j * geo.delay]);
        }
        x
    };
    let x: Vec<Vec<f64>> = (0..n).map(|i| if i >= lag0 { embed(i) } else { Vec::new() }).collect();
    let kern = |a: &[f64], b: &[f64], wts: Option<&[f64]>| {
        let mut e = 0.0;
        for (c, (u, v)) in a.iter().zip(b).enumerate() {
            e += wts.map_or(1.0, |w| w[c % dim]) * (u - v) * (u - v);
        }
        (-e * inv4s2).exp()
    };
    let mut gram = vec![0.0; n * n];
    for i in lag0..n {
        for j in lag0..n {
            gram[i * n + j] = kern(&x[i], &x[j], None);
        }
    }
    let block = |a: usize, b: usize| {
        let mut s = 0.0;
        for i in a + 1 - w..=a {
            for j in b + 1 - w..=b {
                s += gram[i * n + j];
            }
        }
        s
    };
    let self_sum: Vec<f64> = (0..n).map(|t| if t >= t0 { block(t, t) } else { 0.0 }).collect();
    let wf = w as f64;
    let d_window = |s: usize, t: usize| ((self_sum[s] - 2.0 * block(s, t) + self_sum[t]) / (wf * wf)).max(0.0);
    // Self-sums of the known densities do not depend on the frame.
    let d = geo.embedding * dim;
    let known_self: Vec<f64> = p
        .known
        .iter()
        .map(|k| {
            let pts: Vec<&[f64]> = k.points.chunks_exact(d).collect();
            pts.iter().flat_map(|a| pts.iter().map(move |b| (a, b))).map(|(a, b)| kern(a, b, Some(&k.weights))).sum()
        })
        .collect();
    let d_known = |idx: usize, t: usize| {
        let k = &p.known[idx];
        let pts: Vec<&[f64]> = k.points.chunks_exact(d).collect();
        let nk = pts.len() as f64;
        let skk = known_self[idx];
        let mut skt = 0.0;
        let mut stt = 0.0;
        for i in t + 1 - w..=t {
            for a in &pts {
                skt += kern(a, &x[i], Some(&k.weights));
            }
            for j in t + 1 - w..=t {
                stt += kern(&x[i], &x[j], Some(&k.weights));
            }
        }
        (skk / (nk * nk) - 2.0 * skt / (nk * wf) + stt / (wf * wf)).max(0.0)
    };

    // State index: 0..n are window states by frame, n + k the known ones.
    let n_states = n + p.known.len();
    let available = |s: usize, t: usize| {
        s >= n || (s >= t0 && t < s + geo.history && (s <= t || (p.retrospective && s < t + geo.history)))
    };
    let mut all = Vec::with_capacity(n - t0);
    for t in t0..n {
        let dist: Vec<f64> = (0..n_states)
            .map(|s| {
                if !available(s, t) {
                    f64::INFINITY
                } else if s < n {
                    if s <= t { d_window(s, t) } else { d_window(t, s) }
                } else {
                    d_known(s - n, t)
                }
            })
            .collect();
        all.push(dist);
    }
    (all, n, t0)
}

fn viterbi(p: &OfflineProblem, dists: &[Vec<f64>], n: usize, t0: usize) -> OfflineSolution {
    let n_states = n + p.known.len();
    let frames = dists.len();
    if frames == 0 {
        return OfflineSolution { switches: Vec::new(), cost: 0.0, states: Vec::new() };
    }
    let mut value = vec![f64::INFINITY; n_states];
    let mut back: Vec<Vec<usize>> = Vec::with_capacity(frames);
    for (f, dist) in dists.iter().enumerate() {
        let t = t0 + f;
        let mut ptr = vec![usize::MAX; n_states];
        if t == t0 {
            value.copy_from_slice(dist);
        } else {
            let (mut best, mut arg) = (f64::INFINITY, usize::MAX);
            for (s, &v) in value.iter().enumerate() {
                if v < best {
                    best = v;
                    arg = s;
                }
            }
            let mut next = vec![f64::INFINITY; n_states];
            for s in 0..n_states {
                if !dist[s].is_finite() {
                    continue;
                }
                let switch = best + if s < n { p.switch_cost } else { p.known_switch_cost };
                let stay = value[s];
                if stay <= switch {
                    next[s] = dist[s] + stay;
                    ptr[s] = s;
                } else {
                    next[s] = dist[s] + switch;
                    ptr[s] = arg;
                }
            }
            value = next;
        }
        back.push(ptr);
    }
    let (mut best, mut arg) = (f64::INFINITY, 0);
    for (s, &v) in value.iter().enumerate() {
        if v < best {
            best = v;
            arg = s;
        }
    }
    let label = |s: usize| if s < n { SegmentState::Window(s) } else { SegmentState::Known(p.known[s - n].id) };
    let mut path = vec![0usize; frames];
    let mut s = arg;
    for f in (0..frames).rev() {
        path[f] = s;
        if f > 0 {
            s = back[f][s];
        }
    }
    let mut switches = Vec::new();
    for f in 1..frames {
        if path[f] != path[f - 1] {
            switches.push(OfflineSwitch { entry: t0 + f, previous: label(path[f - 1]), next: label(path[f]) });
        }
    }
    OfflineSolution { switches, cost: best, states: path.into_iter().map(label).collect() }
}
