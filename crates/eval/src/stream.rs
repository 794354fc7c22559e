//! Evaluation streams built from real clips, with exact ground truth.
//!
//! A stream concatenates clip instances into one continuous motion at a fixed rate. Each instance
//! plays a clip (looping clips for a random number of cycles, each cycle continuing where the last
//! ended), time-warped by a random constant factor. Consecutive instances overlap by a short blend:
//! the next one is turned and moved in the horizontal plane so that at the middle of the overlap its
//! heading and position match the previous one, and the poses are cross-faded with a smoothstep
//! weight (slerp for rotations), so no channel jumps and velocities stay continuous. The ground-truth
//! boundary of a junction is the frame at the middle of its overlap; every frame before it carries
//! the previous instance's label. Feature noise, if asked for, is added last. Everything random comes
//! from one seed.

use mneme_kinematics::{Clip, FeatureExtractor, FeatureSpec, LoopMode, Model, Pose, planar_alignment};
use nalgebra::Isometry3;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::error::{EvalError, Result};

/// How a stream is built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamConfig {
    /// Output frame rate (Hz).
    pub rate: f64,
    /// Length of the cross-fade between consecutive instances (s); shortened at a junction where an
    /// instance is shorter than 2.2 blends.
    pub blend: f64,
    /// Fewest cycles a looping clip plays per instance.
    pub min_cycles: usize,
    /// Most cycles a looping clip plays per instance (inclusive).
    pub max_cycles: usize,
    /// Time-warp range: each instance plays at a speed factor drawn uniformly from `[1 - warp, 1 + warp]`.
    pub warp: f64,
    /// Standard deviation of Gaussian noise added to every feature channel (in that channel's units).
    pub noise: f64,
    /// Seed of every random choice.
    pub seed: u64,
}

impl Default for StreamConfig {
    fn default() -> Self {
        Self { rate: 60.0, blend: 0.4, min_cycles: 1, max_cycles: 1, warp: 0.0, noise: 0.0, seed: 0 }
    }
}

/// A clip with the label it carries in ground truth.
#[derive(Debug, Clone)]
pub struct LabeledClip {
    /// Label name (e.g. `walk`).
    pub label: String,
    /// The motion.
    pub clip: Clip,
}

/// One played instance in a stream, with its exact extent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentTruth {
    /// Label index (into [`Stream::label_names`]).
    pub label: usize,
    /// First frame carrying this label.
    pub start: usize,
    /// One past the last frame carrying this label.
    pub end: usize,
    /// Speed factor the instance was played at.
    pub speed: f64,
    /// Number of cycles played (1 for non-looping clips).
    pub cycles: usize,
}

/// A built stream: poses, features and ground truth, one entry per frame.
#[derive(Debug, Clone)]
pub struct Stream {
    /// Frame rate (Hz).
    pub rate: f64,
    /// Frame times (s), `i / rate`.
    pub times: Vec<f64>,
    /// Clean poses.
    pub poses: Vec<Pose>,
    /// Feature channel names.
    pub channels: Vec<String>,
    /// Feature vectors (noise included), one row per frame.
    pub features: Vec<Vec<f64>>,
    /// Per-frame label index.
    pub labels: Vec<usize>,
    /// Label names, indexed by label.
    pub label_names: Vec<String>,
    /// Frames at which a new instance begins (the middle of each blend), ascending.
    pub boundaries: Vec<usize>,
    /// The instances in order.
    pub segments: Vec<SegmentTruth>,
}

impl Stream {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.times.len()
    }

    /// Whether the stream has no frames.
    pub fn is_empty(&self) -> bool {
        self.times.is_empty()
    }
}

/// An order presenting every clip `passes` times, each pass a fresh random permutation, never the
/// same clip twice in a row (so every junction is a real change of motion).
pub fn shuffled_order(clips: usize, passes: usize, seed: u64) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_0de5_u64);
    let mut order = Vec::with_capacity(clips * passes);
    for _ in 0..passes {
        let mut pass: Vec<usize> = (0..clips).collect();
        pass.shuffle(&mut rng);
        if clips > 1 && order.last() == pass.first() {
            pass.swap(0, 1);
        }
        order.extend(pass);
    }
    order
}

struct Instance<'a> {
    clip: &'a Clip,
    label: usize,
    speed: f64,
    cycles: usize,
    duration: f64,
    start: f64,
    align: Isometry3<f64>,
}

impl Instance<'_> {
    fn sample(&self, model: &Model, local: f64, out: &mut Pose) {
        self.clip.sample_looped(model, local.clamp(0.0, self.duration) * self.speed, out);
        out.root = self.align * out.root;
    }
}

fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// Builds a stream playing `clips[order[0]], clips[order[1]], …` as described in the module docs.
pub fn build_stream(
    model: &Model,
    clips: &[LabeledClip],
    order: &[usize],
    spec: &FeatureSpec,
    config: &StreamConfig,
) -> Result<Stream> {
    if !(config.rate.is_finite() && config.rate > 0.0) {
        return Err(EvalError::Config(format!("rate must be positive, got {}", config.rate)));
    }
    if !(config.blend.is_finite() && config.blend >= 0.0) {
        return Err(EvalError::Config(format!("blend must be non-negative, got {}", config.blend)));
    }
    if !(0.0..0.9).contains(&config.warp) {
        return Err(EvalError::Config(format!("warp must be in [0, 0.9), got {}", config.warp)));
    }
    if !(config.noise.is_finite() && config.noise >= 0.0) {
        return Err(EvalError::Config(format!("noise must be non-negative, got {}", config.noise)));
    }
    if config.min_cycles == 0 || config.min_cycles > config.max_cycles {
        return Err(EvalError::Config(format!(
            "cycles must satisfy 1 <= min <= max, got {}..={}",
            config.min_cycles, config.max_cycles
        )));
    }
    if order.is_empty() {
        return Err(EvalError::Config("the order is empty".into()));
    }
    if let Some(&k) = order.iter().find(|&&k| k >= clips.len()) {
        return Err(EvalError::Config(format!("order names clip {k}, but there are {} clips", clips.len())));
    }
    if let Some(c) = clips.iter().find(|c| c.clip.duration() <= 0.0) {
        return Err(EvalError::Config(format!("clip '{}' has no duration", c.label)));
    }
    // Label names: distinct labels in clip order.
    let mut label_names: Vec<String> = Vec::new();
    let clip_label: Vec<usize> = clips
        .iter()
        .map(|c| match label_names.iter().position(|n| *n == c.label) {
            Some(i) => i,
            None => {
                label_names.push(c.label.clone());
                label_names.len() - 1
            }
        })
        .collect();

    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut instances: Vec<Instance> = order
        .iter()
        .map(|&k| {
            let clip = &clips[k].clip;
            let speed = if config.warp > 0.0 { rng.random_range(1.0 - config.warp..=1.0 + config.warp) } else { 1.0 };
            let cycles = if clip.loop_mode == LoopMode::Wrap {
                rng.random_range(config.min_cycles..=config.max_cycles)
            } else {
                1
            };
            let duration = cycles as f64 * clip.duration() / speed;
            Instance { clip, label: clip_label[k], speed, cycles, duration, start: 0.0, align: Isometry3::identity() }
        })
        .collect();

    // Timeline and alignment of each instance to the one before it.
    let mut blends = Vec::with_capacity(instances.len().saturating_sub(1));
    let mut a = Pose::rest(model);
    let mut b = Pose::rest(model);
    for k in 1..instances.len() {
        let blend = config.blend.min(instances[k - 1].duration / 2.2).min(instances[k].duration / 2.2);
        let prev = &instances[k - 1];
        let start = prev.start + prev.duration - blend;
        prev.sample(model, prev.duration - blend / 2.0, &mut a);
        let cur = &mut instances[k];
        cur.start = start;
        cur.sample(model, blend / 2.0, &mut b);
        cur.align = planar_alignment(model, &b.root, &a.root);
        blends.push(blend);
    }
    let last = instances.last().expect("order is not empty");
    let total = last.start + last.duration;
    let frames = (total * config.rate + 1e-9).floor() as usize + 1;

    let mut times = Vec::with_capacity(frames);
    let mut poses = Vec::with_capacity(frames);
    let mut current = 0usize;
    let mut out = Pose::rest(model);
    for i in 0..frames {
        let t = i as f64 / config.rate;
        while current + 1 < instances.len() && t >= instances[current].start + instances[current].duration {
            current += 1;
        }
        let inst = &instances[current];
        inst.sample(model, t - inst.start, &mut a);
        let next = instances.get(current + 1).filter(|n| t >= n.start);
        match next {
            Some(n) => {
                n.sample(model, t - n.start, &mut b);
                let blend = blends[current];
                let w = if blend > 0.0 { smoothstep((t - n.start) / blend) } else { 1.0 };
                Pose::interpolate(model, &a, &b, w, &mut out);
                poses.push(out.clone());
            }
            None => poses.push(a.clone()),
        }
        times.push(t);
    }

    // Ground truth: the middle of each overlap.
    let mut boundaries = Vec::with_capacity(blends.len());
    for (k, blend) in blends.iter().enumerate() {
        let tb = instances[k + 1].start + blend / 2.0;
        boundaries.push(((tb * config.rate).round() as usize).min(frames - 1));
    }
    let mut labels = vec![0usize; frames];
    let mut segments = Vec::with_capacity(instances.len());
    for (k, inst) in instances.iter().enumerate() {
        let start = if k == 0 { 0 } else { boundaries[k - 1] };
        let end = if k + 1 < instances.len() { boundaries[k] } else { frames };
        labels[start..end].fill(inst.label);
        segments.push(SegmentTruth { label: inst.label, start, end, speed: inst.speed, cycles: inst.cycles });
    }

    let mut features = FeatureExtractor::extract_all(model, spec, &times, &poses)?;
    if config.noise > 0.0 {
        let normal = Normal::new(0.0, config.noise).map_err(|e| EvalError::Config(e.to_string()))?;
        let mut noise_rng = ChaCha8Rng::seed_from_u64(config.seed.wrapping_add(0x9e37_79b9_7f4a_7c15));
        for row in &mut features {
            for v in row.iter_mut() {
                *v += normal.sample(&mut noise_rng);
            }
        }
    }
    Ok(Stream {
        rate: config.rate,
        times,
        poses,
        channels: spec.names.clone(),
        features,
        labels,
        label_names,
        boundaries,
        segments,
    })
}
