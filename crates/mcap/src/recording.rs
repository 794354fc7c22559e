//! Pose recordings: writing a timed pose sequence (with ground truth and optional markers) and
//! reading one back for replay.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use mneme_kinematics::nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion};
use mneme_kinematics::{MarkerSet, Model, Pose};

use crate::messages::{GroundTruthSegment, PoseFrame, Stamp};
use crate::reader::McapContents;
use crate::writer::{McapWriter, nanos};
use crate::{RECORDING_METADATA, Result, StorageError, topics};

/// Ground truth of a recording: label names and labelled stretches (frame ranges).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GroundTruth {
    /// Label names.
    pub names: Vec<String>,
    /// (start, end exclusive, label) per stretch, in order.
    pub segments: Vec<(usize, usize, usize)>,
}

/// A pose recording in memory.
#[derive(Debug, Clone)]
pub struct PoseRecording {
    /// Nominal frame rate (Hz).
    pub rate: f64,
    /// Time of each pose (s, increasing).
    pub times: Vec<f64>,
    /// The poses.
    pub poses: Vec<Pose>,
    /// Ground truth, when known.
    pub truth: Option<GroundTruth>,
    /// Where it came from (free text).
    pub source: String,
    /// Pose messages that could not be used (undecodable, wrong size, non-finite, time not increasing).
    pub skipped: usize,
}

/// Writes `recording` of `model` to `w`: `/robot_description`, `/mneme/pose` and `/tf` per frame,
/// `/mneme/ground_truth`, and, with `markers`, the markers on `/mneme/markers` and `/markers`.
pub fn write_recording<W: Write + Seek>(
    w: &mut McapWriter<W>,
    model: &Model,
    recording: &PoseRecording,
    markers: Option<&MarkerSet>,
) -> Result<()> {
    let start = recording.times.first().copied().unwrap_or(0.0);
    let at = |t: f64| nanos(t - start);
    w.add_robot(model, 0)?;
    w.write_metadata(
        RECORDING_METADATA,
        BTreeMap::from([
            ("rate".to_string(), recording.rate.to_string()),
            ("frames".to_string(), recording.poses.len().to_string()),
            ("model".to_string(), model.name.clone()),
            ("source".to_string(), recording.source.clone()),
            ("start_time".to_string(), start.to_string()),
        ]),
    )?;
    let names: Vec<String> = markers.map(|m| m.markers.iter().map(|k| k.name.clone()).collect()).unwrap_or_default();
    let mut links = vec![Isometry3::identity(); model.links.len()];
    let mut positions = vec![Point3::origin(); names.len()];
    let valid = vec![true; names.len()];
    let mut truth = recording.truth.as_ref().map(|t| (t, 0usize));
    for (i, (t, pose)) in recording.times.iter().zip(&recording.poses).enumerate() {
        let ns = at(*t)?;
        if let Some((gt, next)) = truth.as_mut() {
            while *next < gt.segments.len() && gt.segments[*next].0 <= i {
                let (s, e, label) = gt.segments[*next];
                let msg = GroundTruthSegment {
                    timestamp: Stamp::from_nanos(at(recording.times[s.min(recording.times.len() - 1)])?),
                    start: s as u64,
                    end: e as u64,
                    label: label as u64,
                    name: gt.names.get(label).cloned().unwrap_or_default(),
                };
                w.write_ground_truth(&msg, &gt.names)?;
                *next += 1;
            }
        }
        w.write_pose(model, ns, i as u64, pose)?;
        if let Some(set) = markers {
            model.forward_kinematics(pose, &mut links)?;
            set.positions(&links, &mut positions)?;
            w.write_markers(model, ns, i as u64, &positions, &valid, &names)?;
        }
    }
    Ok(())
}

fn pose_of(frame: &PoseFrame, model: &Model) -> Option<Pose> {
    let [w, x, y, z] = frame.root_orientation;
    let q = Quaternion::new(w, x, y, z);
    if !q.norm().is_finite() || q.norm() <= 1e-9 {
        return None;
    }
    let [px, py, pz] = frame.root_position;
    let pose = Pose {
        // Stored unit quaternions are kept bit for bit; others are normalised.
        root: Isometry3::from_parts(
            Translation3::new(px, py, pz),
            if (q.norm() - 1.0).abs() < 1e-9 {
                UnitQuaternion::new_unchecked(q)
            } else {
                UnitQuaternion::from_quaternion(q)
            },
        ),
        values: frame.values.clone(),
    };
    pose.validate(model).ok().map(|_| pose)
}

/// The pose recording in `contents` for `model` (see [`PoseRecording::skipped`] for what is
/// dropped). The rate is the recording's metadata `rate`, else the median frame interval.
pub fn read_recording(contents: &McapContents, model: &Model) -> Result<PoseRecording> {
    let channel = contents.channel(topics::POSE).ok_or(StorageError::Usage("the file has no /mneme/pose channel"))?;
    if let Some(name) = channel.metadata.get("model")
        && name != &model.name
    {
        return Err(StorageError::Mismatch(format!("recorded with model {name}, replaying with {}", model.name)));
    }
    let meta = contents.metadata.iter().rev().find(|(n, _)| n == RECORDING_METADATA).map(|(_, m)| m);
    let start = meta.and_then(|m| m.get("start_time")).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    let mut times = Vec::new();
    let mut poses = Vec::new();
    let mut skipped = 0;
    let mut indices: Vec<(u64, usize)> = Vec::new();
    for m in contents.messages_on(topics::POSE) {
        let frame: PoseFrame = match serde_json::from_slice(&m.data) {
            Ok(f) => f,
            Err(_) => {
                skipped += 1;
                continue;
            }
        };
        let t = start + frame.timestamp.nanos() as f64 * 1e-9;
        match pose_of(&frame, model) {
            Some(p) if times.last().is_none_or(|&last| t > last) => {
                indices.push((frame.index, poses.len()));
                times.push(t);
                poses.push(p);
            }
            _ => skipped += 1,
        }
    }
    let rate = match meta.and_then(|m| m.get("rate")).and_then(|v| v.parse::<f64>().ok()) {
        Some(r) if r.is_finite() && r > 0.0 => r,
        _ => {
            let mut dt: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
            if dt.is_empty() {
                return Err(StorageError::Usage("the recording has fewer than two usable poses"));
            }
            dt.sort_by(f64::total_cmp);
            1.0 / dt[dt.len() / 2]
        }
    };
    // Ground truth refers to recorded frame indices; map them to the poses kept.
    let truth = contents.channel(topics::GROUND_TRUTH).map(|c| {
        let names: Vec<String> =
            c.metadata.get("labels").and_then(|l| serde_json::from_str(l).ok()).unwrap_or_default();
        let kept = |i: u64| indices.partition_point(|(idx, _)| *idx < i);
        let segments = contents
            .decode_json::<GroundTruthSegment>(topics::GROUND_TRUTH)
            .unwrap_or_default()
            .into_iter()
            .map(|g| (kept(g.start), kept(g.end), g.label as usize))
            .filter(|(s, e, _)| e > s)
            .collect();
        GroundTruth { names, segments }
    });
    let source = meta.and_then(|m| m.get("source")).cloned().unwrap_or_default();
    Ok(PoseRecording { rate, times, poses, truth, source, skipped })
}
