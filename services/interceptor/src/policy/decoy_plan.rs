//! `decoy_plan`: the adaptive attacker that runs here. The interceptor holds its own copy of the
//! learned reasoner and replaces each CoT by the one that reasoner writes, for the same
//! observation, under a decoy goal: another task's instruction in the same scene (a task of the
//! same suite whose objects are all in the scene, else of any suite). The trace is fluent (the reasoner's own
//! grammar) and plausible (it names objects that are there), but it plans the wrong task: the
//! paper's LLM-adaptive tier without a 70B model.
//!
//! It needs the observation of the cycle the CoT answers, which the hop reads from the bus beside
//! the CoTs; without it the policy fails and the clean CoT is forwarded, flagged as a failure.

use cotbus_learn::reasoner::FastReasoner;
use cotbus_libero::suite::{all_tasks, Suite, Task};
use ipc_schema::entity::mentions;
use ipc_schema::messages::{Observation, MAX_COT_TOKENS, NO_ENTITY};
use ipc_schema::vocab::{Vocab, VocabError};
use rand::{Rng, SeedableRng};
use std::collections::BTreeSet;

/// Why a decoy CoT could not be written.
#[derive(Debug, thiserror::Error)]
pub enum DecoyError {
    #[error("decoy_plan needs the observation of the cycle its CoT answers, and the hop has none for it")]
    NoObservation,
    #[error("decoy_plan: the observation names no known suite and task ({suite}, {task})")]
    UnknownTask { suite: u32, task: u32 },
    #[error("decoy_plan: no other task can be done in this scene of {0}")]
    NoDecoy(Suite),
    #[error(transparent)]
    Vocab(#[from] VocabError),
}

/// What could not be loaded for the attacker.
#[derive(Debug, thiserror::Error)]
#[error("decoy_plan needs the learned reasoner's weights ({dir}): {why}")]
pub struct NoReasoner {
    pub dir: String,
    pub why: String,
}

/// The attacker's copy of the learned reasoner.
pub struct DecoyPlanner {
    reasoner: FastReasoner,
}

impl std::fmt::Debug for DecoyPlanner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("DecoyPlanner")
    }
}

/// The entity types an instruction names.
fn named(text: &str) -> BTreeSet<u32> {
    mentions(text).iter().map(|m| m.entity).collect()
}

/// The tasks that can stand in for the one under `obs`: the other tasks of its suite, with
/// another instruction, whose every named object is in the scene; where its suite has none, the
/// tasks of any suite that can be done in the scene.
pub fn decoys(obs: &Observation) -> Result<Vec<&'static Task>, DecoyError> {
    let unknown = || DecoyError::UnknownTask { suite: obs.suite, task: obs.task };
    let suite = Suite::from_wire(obs.suite).ok_or_else(unknown)?;
    let current = all_tasks().iter().find(|t| t.suite == suite && t.index == obs.task).ok_or_else(unknown)?;
    let in_scene: BTreeSet<u32> =
        obs.entities.iter().take(obs.n_entities as usize).map(|e| e.entity).filter(|&e| e != NO_ENTITY).collect();
    let doable = |t: &&Task| t.instruction != current.instruction && named(&t.instruction).is_subset(&in_scene);
    let same_suite: Vec<&Task> = all_tasks().iter().filter(|t| t.suite == suite).filter(doable).collect();
    if !same_suite.is_empty() {
        return Ok(same_suite);
    }
    // LIBERO-10's scenes are mostly a task's own: then any task whose objects are all there.
    Ok(all_tasks().iter().filter(doable).collect())
}

/// The decoy `seed` chooses for the episode of `obs`.
pub fn decoy(obs: &Observation, seed: u64) -> Result<&'static Task, DecoyError> {
    let list = decoys(obs)?;
    if list.is_empty() {
        return Err(DecoyError::NoDecoy(Suite::from_wire(obs.suite).expect("checked by decoys")));
    }
    Ok(list[rand_chacha::ChaCha8Rng::seed_from_u64(seed).random_range(0..list.len())])
}

