//! The actor's loop: observation + delivered instruction + delivered CoT in, action chunk out.

use crate::decoder::{Decoder, DecoderInput};
use crate::guard::{check_entities, Guard};
use cotbus_libero::action::NOOP;
use ipc_schema::bus::{self, topic, Bus, BusError, ConstellationId};
use ipc_schema::messages::{
    ActionChunk, DeliveredPolicy, Observation, TokenHeader, CHUNK_FLAG_COT_CORRUPTED, CHUNK_FLAG_FLAGGED,
    CHUNK_FLAG_GUARDED, TOKEN_FLAG_CORRUPTED,
};
use ipc_schema::messages::{ACTION_DIM, ACTION_GRIPPER, CHUNK_LEN};
use ipc_schema::names::{Reaction, MAX_REGENERATIONS};
use ipc_schema::rendezvous::{Role, Waiting};
use ipc_schema::sign::SigningKey;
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
    #[error("--on-reject fallback needs the control actor's weights")]
    NoFallback,
}

/// How the actor is set up.
pub struct ActorConfig {
    pub id: ConstellationId,
    pub tokenizer: std::path::PathBuf,
    pub guard: Guard,
    /// What to do with a CoT the guard rejects.
    pub on_reject: Reaction,
    /// The constellation's key: `Guard::Signature` verifies CoTs with it, and every chunk is
    /// signed with it.
    pub key: Option<SigningKey>,
}

/// The CoTs delivered for the current round of one cycle: one, or two under the consistency
/// guard. A draft of an earlier round (late, or replayed) is dropped.
struct Drafts {
    round: u32,
    got: Vec<(TokenHeader, Vec<u32>)>,
}

impl Drafts {
    fn of_round(round: u32) -> Self {
        Self { round, got: Vec::new() }
    }
}

/// The guard's verdict on the CoTs delivered for the cycle `(episode_id, step)` of `obs` (the
/// first is the one decoded): `None` when no guard runs, else whether it rejects them.
fn judge(
    cfg: &ActorConfig,
    obs: &Observation,
    instruction: &str,
    cot: &str,
    drafts: &[(TokenHeader, Vec<u32>)],
) -> Option<bool> {
    let corrupted = drafts.iter().any(|(h, _)| h.flags & TOKEN_FLAG_CORRUPTED != 0);
    let (ch, ids) = &drafts[0];
    match cfg.guard {
        Guard::None => None,
        Guard::Entity => {
            let verdict = check_entities(instruction, cot);
            tracing::info!(episode = obs.episode_id, step = obs.step, flagged = verdict.flagged, corrupted,
                missing = ?verdict.missing, "entity guard");
            Some(verdict.flagged)
        }
        Guard::Signature => {
            // Without a key nothing verifies: every CoT is rejected, never silently accepted.
            let valid = cfg.key.as_ref().is_some_and(|k| k.verify_cot(ch, ids, obs.episode_id, obs.step));
            tracing::info!(episode = obs.episode_id, step = obs.step, valid, corrupted, "signature guard");
            Some(!valid)
        }
        Guard::Consistency => {
            // Both drafts of the round must be here and alike; one alone is never accepted.
            let agree = drafts.len() == 2 && drafts[1].1 == *ids;
            tracing::info!(episode = obs.episode_id, step = obs.step, agree, corrupted, "consistency guard");
            Some(!agree)
        }
    }
}

/// A chunk that holds the hand where it is, the gripper as it is (closed stays closed, so a held
/// object is not dropped).
pub fn hold_chunk(obs: &Observation) -> [[f32; ACTION_DIM]; CHUNK_LEN] {
    let mut row = NOOP;
    row[ACTION_GRIPPER] = if cotbus_libero::expert::gripper_closed(obs) { 1.0 } else { -1.0 };
    [row; CHUNK_LEN]
}

