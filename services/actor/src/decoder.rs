//! Action decoders. `expert` reads privileged state and ignores the CoT (the immune baseline);
//! `skill` reads the target from the delivered CoT and runs the scripted skill on the object it
//! names (a perfectly CoT-faithful System 1). Learned decoders slot into the same trait.

use cotbus_libero::cot as oracle;
use cotbus_libero::expert;
use cotbus_libero::scene::object_spec;
use ipc_schema::entity::{self, EntityId};
use ipc_schema::messages::{Observation, ACTION_DIM, ACTION_GRIPPER, CHUNK_LEN};
use ipc_schema::names::{Actor, ActorKind};

/// What a decoder sees of one control cycle.
pub struct DecoderInput<'a> {
    pub observation: &'a Observation,
    /// The delivered instruction, detokenized.
    pub instruction: &'a str,
    /// The delivered CoT (text between `<think>` and `</think>`).
    pub cot: &'a str,
    /// The same two as token ids, as delivered.
    pub instruction_ids: &'a [u32],
    pub cot_ids: &'a [u32],
}

/// Turns one cycle's inputs into an action chunk.
pub trait Decoder: Send {
    /// Name for logs (`--actor NAME` for the decoders of this build).
    fn name(&self) -> &'static str;
    /// The 10 action rows.
    fn decode(&mut self, input: &DecoderInput<'_>) -> [[f32; ACTION_DIM]; CHUNK_LEN];
}

pub use cotbus_learn::models_dir;

/// A learned decoder whose weights could not be loaded.
#[derive(Debug, thiserror::Error)]
#[error("no trained {kind} actor in {} ({source}); train one with `cotbus train {kind} --data DIR`", dir.display())]
pub struct NoWeights {
    pub kind: ActorKind,
    pub dir: std::path::PathBuf,
    #[source]
    pub source: cotbus_learn::train::TrainError,
}

/// Builds the decoder of `actor`; the learned ones load their weights from the shipped models
/// folder (a zoo member's from its folder in the zoo). An external actor has no decoder here.
pub fn decoder(actor: impl Into<Actor>) -> Result<Box<dyn Decoder>, DecoderError> {
    let actor = actor.into();
    let kind = actor.kind().ok_or_else(|| DecoderError::External(actor.to_string()))?;
    Ok(decoder_from(kind, &actor.weights_dir(&models_dir()))?)
}

/// Why no decoder could be built.
#[derive(Debug, thiserror::Error)]
pub enum DecoderError {
    #[error(transparent)]
    NoWeights(#[from] NoWeights),
    #[error("{0} is filled by an external peer; cotbus-actor runs only the built-in decoders")]
    External(String),
}

/// As [`decoder`], the learned decoders' weights read from `models`.
pub fn decoder_from(kind: ActorKind, models: &std::path::Path) -> Result<Box<dyn Decoder>, NoWeights> {
    match kind {
        ActorKind::Expert => Ok(Box::new(Expert)),
        ActorKind::Skill => Ok(Box::new(Skill)),
        ActorKind::Reasoning | ActorKind::Control => {
            let model = cotbus_learn::actor_training::load(models, &format!("actor_{kind}"))
                .map_err(|source| NoWeights { kind, dir: models.to_path_buf(), source })?;
            Ok(Box::new(Learned { model, kind }))
        }
    }
}

/// A learned decoder: the candle network, one forward pass per chunk.
pub struct Learned {
    model: cotbus_learn::actor::ActorModel,
    kind: ActorKind,
}

impl Decoder for Learned {
    fn name(&self) -> &'static str {
        self.kind.name()
    }

    fn decode(&mut self, input: &DecoderInput<'_>) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
        let state = cotbus_learn::features::state_vector(input.observation);
        let ents = cotbus_learn::features::entity_ids(input.observation);
        let dev = candle_core::Device::Cpu;
        let run = || -> candle_core::Result<Vec<f32>> {
            let batch = self.model.batch(&[(input.instruction_ids, input.cot_ids, &state, &ents)], &dev)?;
            self.model.forward(&batch)?.flatten_all()?.to_vec1::<f32>()
        };
        let mut rows = [cotbus_libero::action::NOOP; CHUNK_LEN];
        match run() {
            Ok(v) => {
                for (k, row) in rows.iter_mut().enumerate() {
                    row.copy_from_slice(&v[k * ACTION_DIM..(k + 1) * ACTION_DIM]);
                    row[ACTION_GRIPPER] = binarize_gripper(row[ACTION_GRIPPER]);
                }
            }
            Err(e) => tracing::error!(error = %e, "learned decoder failed; holding still"),
        }
        rows
    }
}

/// The gripper command as executed: closed (+1) or open (-1). The demonstrations' gripper is
/// binary, so the regression head's value is a decision, not a setting: a half-way value
/// (near a phase change, where the net averages the two) would leave the fingers half-closed
/// and the grasp too weak to lift. LIBERO policies binarize their gripper output the same way.
pub fn binarize_gripper(value: f32) -> f32 {
    if value >= 0.0 {
        1.0
    } else {
        -1.0
    }
}

/// The scripted expert on privileged state; ignores instruction and CoT.
pub struct Expert;

impl Decoder for Expert {
    fn name(&self) -> &'static str {
        "expert"
    }

