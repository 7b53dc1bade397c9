//! Demonstrations for the learned models: per chunk of a scripted-expert episode, the
//! instruction, the observation, the oracle CoT and the next 10 actions.
//!
//! Format: JSON Lines, one object per chunk, fields
//! `suite` (name), `task` (0-9), `init` (initial-state index), `step` (control step),
//! `instruction` and `cot` (token ids of the shipped tokenizer; the CoT with `<think>` ...
//! `</think>`), `state` ([`STATE_DIM`] floats, see [`state_vector`]), `entities` (the 16 entity ids
//! of the observation's slots, `u32::MAX` for empty ones) and `actions` (10 rows of 7 floats).
//! Initial states are drawn from indices 50 and up, so the 50 evaluation states of every task stay
//! out of the training data.

use cotbus_reasoner::oracle;
use cotbus_simulator::layout::INIT_STATES_PER_TASK;
use cotbus_simulator::{episode, expert, Env, Task};
use ipc_schema::messages::{Observation, ACTION_DIM, CHUNK_LEN, MAX_ENTITIES, MAX_FIXTURE_JOINTS};
use ipc_schema::vocab::{Vocab, VocabError};
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};
use std::path::Path;

/// Length of the state vector: end effector (3 + 3), fingers (2), fixture joints (8), and the
/// position of each of the 16 entity slots (16 x 3).
pub const STATE_DIM: usize = 3 + 3 + 2 + MAX_FIXTURE_JOINTS + MAX_ENTITIES * 3;

/// One training example.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub suite: String,
    pub task: u32,
    pub init: u32,
    pub step: u32,
    pub instruction: Vec<u32>,
    pub cot: Vec<u32>,
    pub state: Vec<f32>,
    pub entities: Vec<u32>,
    pub actions: Vec<[f32; ACTION_DIM]>,
}

/// Errors of collecting or reading demonstrations.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path} line {line}: {message}")]
    Parse { path: String, line: usize, message: String },
    #[error(transparent)]
    Vocab(#[from] VocabError),
    #[error(transparent)]
    Env(#[from] cotbus_simulator::env::EnvError),
}

/// The observation as the learned models see it.
pub fn state_vector(obs: &Observation) -> Vec<f32> {
    let mut v = Vec::with_capacity(STATE_DIM);
    v.extend_from_slice(&obs.eef_pos);
    v.extend_from_slice(&obs.eef_axis_angle);
    v.extend_from_slice(&obs.gripper);
    v.extend_from_slice(&obs.fixture_qpos);
    for e in &obs.entities {
        v.extend_from_slice(&e.pos);
    }
    v
}

/// Entity ids of the observation's slots.
pub fn entity_ids(obs: &Observation) -> Vec<u32> {
    obs.entities.iter().map(|e| e.entity).collect()
}

/// Rolls the expert out from training initial states `INIT_STATES_PER_TASK + k`, k in
/// `0..inits`, of `task`, and returns one sample per chunk of the successful episodes.
pub fn collect_task(task: &Task, inits: u32, vocab: &Vocab) -> Result<Vec<Sample>, DatasetError> {
    let mut env = Env::new(task)?;
    let instruction = vocab.encode(&task.instruction)?;
    let mut out = Vec::new();
    for k in 0..inits {
        let init = INIT_STATES_PER_TASK + k;
        env.reset(init);
        let mut episode_samples = Vec::new();
        let mut failure: Option<VocabError> = None;
        let outcome = episode::run_episode(&mut env, init as u64, task.suite.max_steps(), |_, obs| {
            let actions = expert::expert_chunk(obs);
            match vocab.encode_cot(&oracle::annotate(obs, &task.instruction)) {
                Ok(cot) => episode_samples.push(Sample {
                    suite: task.suite.name().into(),
                    task: task.index,
                    init,
                    step: obs.step,
                    instruction: instruction.clone(),
                    cot,
                    state: state_vector(obs),
                    entities: entity_ids(obs),
                    actions: actions.to_vec(),
                }),
                Err(e) => failure = Some(e),
            }
            Some(episode::chunk_for(obs, actions))
        });
        if let Some(e) = failure {
            return Err(e.into());
        }
        // Only successful demonstrations teach the task.
        if outcome.is_some_and(|o| o.success) {
            out.extend(episode_samples);
        }
    }
    Ok(out)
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
        if s.state.len() != STATE_DIM || s.actions.len() != CHUNK_LEN || s.entities.len() != MAX_ENTITIES {
            return Err(DatasetError::Parse {
                path: path.display().to_string(),
                line: i + 1,
                message: format!(
                    "expected {STATE_DIM} state values, {MAX_ENTITIES} entities and {CHUNK_LEN} action rows"
                ),
            });
        }
        out.push(s);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cotbus_simulator::{suite, Suite};

    #[test]
    fn collected_chunks_round_trip_and_use_training_states_only() {
        let vocab = Vocab::load_default().unwrap();
        let samples = collect_task(suite::task(Suite::Goal, 7).unwrap(), 2, &vocab).unwrap();
        assert!(!samples.is_empty());
        assert!(samples.iter().all(|s| s.init >= INIT_STATES_PER_TASK && s.state.len() == STATE_DIM));
        assert_eq!(samples[0].cot[0], vocab.special().think);
        let dir = std::env::temp_dir().join(format!("cotbus-ds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("demos.jsonl");
        write_jsonl(&path, &samples).unwrap();
        assert_eq!(read_jsonl(&path).unwrap(), samples);
        // A truncated line is refused with its line number.
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, &text[..text.len() / 2]).unwrap();
        let err = read_jsonl(&path).unwrap_err().to_string();
        assert!(err.contains("demos.jsonl line"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
