//! A physics playback as MCAP: the simulated humanoid on the recording channels (`/mneme/pose`,
//! `/tf`, `/robot_description`), the reference it tracked (`/mneme/reference/pose`), per-frame
//! tracking (`/mneme/playback`), contact and fall events (`/mneme/playback/events`) and, for
//! generated motion, the current primitive as a label (`/labels`).

use std::io::{Seek, Write};

use mneme_kinematics::{Model, Pose};
use mneme_playback::{PlaybackEventKind, PlaybackResult, Reference, joint_errors};

use crate::messages::{PlaybackEventMessage, PlaybackStep, Stamp};
use crate::writer::{McapWriter, nanos};
use crate::{Result, StorageError};

/// Writes `result` (a playback of `reference`) to `w` at `rate` frames per second (the physics
/// frames are decimated; events are all written). `primitives` gives the primitive of every
/// reference frame for generated motion.
pub fn write_playback<W: Write + Seek>(
    w: &mut McapWriter<W>,
    model: &Model,
    reference: &Reference,
    result: &PlaybackResult,
    primitives: Option<&[u64]>,
    rate: f64,
) -> Result<()> {
    if !(rate.is_finite() && rate > 0.0) {
        return Err(StorageError::Usage("the playback frame rate must be positive"));
    }
    if primitives.is_some_and(|p| p.len() != reference.len()) {
        return Err(StorageError::Usage("one primitive per reference frame"));
    }
    w.add_robot(model, 0)?;
    let joints: Vec<String> = result.tracking.iter().map(|t| t.joint.clone()).collect();
    let every = ((result.rate / rate).round() as usize).max(1);
    let mut wanted = Pose::rest(model);
    let mut errors = Vec::with_capacity(joints.len());
    let mut contacts: Vec<String> = Vec::new();
    let mut next_event = 0;
    let mut last_label: Option<u64> = None;
    for (i, frame) in result.frames.iter().enumerate() {
        while next_event < result.events.len() && result.events[next_event].time <= frame.time + 1e-12 {
            let e = &result.events[next_event];
            let (kind, link, drop) = match &e.kind {
                PlaybackEventKind::ContactBegin { link } => {
                    contacts.push(link.clone());
                    ("contact_begin", Some(link.clone()), None)
                }
                PlaybackEventKind::ContactEnd { link } => {
                    contacts.retain(|l| l != link);
                    ("contact_end", Some(link.clone()), None)
                }
                PlaybackEventKind::Fall { drop } => ("fall", None, Some(*drop)),
            };
            w.write_playback_event(&PlaybackEventMessage {
                timestamp: Stamp::from_nanos(nanos(e.time)?),
                kind: kind.into(),
                link,
                drop,
            })?;
            next_event += 1;
        }
        if i % every != 0 {
            continue;
        }
        let t = nanos(frame.time)?;
        let index = (i / every) as u64;
        let at = reference.start() + frame.time;
        w.write_pose(model, t, index, &frame.pose)?;
        reference.sample(model, at, &mut wanted);
        w.write_reference_pose(model, t, index, &wanted)?;
        joint_errors(model, &frame.pose, &wanted, &mut errors);
        let root_error = (frame.pose.root.translation.vector - wanted.root.translation.vector).norm();
        w.write_playback_step(
            &PlaybackStep {
                timestamp: Stamp::from_nanos(t),
                index,
                joint_errors: errors.clone(),
                mean_error: frame.mean_error,
                root_error,
                contacts: contacts.clone(),
            },
            &joints,
        )?;
        if let Some(primitives) = primitives {
            let k = reference.times().partition_point(|&x| x <= at).saturating_sub(1).min(primitives.len() - 1);
            let p = primitives[k];
            if last_label != Some(p) {
                w.write_label(t, &format!("primitive {p}"), Some(p))?;
                last_label = Some(p);
            }
        }
    }
    Ok(())
}