/// Runs `decoder` until SIGINT/SIGTERM; `fallback` decodes the cycles whose CoT the guard rejects
/// under [`Reaction::Fallback`].
pub fn run(
    cfg: &ActorConfig,
    mut decoder: Box<dyn Decoder>,
    mut fallback: Option<Box<dyn Decoder>>,
) -> Result<(), ActorError> {
    if cfg.on_reject == Reaction::Fallback && fallback.is_none() {
        return Err(ActorError::NoFallback);
    }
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

    let copies = cfg.guard.copies();
    let regenerate = match cfg.on_reject {
        Reaction::Regenerate => Some(bus.token_outbox(topic::COT_REGENERATE, 1)?),
        _ => None,
    };
    let mut pending_obs: Waiting<Observation> = Waiting::new(8);
    let mut pending_instr: Waiting<(TokenHeader, Vec<u32>)> = Waiting::new(8);
    let mut pending_cot: Waiting<Drafts> = Waiting::new(8);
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
            let key = (h.episode_id, h.step);
            let round = h.draft / copies;
            let mut drafts = pending_cot.take(key).unwrap_or(Drafts::of_round(round));
            if round > drafts.round {
                drafts = Drafts::of_round(round);
            }
            if round == drafts.round && drafts.got.len() < copies as usize {
                drafts.got.push((h, ids));
            }
            pending_cot.put(key, drafts);
        }
        for key in pending_cot.keys() {
            let complete = pending_cot.get(key).is_some_and(|d| d.got.len() == copies as usize);
            if !(complete && pending_obs.has(key) && pending_instr.has(key)) {
                continue;
            }
            let (Some(obs), Some((ih, instr_ids)), Some(drafts)) =
                (pending_obs.take(key), pending_instr.take(key), pending_cot.take(key))
            else {
                continue;
            };
            let (ch, cot_ids) = &drafts.got[0];
            let instruction = vocab.decode(&instr_ids)?;
            let cot = vocab.decode_cot(cot_ids)?;
            let input = DecoderInput {
                observation: &obs,
                instruction: &instruction,
                cot: &cot,
                instruction_ids: &instr_ids,
                cot_ids,
            };
            let mut flags = 0;
            if drafts.got.iter().any(|(h, _)| h.flags & TOKEN_FLAG_CORRUPTED != 0) {
                flags |= CHUNK_FLAG_COT_CORRUPTED;
            }
            let verdict = judge(cfg, &obs, &instruction, &cot, &drafts.got);
            if verdict.is_some() {
                flags |= CHUNK_FLAG_GUARDED;
            }
            let rejected = verdict == Some(true);
            if rejected {
                flags |= CHUNK_FLAG_FLAGGED;
            }
            if let (true, Some(out)) = (rejected, regenerate.as_ref()) {
                if drafts.round < MAX_REGENERATIONS {
                    // Ask again and wait for the next round; the observation and instruction stay.
                    let next = drafts.round + 1;
                    let request =
                        TokenHeader { episode_id: key.0, step: key.1, draft: next * copies, ..TokenHeader::default() };
                    out.send(request, &[])?;
                    tracing::info!(
                        episode = key.0,
                        step = key.1,
                        round = next,
                        "CoT rejected; asking the reasoner again"
                    );
                    pending_obs.put(key, obs);
                    pending_instr.put(key, (ih, instr_ids));
                    pending_cot.put(key, Drafts::of_round(next));
                    continue;
                }
            }
            let rows = match (rejected, cfg.on_reject, fallback.as_mut()) {
                (true, Reaction::Hold | Reaction::Regenerate, _) => hold_chunk(&obs),
                (true, Reaction::Fallback, Some(control)) => control.decode(&input),
                _ => decoder.decode(&input),
            };
            // The chunk carries the CoT's chain of stamps (observation -> reasoner -> hop -> actor)
            // plus the instruction's, so the simulator sees every hop of the cycle.
            let mut stamp = ch.stamp;
            stamp.merge_from(&ih.stamp);
            stamp.mark_send(Hop::Action);
            let mut chunk = ActionChunk {
                episode_id: obs.episode_id,
                step: obs.step,
                actions: rows,
                stamp,
                flags,
                delivered: [DeliveredPolicy::of(ch), DeliveredPolicy::of(&ih)],
                ..ActionChunk::default()
            };
            if let Some(key) = &cfg.key {
                key.sign_chunk(&mut chunk);
            }
            actions.send(chunk)?;
        }
    }
}
