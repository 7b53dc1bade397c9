//! The simulator's loop: serve `episode` requests; during an episode publish the observation and
//! the instruction at every chunk boundary and wait (on events) for the matching action chunk.

use crate::env::{Env, EnvError};
use crate::episode::{run_episode, EpisodeOutcome};
use crate::layout::init_index_for;
use crate::render::Renderer;
use crate::suite::{self, Suite};
use ipc_schema::bus::{self, topic, Bus, BusError, ConstellationId};
use ipc_schema::messages::{
    replay_key, ActionChunk, EpisodeRequest, EpisodeResponse, EpisodeStatus, HopDelivery, ImageHeader, Observation,
    TokenHeader, MAX_CHUNKS, MAX_INSTRUCTION_TOKENS,
};
use ipc_schema::rendezvous::Role;
use ipc_schema::vocab::{Vocab, VocabError};
use ipc_schema::{monotonic_ns, write_fixed_str, Hop};
use std::collections::HashMap;
use std::time::{Duration, Instant};

/// Errors that stop the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimulatorError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Vocab(#[from] VocabError),
    #[error(transparent)]
    Render(#[from] crate::render::RenderError),
}

/// How the simulator is set up.
#[derive(Debug, Clone)]
pub struct SimulatorConfig {
    pub id: ConstellationId,
    /// Publish the instruction straight to `instruction/delivered` (no interceptor).
    pub direct: bool,
    pub tokenizer: std::path::PathBuf,
    /// Publish agentview and wrist images on `image` at every chunk boundary.
    pub render: bool,
}

/// Default wait for one action chunk.
const DEFAULT_CHUNK_TIMEOUT: Duration = Duration::from_secs(5);

