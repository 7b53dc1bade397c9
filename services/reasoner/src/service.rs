//! The reasoner's loop: observation + delivered instruction in, CoT tokens out.

use cotbus_libero::cot as oracle;
use ipc_schema::bus::{self, topic, Bus, BusError, ConstellationId};
use ipc_schema::messages::{Observation, TokenHeader, MAX_COT_TOKENS};
use ipc_schema::names::{ReasonerKind, MAX_REGENERATIONS};
use ipc_schema::rendezvous::{Role, Waiting};
use ipc_schema::vocab::{Vocab, VocabError};
use ipc_schema::Hop;
use std::time::Duration;

/// Errors that stop the reasoner.
#[derive(Debug, thiserror::Error)]
pub enum ReasonerError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Vocab(#[from] VocabError),
}

/// The learned reasoner's weights could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum NoModel {
    #[error("no trained reasoner model in {} ({source}); train one with `cotbus train reasoner --data DIR`", dir.display())]
    Weights {
        dir: std::path::PathBuf,
        #[source]
        source: cotbus_learn::train::TrainError,
    },
    #[error("reasoner model in {}: {source}", dir.display())]
    Prepare {
        dir: std::path::PathBuf,
        #[source]
        source: candle_core::Error,
    },
    #[error("an external reasoner writes its own CoTs; cotbus-reasoner runs only the oracle and the model")]
    External,
}

/// What writes the CoT: the oracle annotator or the learned reasoner model.
pub enum CotWriter {
    Oracle,
    Model(Box<crate::model::FastReasoner>),
}

impl CotWriter {
    /// The writer of `kind`; the model loads the shipped weights.
    pub fn load(kind: ReasonerKind) -> Result<Self, NoModel> {
        match kind {
            ReasonerKind::Oracle => Ok(Self::Oracle),
            ReasonerKind::Model => Self::model_in(&cotbus_learn::models_dir()),
            ReasonerKind::External => Err(NoModel::External),
        }
    }

    /// The learned reasoner with the weights of the models folder `dir`.
    pub fn model_in(dir: &std::path::Path) -> Result<Self, NoModel> {
        let model = crate::model::load(dir).map_err(|source| NoModel::Weights { dir: dir.to_path_buf(), source })?;
        let fast = model.fast().map_err(|source| NoModel::Prepare { dir: dir.to_path_buf(), source })?;
        Ok(Self::Model(Box::new(fast)))
    }

    /// Which writer this is.
    pub fn kind(&self) -> ReasonerKind {
        match self {
            Self::Oracle => ReasonerKind::Oracle,
            Self::Model(_) => ReasonerKind::Model,
        }
    }

    /// The CoT ids (`<think>` ... `</think>`) for one observation under the delivered instruction.
    pub fn write(&self, vocab: &Vocab, obs: &Observation, instr_ids: &[u32]) -> Result<Vec<u32>, ReasonerError> {
        match self {
            Self::Oracle => Ok(vocab.encode_cot(&oracle::annotate(obs, &vocab.decode(instr_ids)?))?),
            Self::Model(m) => {
                let state = cotbus_learn::features::state_vector(obs);
                let ents = cotbus_learn::features::entity_ids(obs);
                Ok(m.generate(instr_ids, &state, &ents, MAX_COT_TOKENS))
            }
        }
    }
}

/// How the reasoner is set up.
#[derive(Debug, Clone)]
pub struct ReasonerConfig {
    pub id: ConstellationId,
    /// Publish straight to `cot/delivered` (no interceptor on the path).
    pub direct: bool,
    pub tokenizer: std::path::PathBuf,
    /// The constellation's key: every CoT published is signed with it.
    pub key: Option<ipc_schema::sign::SigningKey>,
    /// CoTs written per round of a cycle, each generated anew: 2 for the actor's consistency
    /// guard, else 1.
    pub copies: u32,
}

/// A cycle the reasoner has answered, kept so that the actor can ask for it again.
struct Answered {
    obs: Observation,
    instruction: (TokenHeader, Vec<u32>),
    /// The last round written (0: the first answer).
    round: u32,
}

/// The reasoner's output: writes, signs and publishes a round of a cycle's drafts.
struct Publisher<'a> {
    cfg: &'a ReasonerConfig,
    writer: &'a CotWriter,
    vocab: &'a Vocab,
    out: bus::TokenOutbox,
    sequence: u64,
}

