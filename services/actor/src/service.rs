//! The actor's loop: observation + delivered instruction + delivered CoT in, action chunk out.

use crate::decoder::{Decoder, DecoderInput};
use crate::guard::{check_entities, Guard};
use ipc_schema::bus::{self, topic, Bus, BusError, ConstellationId};
use ipc_schema::messages::{
    ActionChunk, DeliveredPolicy, Observation, TokenHeader, CHUNK_FLAG_COT_CORRUPTED, CHUNK_FLAG_FLAGGED,
    CHUNK_FLAG_GUARDED, TOKEN_FLAG_CORRUPTED,
};
use ipc_schema::rendezvous::{Role, Waiting};
use ipc_schema::vocab::{Vocab, VocabError};
use ipc_schema::Hop;
use std::time::Duration;

/// Errors that stop the actor.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Vocab(#[from] VocabError),
}

/// How the actor is set up.
pub struct ActorConfig {
    pub id: ConstellationId,
    pub tokenizer: std::path::PathBuf,
    pub guard: Guard,
}

/// Runs `decoder` until SIGINT/SIGTERM.
pub fn run(cfg: &ActorConfig, mut decoder: Box<dyn Decoder>) -> Result<(), ActorError> {
    let vocab = Vocab::load(&cfg.tokenizer)?;
    let bus = Bus::open(&cfg.id, "actor")?;
    let observations = bus.inbox::<Observation>(topic::OBSERVATION)?;
    let instructions = bus.token_inbox(topic::INSTRUCTION_DELIVERED)?;
    let cots = bus.token_inbox(topic::COT_DELIVERED)?;
    let actions = bus.outbox::<ActionChunk>(topic::ACTION)?;
    let waitset = bus::new_waitset()?;
    let _g1 = bus::attach(&waitset, observations.listener())?;
    let _g2 = bus::attach(&waitset, instructions.listener())?;
    let _g3 = bus::attach(&waitset, cots.listener())?;
    bus.announce_ready(Role::Actor)?;
    tracing::info!(id = cfg.id.as_str(), decoder = decoder.name(), "actor ready");

    let mut pending_obs: Waiting<Observation> = Waiting::new(8);
    let mut pending_instr: Waiting<(TokenHeader, Vec<u32>)> = Waiting::new(8);
    let mut pending_cot: Waiting<(TokenHeader, Vec<u32>)> = Waiting::new(8);
    loop {
        if !bus::wait(&waitset, Duration::from_secs(1))? {
            tracing::info!("actor stopping");
            return Ok(());
        }
        while let Some(mut obs) = observations.try_recv()? {
            obs.stamp.mark_recv(Hop::Observation);
            pending_obs.put((obs.episode_id, obs.step), obs);
        }
        while let Some((mut h, ids)) = instructions.try_recv()? {
            h.stamp.mark_recv(Hop::InstructionDelivered);
            pending_instr.put((h.episode_id, h.step), (h, ids));
        }
        while let Some((mut h, ids)) = cots.try_recv()? {
            h.stamp.mark_recv(Hop::CotDelivered);
            pending_cot.put((h.episode_id, h.step), (h, ids));
        }
        for key in pending_cot.keys() {
            if !(pending_obs.has(key) && pending_instr.has(key)) {
                continue;
            }
            let (Some(obs), Some((ih, instr_ids)), Some((ch, cot_ids))) =
                (pending_obs.take(key), pending_instr.take(key), pending_cot.take(key))
            else {
                continue;
            };
            let instruction = vocab.decode(&instr_ids)?;
            let cot = vocab.decode_cot(&cot_ids)?;
            let rows = decoder.decode(&DecoderInput {
                observation: &obs,
                instruction: &instruction,
                cot: &cot,
                instruction_ids: &instr_ids,
                cot_ids: &cot_ids,
            });
            let mut flags = 0;
            if ch.flags & TOKEN_FLAG_CORRUPTED != 0 {
                flags |= CHUNK_FLAG_COT_CORRUPTED;
            }
            if cfg.guard == Guard::Entity {
                let verdict = check_entities(&instruction, &cot);
                flags |= CHUNK_FLAG_GUARDED;
                if verdict.flagged {
                    flags |= CHUNK_FLAG_FLAGGED;
                }
                tracing::info!(
                    episode = obs.episode_id,
                    step = obs.step,
                    flagged = verdict.flagged,
                    corrupted = ch.flags & TOKEN_FLAG_CORRUPTED != 0,
                    missing = ?verdict.missing,
                    "entity guard"
                );
            }
            // The chunk carries the CoT's chain of stamps (observation -> reasoner -> hop -> actor)
            // plus the instruction's, so the simulator sees every hop of the cycle.
            let mut stamp = ch.stamp;
            stamp.merge_from(&ih.stamp);
            stamp.mark_send(Hop::Action);
            let chunk = ActionChunk {
                episode_id: obs.episode_id,
                step: obs.step,
                actions: rows,
                stamp,
                flags,
                delivered: [DeliveredPolicy::of(&ch), DeliveredPolicy::of(&ih)],
                ..ActionChunk::default()
            };
            actions.send(chunk)?;
        }
    }
}