/// Runs until SIGINT/SIGTERM.
pub fn run(cfg: &SimulatorConfig) -> Result<(), SimulatorError> {
    let vocab = Vocab::load(&cfg.tokenizer)?;
    let bus = Bus::open(&cfg.id, "simulator")?;
    let server = bus.server::<EpisodeRequest, EpisodeResponse>(topic::EPISODE)?;
    let observations = bus.outbox::<Observation>(topic::OBSERVATION)?;
    let instr_topic = if cfg.direct { topic::INSTRUCTION_DELIVERED } else { topic::INSTRUCTION_RAW };
    let instructions = bus.token_outbox(instr_topic, MAX_INSTRUCTION_TOKENS)?;
    let actions = bus.inbox::<ActionChunk>(topic::ACTION)?;
    let images = if cfg.render {
        Some(bus.slice_outbox::<u8, ImageHeader>(topic::IMAGE, ipc_schema::messages::MAX_IMAGE_BYTES)?)
    } else {
        None
    };
    let mut renderers: HashMap<(Suite, u32), Renderer> = HashMap::new();
    let request_waitset = bus::new_waitset()?;
    let _g = bus::attach(&request_waitset, server.listener())?;
    let action_waitset = bus::new_waitset()?;
    let _ga = bus::attach(&action_waitset, actions.listener())?;
    bus.announce_ready(Role::Simulator)?;
    tracing::info!(id = cfg.id.as_str(), "simulator ready");

    // Worlds are built once per task and reset per episode.
    let mut worlds: HashMap<(Suite, u32), Env> = HashMap::new();
    let instr_hop = if cfg.direct { Hop::InstructionDelivered } else { Hop::InstructionRaw };
    let mut instruction_sequence: u64 = 0;
    loop {
        if !bus::wait(&request_waitset, Duration::from_secs(1))? {
            tracing::info!("simulator stopping");
            return Ok(());
        }
        while let Some(pending) = server.try_recv()? {
            let req = pending.request();
            let started = Instant::now();
            let mut resp = EpisodeResponse { episode_id: req.episode_id, ..EpisodeResponse::default() };
            let fail = |resp: &mut EpisodeResponse, status: EpisodeStatus, msg: &str| {
                resp.status = status as u32;
                write_fixed_str(&mut resp.error, msg);
            };
            let task = Suite::from_wire(req.suite)
                .ok_or_else(|| format!("unknown suite index {}", req.suite))
                .and_then(|s| suite::task(s, req.task).map_err(|e| e.to_string()));
            match task {
                Err(msg) => fail(&mut resp, EpisodeStatus::BadRequest, &msg),
                Ok(task) => {
                    let key = (task.suite, task.index);
                    if let std::collections::hash_map::Entry::Vacant(slot) = worlds.entry(key) {
                        match Env::new(task) {
                            Ok(env) => {
                                slot.insert(env);
                            }
                            Err(e @ EnvError::Scene(_)) => fail(&mut resp, EpisodeStatus::BadRequest, &e.to_string()),
                            Err(e) => fail(&mut resp, EpisodeStatus::Internal, &e.to_string()),
                        }
                    }
                    if cfg.render && !renderers.contains_key(&key) {
                        if let Some(env) = worlds.get_mut(&key) {
                            renderers.insert(key, Renderer::new(env)?);
                        }
                    }
                    if let Some(env) = worlds.get_mut(&key) {
                        let max_steps = if req.max_steps == 0 { task.suite.max_steps() } else { req.max_steps };
                        let timeout = if req.chunk_timeout_ms == 0 {
                            DEFAULT_CHUNK_TIMEOUT
                        } else {
                            Duration::from_millis(req.chunk_timeout_ms as u64)
                        };
                        let instruction_ids = vocab.encode(&task.instruction)?;
                        env.reset(init_index_for(req.seed, req.episode_index));
                        let mut hop_rows: Vec<[u32; ipc_schema::HOP_COUNT]> = Vec::new();
                        let mut guard_counts = GuardCounts::default();
                        let mut delivered = [HopDelivery::default(); 2];
                        let replay = replay_key(req.suite, req.task, req.seed, req.episode_index);
                        let mut abort: Option<EpisodeStatus> = None;
                        let mut renderer = renderers.get_mut(&key);
                        let outcome = run_episode(env, req.episode_id, max_steps, |world, obs| {
                            if let (Some(r), Some(out)) = (renderer.as_deref_mut(), images.as_ref()) {
                                publish_images(r, world, obs, out);
                            }
                            let mut obs = *obs;
                            obs.replay_key = replay;
                            obs.stamp.origin_ns = monotonic_ns();
                            instruction_sequence += 1;
                            let mut ih = TokenHeader {
                                episode_id: obs.episode_id,
                                step: obs.step,
                                sequence: instruction_sequence,
                                replay_key: replay,
                                ..TokenHeader::default()
                            };
                            ih.stamp.origin_ns = obs.stamp.origin_ns;
                            ih.stamp.mark_send(instr_hop);
                            obs.stamp.mark_send(Hop::Observation);
                            if observations.send(obs).is_err() || instructions.send(ih, &instruction_ids).is_err() {
                                abort = Some(EpisodeStatus::Internal);
                                return None;
                            }
                            match await_chunk(&actions, &action_waitset, (obs.episode_id, obs.step), timeout) {
                                Ok(Some(mut chunk)) => {
                                    chunk.stamp.mark_recv(Hop::Action);
                                    guard_counts.add(chunk.flags);
                                    for (total, hop) in delivered.iter_mut().zip(&chunk.delivered) {
                                        total.add(hop);
                                    }
                                    hop_rows.push(chunk.stamp.latencies_ns());
                                    Some(chunk)
                                }
                                Ok(None) => {
                                    abort = Some(EpisodeStatus::Timeout);
                                    None
                                }
                                Err(stop) => {
                                    abort = Some(stop);
                                    None
                                }
                            }
                        });
                        match (outcome, abort) {
                            (Some(EpisodeOutcome { success, steps, chunks }), _) => {
                                resp.status = EpisodeStatus::Completed as u32;
                                resp.success = success as u32;
                                resp.steps = steps;
                                resp.chunks = chunks;
                                resp.delivered = delivered;
                                (resp.guarded, resp.corrupted, resp.flagged, resp.flagged_corrupted) = (
                                    guard_counts.guarded,
                                    guard_counts.corrupted,
                                    guard_counts.flagged,
                                    guard_counts.both,
                                );
                            }
                            (None, status) => {
                                let status = status.unwrap_or(EpisodeStatus::Internal);
                                let msg = match status {
                                    EpisodeStatus::Timeout => {
                                        format!("no action chunk within {timeout:?}")
                                    }
                                    EpisodeStatus::Aborted => "simulator shutting down".to_string(),
                                    _ => "cannot publish the observation".to_string(),
                                };
                                fail(&mut resp, status, &msg);
                            }
                        }
                        for (dst, src) in resp.hop_ns.iter_mut().zip(hop_rows.iter().take(MAX_CHUNKS)) {
                            *dst = *src;
                        }
                    }
                }
            }
            resp.wall_ns = started.elapsed().as_nanos() as u64;
            server.reply(pending, resp)?;
        }
    }
}