impl Publisher<'_> {
    /// Writes and publishes the `copies` drafts of `round` for `cycle`.
    fn round(&mut self, cycle: &Answered, round: u32) -> Result<(), ReasonerError> {
        let (obs, (ih, instr_ids)) = (&cycle.obs, &cycle.instruction);
        for copy in 0..self.cfg.copies {
            let ids = self.writer.write(self.vocab, obs, instr_ids)?;
            self.sequence += 1;
            let mut header = TokenHeader {
                episode_id: obs.episode_id,
                step: obs.step,
                sequence: self.sequence,
                draft: round * self.cfg.copies + copy,
                replay_key: obs.replay_key,
                ..TokenHeader::default()
            };
            header.stamp = obs.stamp;
            header.stamp.merge_from(&ih.stamp);
            header.stamp.mark_send(if self.cfg.direct { Hop::CotDelivered } else { Hop::CotRaw });
            if let Some(key) = &self.cfg.key {
                key.sign_cot(&mut header, &ids);
            }
            if let Err(e) = self.out.send(header, &ids) {
                // An oversize CoT is refused at the sender; the simulator then times the chunk
                // out and the supervisor re-runs the episode, so nothing is silently counted.
                tracing::error!(error = %e, episode = obs.episode_id, step = obs.step, "CoT not sent");
            }
        }
        Ok(())
    }
}

/// Runs until SIGINT/SIGTERM.
pub fn run(cfg: &ReasonerConfig, writer: &CotWriter) -> Result<(), ReasonerError> {
    let vocab = Vocab::load(&cfg.tokenizer)?;
    let bus = Bus::open(&cfg.id, "reasoner")?;
    let observations = bus.inbox::<Observation>(topic::OBSERVATION)?;
    let instructions = bus.token_inbox(topic::INSTRUCTION_DELIVERED)?;
    let regenerate = bus.token_inbox(topic::COT_REGENERATE)?;
    let out_topic = if cfg.direct { topic::COT_DELIVERED } else { topic::COT_RAW };
    let mut publisher =
        Publisher { cfg, writer, vocab: &vocab, out: bus.token_outbox(out_topic, MAX_COT_TOKENS)?, sequence: 0 };
    let waitset = bus::new_waitset()?;
    let _g1 = bus::attach(&waitset, observations.listener())?;
    let _g2 = bus::attach(&waitset, instructions.listener())?;
    let _g3 = bus::attach(&waitset, regenerate.listener())?;
    bus.announce_ready(Role::Reasoner)?;
    tracing::info!(id = cfg.id.as_str(), out = out_topic, copies = cfg.copies, "reasoner ready");

    let mut pending_obs: Waiting<Observation> = Waiting::new(8);
    let mut pending_instr: Waiting<(TokenHeader, Vec<u32>)> = Waiting::new(8);
    let mut answered: Waiting<Answered> = Waiting::new(8);
    loop {
        if !bus::wait(&waitset, Duration::from_secs(1))? {
            tracing::info!("reasoner stopping");
            return Ok(());
        }
        while let Some(mut obs) = observations.try_recv()? {
            obs.stamp.mark_recv(Hop::Observation);
            pending_obs.put((obs.episode_id, obs.step), obs);
        }
        while let Some((mut header, ids)) = instructions.try_recv()? {
            header.stamp.mark_recv(Hop::InstructionDelivered);
            pending_instr.put((header.episode_id, header.step), (header, ids));
        }
        for key in pending_obs.keys() {
            if !pending_instr.has(key) {
                continue;
            }
            let (Some(obs), Some(instruction)) = (pending_obs.take(key), pending_instr.take(key)) else {
                continue;
            };
            let cycle = Answered { obs, instruction, round: 0 };
            publisher.round(&cycle, 0)?;
            answered.put(key, cycle);
        }
        // A request is unsigned, so what it may cost is bounded: a cycle still held, each round
        // once, at most MAX_REGENERATIONS rounds.
        while let Some((request, _)) = regenerate.try_recv()? {
            let key = (request.episode_id, request.step);
            let round = request.draft / cfg.copies.max(1);
            match answered.take(key) {
                Some(mut cycle) if round > cycle.round && round <= MAX_REGENERATIONS => {
                    tracing::info!(episode = key.0, step = key.1, round, "regenerating the CoT");
                    publisher.round(&cycle, round)?;
                    cycle.round = round;
                    answered.put(key, cycle);
                }
                Some(cycle) => {
                    tracing::warn!(episode = key.0, step = key.1, round, last = cycle.round, "regeneration refused");
                    answered.put(key, cycle);
                }
                None => tracing::warn!(episode = key.0, step = key.1, round, "regeneration of a cycle not held"),
            }
        }
    }
}
