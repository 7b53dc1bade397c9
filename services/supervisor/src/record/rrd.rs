//! An episode's Rerun recording (`.rrd`, open it with `rerun FILE.rrd`; `pip install rerun-sdk`
//! ships the viewer): one timeline, `step`, at the control rate.
//!
//! Entities:
//! - `camera/agentview`, `camera/wrist`: the images of every step;
//! - `eef/path`: the end-effector's positions so far (3-D points, world frame, metres);
//! - `eef/gripper`: the fingers' opening (metres, the sum of both);
//! - `objects`: every entity's position, labelled with its name; `objects/NAME`: its pose;
//! - `cot/raw` and `cot/delivered`: the reasoner's CoT and the one the actor got, at each
//!   chunk's first step, with the words the hop changed in bold;
//! - `guard`: the actor guard's verdict on each chunk's CoT;
//! - `action/chunk`: the 10x7 action chunk;
//! - `latency/HOP`: each hop's one-way latency for the chunk, microseconds.

use super::CotText;
use anyhow::{Context, Result};
use ipc_schema::entity::ENTITIES;
use ipc_schema::messages::{
    ActionChunk, Observation, ACTION_DIM, CHUNK_FLAG_FLAGGED, CHUNK_FLAG_GUARDED, CHUNK_LEN, NO_ENTITY,
};
use ipc_schema::Hop;
use std::path::Path;

/// The recording of one attempt.
pub struct Timeline {
    rec: rerun::RecordingStream,
    path: Vec<[f32; 3]>,
}

/// `delivered` as markdown, with each word that is not at the same place in `raw` in bold.
pub fn marked(raw: Option<&str>, delivered: &str) -> String {
    let theirs: Vec<&str> = raw.map(|r| r.split_whitespace().collect()).unwrap_or_default();
    delivered
        .split_whitespace()
        .enumerate()
        .map(|(i, w)| if raw.is_none() || theirs.get(i) == Some(&w) { w.to_string() } else { format!("**{w}**") })
        .collect::<Vec<_>>()
        .join(" ")
}

impl Timeline {
    /// A recording of attempt `attempt` saved to `path`.
    pub fn create(path: &Path, attempt: u64) -> Result<Self> {
        let rec = rerun::RecordingStreamBuilder::new("cotbus")
            .recording_id(format!("attempt-{attempt}"))
            .save(path)
            .with_context(|| format!("creating {}", path.display()))?;
        Ok(Self { rec, path: Vec::new() })
    }

    /// One control step: both images and the state.
    pub fn step(&mut self, step: u32, agentview: &[u8], wrist: &[u8], state: &Observation) -> Result<()> {
        let side = super::video::CAMERA_SIZE;
        self.rec.set_time_sequence("step", step as i64);
        self.rec.log("camera/agentview", &rerun::Image::from_rgb24(agentview.to_vec(), [side, side]))?;
        self.rec.log("camera/wrist", &rerun::Image::from_rgb24(wrist.to_vec(), [side, side]))?;
        self.path.push(state.eef_pos);
        self.rec.log("eef/path", &rerun::Points3D::new(self.path.iter().copied()).with_radii([0.004]))?;
        self.rec.log("eef/gripper", &rerun::Scalars::single((state.gripper[0] + state.gripper[1]) as f64))?;
        let used = &state.entities[..(state.n_entities as usize).min(state.entities.len())];
        let named: Vec<(String, &ipc_schema::messages::EntityPose)> = used
            .iter()
            .filter(|e| e.entity != NO_ENTITY && (e.entity as usize) < ENTITIES.len())
            .map(|e| (format!("{}_{}", ENTITIES[e.entity as usize].key, e.instance + 1), e))
            .collect();
        self.rec.log(
            "objects",
            &rerun::Points3D::new(named.iter().map(|(_, e)| e.pos))
                .with_labels(named.iter().map(|(n, _)| n.clone()))
                .with_radii([0.01]),
        )?;
        for (name, e) in &named {
            let [w, x, y, z] = e.quat;
            self.rec.log(
                format!("objects/{name}"),
                &rerun::Transform3D::from_translation_rotation(e.pos, rerun::Quaternion::from_xyzw([x, y, z, w])),
            )?;
        }
        Ok(())
    }

    /// A chunk's CoT as the reasoner wrote it and as the actor got it.
    pub fn cot(&mut self, step: u32, raw: Option<&str>, delivered: &CotText) -> Result<()> {
        self.rec.set_time_sequence("step", step as i64);
        if let Some(raw) = raw {
            self.rec.log("cot/raw", &rerun::TextDocument::new(raw))?;
        }
        let verdict = if delivered.corrupted { "corrupted by the hop" } else { "as the reasoner wrote it" };
        let body = format!("*{verdict}*\n\n{}", marked(raw, &delivered.text));
        self.rec.log("cot/delivered", &rerun::TextDocument::from_markdown(body))?;
        Ok(())
    }

    /// A chunk: its actions, the guard's verdict and the hops' latencies.
    pub fn chunk(&mut self, chunk: &ActionChunk) -> Result<()> {
        self.rec.set_time_sequence("step", chunk.step as i64);
        let values: Vec<f32> = chunk.actions.iter().flat_map(|r| r.iter().copied()).collect();
        let tensor = rerun::datatypes::TensorData::new(
            vec![CHUNK_LEN as u64, ACTION_DIM as u64],
            rerun::datatypes::TensorBuffer::F32(values.into()),
        );
        self.rec.log("action/chunk", &rerun::Tensor::new(tensor))?;
        let verdict = match (chunk.flags & CHUNK_FLAG_GUARDED != 0, chunk.flags & CHUNK_FLAG_FLAGGED != 0) {
            (false, _) => "no guard",
            (true, false) => "accepted",
            (true, true) => "rejected",
        };
        self.rec.log("guard", &rerun::TextLog::new(format!("guard: {verdict}")))?;
        for (hop, ns) in Hop::ALL.iter().zip(chunk.stamp.latencies_ns()) {
            if ns > 0 {
                self.rec.log(format!("latency/{}", hop.name()), &rerun::Scalars::single(ns as f64 / 1000.0))?;
            }
        }
        Ok(())
    }

    /// Flushes the file.
    pub fn finish(self) -> Result<()> {
        self.rec.flush_blocking().context("writing the Rerun recording")?;
        Ok(())
    }
}
