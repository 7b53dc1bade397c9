//! Demonstrations for the learned models, as stored: per chunk of an episode, the instruction, the
//! observation's features, the CoT and the next 10 actions. `cotbus data collect` writes them.
//!
//! Format: JSON Lines, one object per chunk, fields
//! `suite` (name), `task` (0-9), `init` (initial-state index), `step` (control step),
//! `instruction` and `cot` (token ids of the shipped tokenizer; the CoT with `<think>` ...
//! `</think>`), `state` ([`STATE_DIM`] floats, see [`state_vector`]), `entities` (the [`SLOTS`]
//! entity ids of the observation's object slots then the scene's fixtures, `u32::MAX` for empty
//! ones) and `actions` (10 rows of 7 floats, the clean expert's chunk). Where the learned
//! reasoner wrote `cot`, `oracle_cot` holds the oracle's, the reasoner's target; elsewhere it is
//! absent and `cot` is the oracle's.

pub use crate::features::{entity_ids, state_vector, PROPRIO_DIM, SLOTS, SLOT_DIM, STATE_DIM};
use ipc_schema::messages::{ACTION_DIM, CHUNK_LEN};
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};
use std::path::Path;

/// One training example.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub suite: String,
    pub task: u32,
    pub init: u32,
    pub step: u32,
    pub instruction: Vec<u32>,
    pub cot: Vec<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_cot: Option<Vec<u32>>,
    pub state: Vec<f32>,
    pub entities: Vec<u32>,
    pub actions: Vec<[f32; ACTION_DIM]>,
}

/// Errors of reading or writing demonstrations.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path} line {line}: {message}")]
    Parse { path: String, line: usize, message: String },
}

/// Writes samples as JSON Lines.
pub fn write_jsonl(path: &Path, samples: &[Sample]) -> Result<(), DatasetError> {
    let io = |e: std::io::Error| DatasetError::Io { path: path.display().to_string(), message: e.to_string() };
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    for s in samples {
        serde_json::to_writer(&mut w, s)
            .map_err(|e| DatasetError::Io { path: path.display().to_string(), message: e.to_string() })?;
        w.write_all(b"\n").map_err(io)?;
    }
    w.flush().map_err(io)
}

/// Reads samples written by [`write_jsonl`]; a malformed line is reported with its number.
pub fn read_jsonl(path: &Path) -> Result<Vec<Sample>, DatasetError> {
    let io = |e: std::io::Error| DatasetError::Io { path: path.display().to_string(), message: e.to_string() };
    let r = std::io::BufReader::new(std::fs::File::open(path).map_err(io)?);
    let mut out = Vec::new();
    for (i, line) in r.lines().enumerate() {
        let line = line.map_err(io)?;
        if line.trim().is_empty() {
            continue;
        }
        let s: Sample = serde_json::from_str(&line).map_err(|e| DatasetError::Parse {
            path: path.display().to_string(),
            line: i + 1,
            message: e.to_string(),
        })?;
        if s.state.len() != STATE_DIM || s.actions.len() != CHUNK_LEN || s.entities.len() != SLOTS {
            return Err(DatasetError::Parse {
                path: path.display().to_string(),
                line: i + 1,
                message: format!("expected {STATE_DIM} state values, {SLOTS} entities and {CHUNK_LEN} action rows"),
            });
        }
        out.push(s);
    }
    Ok(out)
}