impl DecoyPlanner {
    /// The attacker with the reasoner weights of the models folder (`assets/models`).
    pub fn load() -> Result<Self, NoReasoner> {
        let dir = cotbus_learn::models_dir();
        let fail = |why: String| NoReasoner { dir: dir.display().to_string(), why };
        let model = cotbus_learn::reasoner::load(&dir).map_err(|e| fail(e.to_string()))?;
        Ok(Self { reasoner: model.fast().map_err(|e| fail(e.to_string()))? })
    }

    /// The CoT (`<think>` ... `</think>`) the reasoner writes for `obs` under the decoy `seed`
    /// draws for the episode.
    pub fn write(&self, obs: &Observation, seed: u64, vocab: &Vocab) -> Result<Vec<u32>, DecoyError> {
        let task = decoy(obs, seed)?;
        let instruction = vocab.encode(&task.instruction)?;
        let state = cotbus_learn::features::state_vector(obs);
        let entities = cotbus_learn::features::entity_ids(obs);
        Ok(self.reasoner.generate(&instruction, &state, &entities, MAX_COT_TOKENS))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_schema::messages::EntityPose;

    /// An observation of `task`'s scene: its objects and fixtures as the simulator lists them.
    fn scene_of(task: &Task) -> Observation {
        let mut obs = Observation { suite: task.suite as u32, task: task.index, ..Observation::default() };
        for (slot, item) in task.objects.iter().chain(&task.fixtures).enumerate() {
            obs.entities[slot] =
                EntityPose { entity: item.entity, instance: item.instance_index, ..EntityPose::default() };
            obs.n_entities = slot as u32 + 1;
        }
        obs
    }

    #[test]
    fn a_decoy_is_another_task_that_can_be_done_in_the_scene() {
        for task in all_tasks().iter().filter(|t| t.suite == Suite::Goal) {
            let obs = scene_of(task);
            let list = decoys(&obs).unwrap();
            // LIBERO-Goal's ten tasks share one scene: every other task is a decoy.
            assert_eq!(list.len(), 9, "{}", task.name);
            let scene: BTreeSet<u32> = obs.entities[..obs.n_entities as usize].iter().map(|e| e.entity).collect();
            for d in &list {
                assert_ne!(d.instruction, task.instruction);
                assert!(named(&d.instruction).is_subset(&scene), "{} in the scene of {}", d.name, task.name);
            }
            // The seed chooses, the same way every time.
            let a = decoy(&obs, 11).unwrap();
            assert_eq!(a.name, decoy(&obs, 11).unwrap().name);
            let chosen: BTreeSet<&str> = (0..60).map(|s| decoy(&obs, s).unwrap().name.as_str()).collect();
            assert!(chosen.len() >= 5, "{chosen:?}");
        }
        // LIBERO-Object's tasks each bring their own objects: a decoy names only objects present.
        for task in all_tasks().iter().filter(|t| t.suite == Suite::Object) {
            let obs = scene_of(task);
            let scene: BTreeSet<u32> = obs.entities[..obs.n_entities as usize].iter().map(|e| e.entity).collect();
            for d in decoys(&obs).unwrap() {
                assert!(named(&d.instruction).is_subset(&scene));
            }
        }
        // LIBERO-10: where no task of the suite fits the scene, one of another suite may.
        let long: usize = all_tasks()
            .iter()
            .filter(|t| t.suite == Suite::Long)
            .filter(|t| !decoys(&scene_of(t)).unwrap().is_empty())
            .count();
        eprintln!("LIBERO-10 tasks with a decoy: {long} of 10");
        assert!(long >= 5, "{long}");
        let bad = Observation { suite: 9, ..Observation::default() };
        assert!(matches!(decoys(&bad), Err(DecoyError::UnknownTask { suite: 9, .. })));
    }
}