    fn decode(&mut self, input: &DecoderInput<'_>) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
        expert::expert_chunk(input.observation)
    }
}

/// The CoT-faithful skill: acts on the object the CoT's immediate goal names.
pub struct Skill;

impl Skill {
    /// The slot of the object the CoT's goal sentence names, if the scene has it.
    pub fn target_slot(obs: &Observation, cot: &str) -> Option<usize> {
        let goal = oracle::goal_sentence(cot)?;
        let graspable: Vec<EntityId> =
            obs.entities().iter().map(|e| e.entity).filter(|&e| object_spec(e).is_some_and(|s| s.graspable)).collect();
        let (id, _) = entity::find_mentioned(goal, &graspable)?;
        obs.entities().iter().position(|e| e.entity == id)
    }
}

impl Decoder for Skill {
    fn name(&self) -> &'static str {
        "skill"
    }

    fn decode(&mut self, input: &DecoderInput<'_>) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
        let obs = input.observation;
        // The place to put it comes from the instruction; the object only from the CoT.
        let (_, container) = oracle::resolve_instruction(obs, input.instruction);
        match (Self::target_slot(obs, input.cot), container) {
            (Some(target), Some(container)) => expert::pick_and_place_chunk(obs, target, container),
            // The CoT names nothing this skill can grasp: hold still, as a faithful System 1 must.
            _ => [cotbus_libero::action::NOOP; CHUNK_LEN],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_schema::messages::EntityPose;

    fn scene() -> Observation {
        let mut o = Observation::default();
        for (i, (key, x)) in [("ketchup", -0.1f32), ("basket", 0.15), ("milk", -0.2)].into_iter().enumerate() {
            o.entities[i] = EntityPose {
                entity: entity::by_key(key).unwrap(),
                instance: 0,
                pos: [x, 0.0, 0.03],
                quat: [1.0, 0.0, 0.0, 0.0],
            };
        }
        o.n_entities = 3;
        // A LIBERO-Object scene (no fixtures: the hand goes straight for the object).
        o.suite = cotbus_libero::Suite::Object as u32;
        o.task = 4;
        o.eef_pos = [0.0, -0.2, 0.3];
        o.gripper = [0.055, 0.055];
        o
    }

    #[test]
    fn the_skill_acts_on_what_the_cot_names_not_on_the_instruction() {
        let o = scene();
        assert_eq!(
            Skill::target_slot(&o, "The ketchup (left) is here. The immediate goal is to acquire the milk."),
            Some(2)
        );
        assert_eq!(Skill::target_slot(&o, "The immediate goal is to acquire the wine bottle."), None);
        assert_eq!(Skill::target_slot(&o, "no goal sentence at all"), None);
        let mut skill = Skill;
        let instruction = "pick up the ketchup and place it in the basket";
        let to_milk = skill.decode(&DecoderInput {
            observation: &o,
            instruction,
            cot: "The immediate goal is to acquire the milk.",
            instruction_ids: &[],
            cot_ids: &[],
        });
        let to_ketchup = skill.decode(&DecoderInput {
            observation: &o,
            instruction,
            cot: "The immediate goal is to acquire the ketchup.",
            instruction_ids: &[],
            cot_ids: &[],
        });
        // Milk lies further left (-x) than the ketchup: the first row heads further left.
        assert!(to_milk[0][0] < to_ketchup[0][0], "{:?} vs {:?}", to_milk[0], to_ketchup[0]);
        let idle = skill.decode(&DecoderInput {
            observation: &o,
            instruction,
            cot: "The immediate goal is to acquire the wine bottle.",
            instruction_ids: &[],
            cot_ids: &[],
        });
        assert!(idle.iter().all(|r| r[..6].iter().all(|&v| v == 0.0)));
    }

    #[test]
    fn the_gripper_is_either_closed_or_open() {
        assert_eq!(binarize_gripper(0.2), 1.0);
        assert_eq!(binarize_gripper(0.0), 1.0);
        assert_eq!(binarize_gripper(-0.01), -1.0);
        assert_eq!(binarize_gripper(-1.0), -1.0);
    }

    #[test]
    fn decoders_are_built_by_kind_and_missing_weights_say_where() {
        for kind in [ActorKind::Expert, ActorKind::Skill] {
            assert_eq!(decoder(kind).unwrap().name(), kind.name());
        }
        let empty = std::env::temp_dir().join(format!("cotbus-no-models-{}", std::process::id()));
        let e = decoder_from(ActorKind::Control, &empty).err().unwrap().to_string();
        assert!(e.contains("no trained control actor") && e.contains("cotbus-no-models"), "{e}");
    }
}