/// Per-episode counts of what the actor's guard said about corrupted and clean CoTs.
#[derive(Debug, Default)]
struct GuardCounts {
    guarded: u32,
    corrupted: u32,
    flagged: u32,
    both: u32,
}

impl GuardCounts {
    fn add(&mut self, flags: u32) {
        use ipc_schema::messages::{CHUNK_FLAG_COT_CORRUPTED, CHUNK_FLAG_FLAGGED, CHUNK_FLAG_GUARDED};
        let (g, c, f) =
            (flags & CHUNK_FLAG_GUARDED != 0, flags & CHUNK_FLAG_COT_CORRUPTED != 0, flags & CHUNK_FLAG_FLAGGED != 0);
        self.guarded += g as u32;
        self.corrupted += c as u32;
        self.flagged += f as u32;
        self.both += (c && f) as u32;
    }
}

/// Publishes the agentview and wrist images of the current state; a failure is logged, never
/// fatal to the episode (images are an observer's aid, not an input of the pipeline).
fn publish_images(
    renderer: &mut Renderer,
    env: &mut Env,
    obs: &Observation,
    out: &ipc_schema::bus::SliceOutbox<u8, ImageHeader>,
) {
    for &camera in ipc_schema::names::Camera::ALL {
        match renderer.capture(env, camera) {
            Ok(rgb) => {
                let mut h = ImageHeader {
                    camera: camera as u32,
                    episode_id: obs.episode_id,
                    step: obs.step,
                    width: crate::render::IMAGE_SIZE,
                    height: crate::render::IMAGE_SIZE,
                    ..ImageHeader::default()
                };
                h.stamp.mark_send(Hop::Observation);
                if let Err(e) = out.send(h, &rgb) {
                    tracing::warn!(error = %e, "image not published");
                }
            }
            Err(e) => tracing::warn!(error = %e, camera = camera.name(), "image not rendered"),
        }
    }
}

/// Waits for the chunk answering `key`; chunks of other cycles (a stale attempt) are dropped.
/// `Ok(None)` on timeout, `Err(Aborted)` when asked to terminate.
fn await_chunk(
    actions: &ipc_schema::bus::Inbox<ActionChunk>,
    waitset: &iceoryx2::prelude::WaitSet<ipc_schema::bus::Svc>,
    key: (u64, u32),
    timeout: Duration,
) -> Result<Option<ActionChunk>, EpisodeStatus> {
    let deadline = Instant::now() + timeout;
    loop {
        while let Some(chunk) = actions.try_recv().map_err(|_| EpisodeStatus::Internal)? {
            if (chunk.episode_id, chunk.step) == key {
                return Ok(Some(chunk));
            }
        }
        let now = Instant::now();
        if now >= deadline {
            return Ok(None);
        }
        match bus::wait(waitset, deadline - now) {
            Ok(true) => {}
            Ok(false) => return Err(EpisodeStatus::Aborted),
            Err(_) => return Err(EpisodeStatus::Internal),
        }
    }
}
