//! The pose front end shared by every driver of the learner (daemon, `mneme replay`, Python):
//! timed joint-space poses in, the learner's heading-invariant features out.
//!
//! Time must increase strictly; a pose at the same or an earlier time, or a bad pose (wrong size,
//! non-finite), is rejected with an error and leaves the pipeline unchanged.

use mneme_kinematics::{FeatureDecoder, FeatureExtractor, FeatureSpec, Model, Pose};
use mneme_tree::NodeId;

use crate::{Learner, LearnerError, LearnerEvent, Memory, Result, WalkMode};

/// Motion generated from the memory as joint-space poses of a model.
#[derive(Debug, Clone)]
pub struct GeneratedMotion {
    /// Frame rate (Hz): the tree's rate.
    pub rate: f64,
    /// One pose per frame, starting at the origin with heading zero.
    pub poses: Vec<Pose>,
    /// Primitive generating each frame.
    pub primitives: Vec<NodeId>,
    /// The primitives walked, in order.
    pub walk: Vec<NodeId>,
}

impl Memory {
    /// The primitive with the most observed transitions out (ties: the lowest id): where generation
    /// starts when the caller names none. `None` before any transition was seen.
    pub fn busiest_primitive(&self) -> Option<NodeId> {
        let mut best: Option<(NodeId, u64)> = None;
        for p in self.graph.primitives() {
            let n = self.graph.out_count(p);
            if n > 0 && best.is_none_or(|(_, m)| n > m) {
                best = Some((p, n));
            }
        }
        best.map(|(p, _)| p)
    }

    /// Generates `steps` primitives from `start` along the motion graph (see [`Memory::generate`])
    /// and decodes the features into poses of `model`, which must be the model the memory learned
    /// from through a [`PosePipeline`].
    pub fn generate_poses(
        &self,
        model: &Model,
        start: NodeId,
        steps: usize,
        mode: WalkMode,
        blend: f64,
    ) -> Result<GeneratedMotion> {
        let spec = PosePipeline::spec(model);
        if spec.dim() != self.dim {
            return Err(LearnerError::Memory(format!(
                "the memory has {} channels, poses of {} give {}",
                self.dim,
                model.name,
                spec.dim()
            )));
        }
        let walk = self.graph.walk(start, steps, mode)?;
        let trajectory = self.generate(start, steps, mode, blend)?;
        let mut decoder = FeatureDecoder::new(model, spec);
        let dt = 1.0 / trajectory.rate;
        let mut pose = Pose::rest(model);
        let mut poses = Vec::with_capacity(trajectory.len());
        for (i, row) in trajectory.frames.chunks_exact(self.dim).enumerate() {
            decoder
                .push(model, row, if i == 0 { 0.0 } else { dt }, &mut pose)
                .map_err(|e| LearnerError::Memory(format!("decoding generated frame {i}: {e}")))?;
            pose.normalize(model);
            poses.push(pose.clone());
        }
        Ok(GeneratedMotion { rate: trajectory.rate, poses, primitives: trajectory.primitive, walk })
    }
}

/// Poses to features to the learner (see the module docs).
pub struct PosePipeline {
    model: Model,
    extractor: FeatureExtractor,
    learner: Learner,
    features: Vec<f64>,
    last_time: Option<f64>,
}

impl PosePipeline {
    /// The feature spec the pipeline feeds the learner for `model`.
    pub fn spec(model: &Model) -> FeatureSpec {
        FeatureSpec::heading_invariant(model)
    }

    /// Drives `learner` (whose dimension must be the spec's) with poses of `model`.
    pub fn new(model: Model, learner: Learner) -> Result<Self> {
        let spec = Self::spec(&model);
        if learner.dim() != spec.dim() {
            return Err(LearnerError::Memory(format!(
                "the learner takes {} channels, poses of {} give {} features",
                learner.dim(),
                model.name,
                spec.dim()
            )));
        }
        let features = vec![0.0; spec.dim()];
        Ok(Self { extractor: FeatureExtractor::new(&model, spec), model, learner, features, last_time: None })
    }

    /// The learner.
    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    /// The learner, ending the pipeline.
    pub fn into_learner(self) -> Learner {
        self.learner
    }

    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The features of the last accepted pose.
    pub fn last_features(&self) -> &[f64] {
        &self.features
    }

    /// Feeds the pose at `time` (s); events go to `out`.
    pub fn push(&mut self, time: f64, pose: &Pose, out: &mut Vec<LearnerEvent>) -> Result<()> {
        if !time.is_finite() {
            return Err(LearnerError::Input(format!("time {time} is not finite")));
        }
        let dt = match self.last_time {
            Some(last) if time <= last => {
                return Err(LearnerError::Input(format!("time {time} s does not follow {last} s")));
            }
            Some(last) => time - last,
            None => 0.0,
        };
        // Validation first: past it the extractor cannot fail, so a rejected pose changes nothing.
        pose.validate(&self.model).map_err(|e| LearnerError::Input(e.to_string()))?;
        self.extractor
            .push(&self.model, pose, dt, &mut self.features)
            .map_err(|e| LearnerError::Input(e.to_string()))?;
        self.last_time = Some(time);
        self.learner.push(&self.features, out)?;
        Ok(())
    }

    /// Ends the presentation (see [`Learner::flush`]); the next pose starts a new stream.
    pub fn flush(&mut self, out: &mut Vec<LearnerEvent>) -> Result<()> {
        self.extractor.reset();
        self.last_time = None;
        self.learner.flush(out)
    }
}
