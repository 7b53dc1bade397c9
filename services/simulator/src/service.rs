//! The simulator's loop: serve `episode` requests; during an episode publish the observation and
//! the instruction at every chunk boundary and wait (on events) for the matching action chunk.

use crate::env::{Env, EnvError};
use crate::episode::{run_episode_observed, EpisodeOutcome};
use crate::layout::init_index_for;
use crate::real_env::{RealEnv, RealEnvError};
use crate::render::Renderer;
use crate::suite::{self, Suite};
use crate::world::World;
use iceoryx2::prelude::WaitSet;
use ipc_schema::bus::{self, topic, Bus, BusError, ConstellationId};
use ipc_schema::messages::{
    replay_key, ActionChunk, EpisodeRequest, EpisodeResponse, EpisodeStatus, HopDelivery, ImageHeader, Observation,
    TokenHeader, MAX_CHUNKS, MAX_INSTRUCTION_TOKENS,
};
use ipc_schema::names::WorldKind;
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
    /// For a recording: render and publish the images at every control step instead, and the
    /// state of every step on `frame` (an observation per step).
    pub record: bool,
    /// The constellation's key: a chunk without the actor's tag is dropped, never executed.
    pub key: Option<ipc_schema::sign::SigningKey>,
    /// The constellation's control key: an episode request without its tag is refused.
    pub control_key: Option<ipc_schema::sign::SigningKey>,
    /// Which world the episodes run in.
    pub world: WorldKind,
}

/// Which episode requests the simulator plays: with a key, only those tagged with it, dated
/// within a minute of this clock, each tag once (a recorded request cannot be replayed).
struct RequestGate<'a> {
    key: Option<&'a ipc_schema::sign::SigningKey>,
    /// The tags taken within the last minute, with their dates.
    recent: std::collections::VecDeque<(u64, [u8; 32])>,
}

/// How far a request's date may be from the simulator's clock.
const REQUEST_WINDOW_NS: u64 = 60_000_000_000;

impl RequestGate<'_> {
    fn admit(&mut self, req: &EpisodeRequest) -> Result<(), Refusal> {
        let Some(key) = self.key else { return Ok(()) };
        let refuse = |why: &str| Err((EpisodeStatus::BadRequest, why.to_string()));
        if !key.verify_episode(req) {
            return refuse("unauthenticated episode request refused: no valid tag of the constellation's control key");
        }
        let now = ipc_schema::sign::realtime_ns();
        if now.abs_diff(req.issued_ns) > REQUEST_WINDOW_NS {
            return refuse("episode request refused: dated more than a minute from now");
        }
        while self.recent.front().is_some_and(|(t, _)| now.saturating_sub(*t) > REQUEST_WINDOW_NS) {
            self.recent.pop_front();
        }
        if self.recent.iter().any(|(_, mac)| *mac == req.mac) {
            return refuse("episode request refused: a replay of one already taken");
        }
        self.recent.push_back((req.issued_ns, req.mac));
        Ok(())
    }
}

/// Default wait for one action chunk.
const DEFAULT_CHUNK_TIMEOUT: Duration = Duration::from_secs(5);

/// The ports an episode talks through, and the instruction sequence number they carry. The
/// action inbox and its wait set are borrowed: the wait set's guard holds them for the loop.
struct Ports<'a> {
    observations: bus::Outbox<Observation>,
    instructions: bus::TokenOutbox,
    actions: &'a bus::Inbox<ActionChunk>,
    action_waitset: &'a WaitSet<bus::Svc>,
    key: Option<&'a ipc_schema::sign::SigningKey>,
    /// Chunks dropped for a missing or wrong tag since start.
    forged: u64,
    images: Option<bus::SliceOutbox<u8, ImageHeader>>,
    /// Every control step's state, when recording.
    frames: Option<bus::Outbox<Observation>>,
    /// The hop the instruction is published on (raw, or delivered when direct).
    instruction_hop: Hop,
    instruction_sequence: u64,
}

/// One task's world of either kind.
enum AnyWorld {
    Lite(Box<Env>),
    Libero(Box<RealEnv>),
}

/// The worlds built so far, once per task, reset per episode, and their renderers. A real LIBERO
/// scene holds its meshes and textures (about 0.7 GB resident), so only the last one is kept;
/// campaigns run a block's episodes seed by seed, so each scene is loaded once a block and seed.
struct Worlds {
    kind: WorldKind,
    envs: HashMap<(Suite, u32, u64), AnyWorld>,
    renderers: HashMap<(Suite, u32, u64), Renderer>,
}

/// Why a request gets no episode: its status and message.
type Refusal = (EpisodeStatus, String);

impl Worlds {
    fn new(kind: WorldKind) -> Self {
        Self { kind, envs: HashMap::new(), renderers: HashMap::new() }
    }

    /// The world of `task` at fixture seed `seed` (built on first use) and, when rendering, its
    /// renderer.
    fn get(
        &mut self,
        task: &crate::Task,
        seed: u64,
        render: bool,
    ) -> Result<Result<(&mut AnyWorld, Option<&mut Renderer>), Refusal>, SimulatorError> {
        // The lite world is the same for every seed.
        let key = (task.suite, task.index, if self.kind == WorldKind::Lite { 0 } else { seed });
        if self.kind == WorldKind::Libero && !self.envs.contains_key(&key) {
            self.envs.clear();
            self.renderers.clear();
        }
        if let std::collections::hash_map::Entry::Vacant(slot) = self.envs.entry(key) {
            let built = match self.kind {
                WorldKind::Lite => Env::new(task).map(|e| AnyWorld::Lite(Box::new(e))).map_err(|e| match e {
                    EnvError::Scene(_) => (EpisodeStatus::BadRequest, e.to_string()),
                    e => (EpisodeStatus::Internal, e.to_string()),
                }),
                WorldKind::Libero => RealEnv::open(&cotbus_libero::real::export_dir(), task, seed)
                    .map(|e| AnyWorld::Libero(Box::new(e)))
                    .map_err(|e| match e {
                        RealEnvError::Export(_) => (EpisodeStatus::BadRequest, e.to_string()),
                        e => (EpisodeStatus::Internal, e.to_string()),
                    }),
            };
            match built {
                Ok(world) => {
                    slot.insert(world);
                }
                Err(refusal) => return Ok(Err(refusal)),
            }
        }
        let world = self.envs.get_mut(&key).expect("inserted above");
        if render && !self.renderers.contains_key(&key) {
            let renderer = match world {
                AnyWorld::Lite(env) => Renderer::new(env.as_mut())?,
                AnyWorld::Libero(env) => Renderer::new(env.as_mut())?,
            };
            self.renderers.insert(key, renderer);
        }
        Ok(Ok((world, self.renderers.get_mut(&key))))
    }
}

/// Runs until SIGINT/SIGTERM.
pub fn run(cfg: &SimulatorConfig) -> Result<(), SimulatorError> {
    let vocab = Vocab::load(&cfg.tokenizer)?;
    let bus = Bus::open(&cfg.id, "simulator")?;
    // A recording must see every step: images and states wait for a full recorder.
    let bus = if cfg.record { bus.waiting_for_subscribers() } else { bus };
    let server = bus.server::<EpisodeRequest, EpisodeResponse>(topic::EPISODE)?;
    let instr_topic = if cfg.direct { topic::INSTRUCTION_DELIVERED } else { topic::INSTRUCTION_RAW };
    let actions = bus.inbox::<ActionChunk>(topic::ACTION)?;
    let action_waitset = bus::new_waitset()?;
    let _ga = bus::attach(&action_waitset, actions.listener())?;
    let mut ports = Ports {
        observations: bus.outbox::<Observation>(topic::OBSERVATION)?,
        instructions: bus.token_outbox(instr_topic, MAX_INSTRUCTION_TOKENS)?,
        actions: &actions,
        action_waitset: &action_waitset,
        key: cfg.key.as_ref(),
        forged: 0,
        frames: if cfg.record { Some(bus.outbox::<Observation>(topic::FRAME)?) } else { None },
        images: if cfg.render || cfg.record {
            Some(bus.slice_outbox::<u8, ImageHeader>(topic::IMAGE, ipc_schema::messages::MAX_IMAGE_BYTES)?)
        } else {
            None
        },
        instruction_hop: if cfg.direct { Hop::InstructionDelivered } else { Hop::InstructionRaw },
        instruction_sequence: 0,
    };
    let request_waitset = bus::new_waitset()?;
    let _g = bus::attach(&request_waitset, server.listener())?;
    bus.announce_ready(Role::Simulator)?;
    tracing::info!(id = cfg.id.as_str(), "simulator ready");

    let mut worlds = Worlds::new(cfg.world);
    let mut gate = RequestGate { key: cfg.control_key.as_ref(), recent: Default::default() };
    loop {
        if !bus::wait(&request_waitset, Duration::from_secs(1))? {
            tracing::info!("simulator stopping");
            return Ok(());
        }
        while let Some(pending) = server.try_recv()? {
            let started = Instant::now();
            let req = pending.request();
            let mut resp = EpisodeResponse { episode_id: req.episode_id, ..EpisodeResponse::default() };
            let served = match gate.admit(&req) {
                Ok(()) => serve(&req, &mut resp, &mut worlds, &mut ports, &vocab, cfg.render || cfg.record)?,
                Err(refusal) => {
                    tracing::warn!(why = %refusal.1, "episode request refused");
                    Err(refusal)
                }
            };
            if let Err((status, msg)) = served {
                resp.status = status as u32;
                write_fixed_str(&mut resp.error, &msg);
            }
            resp.wall_ns = started.elapsed().as_nanos() as u64;
            server.reply(pending, resp)?;
        }
    }
}

/// Plays the episode `req` asks for into `resp`; a request that cannot be played is refused.
fn serve(
    req: &EpisodeRequest,
    resp: &mut EpisodeResponse,
    worlds: &mut Worlds,
    ports: &mut Ports<'_>,
    vocab: &Vocab,
    render: bool,
) -> Result<Result<(), Refusal>, SimulatorError> {
    let task = match Suite::from_wire(req.suite)
        .ok_or_else(|| format!("unknown suite index {}", req.suite))
        .and_then(|s| suite::task(s, req.task).map_err(|e| e.to_string()))
    {
        Ok(task) => task,
        Err(msg) => return Ok(Err((EpisodeStatus::BadRequest, msg))),
    };
    let (world, renderer) = match worlds.get(task, req.seed, render)? {
        Ok(world) => world,
        Err(refusal) => return Ok(Err(refusal)),
    };
    let max_steps = if req.max_steps == 0 { task.suite.max_steps() } else { req.max_steps };
    let timeout = if req.chunk_timeout_ms == 0 {
        DEFAULT_CHUNK_TIMEOUT
    } else {
        Duration::from_millis(req.chunk_timeout_ms as u64)
    };
    let instruction_ids = vocab.encode(&task.instruction)?;
    let episode = Episode { req, max_steps, timeout, instruction_ids: &instruction_ids };
    match world {
        AnyWorld::Lite(env) => {
            env.reset(init_index_for(req.seed, req.episode_index));
            play(env.as_mut(), renderer, &episode, resp, ports)
        }
        AnyWorld::Libero(env) => {
            // LIBERO's evaluation runs episode i from init state i; the seed chose the scene.
            let init = req.episode_index as usize % env.real_task().init_states.len().max(1);
            if let Err(e) = env.reset(init) {
                return Ok(Err((EpisodeStatus::BadRequest, e.to_string())));
            }
            play(env.as_mut(), renderer, &episode, resp, ports)
        }
    }
}

/// What one episode request asks, resolved.
struct Episode<'a> {
    req: &'a EpisodeRequest,
    max_steps: u32,
    timeout: Duration,
    instruction_ids: &'a [u32],
}

/// Plays one episode in a world its caller has reset.
fn play<W: World>(
    env: &mut W,
    renderer: Option<&mut Renderer>,
    episode: &Episode<'_>,
    resp: &mut EpisodeResponse,
    ports: &mut Ports<'_>,
) -> Result<Result<(), Refusal>, SimulatorError> {
    let Episode { req, max_steps, timeout, instruction_ids } = *episode;
    let replay = replay_key(req.suite, req.task, req.seed, req.episode_index);
    let mut tally = EpisodeTally::default();
    let mut abort: Option<EpisodeStatus> = None;
    let (images, frames) = (ports.images.take(), ports.frames.take());
    let recording = frames.is_some();
    let renderer = std::cell::RefCell::new(renderer);
    let each_step = |world: &mut W, obs: &Observation| {
        let Some(frames) = frames.as_ref() else { return };
        let mut frame = *obs;
        frame.replay_key = replay;
        frame.stamp.mark_send(Hop::Observation);
        if let (Some(r), Some(out)) = (renderer.borrow_mut().as_deref_mut(), images.as_ref()) {
            publish_images(r, world, obs, out);
        }
        if let Err(e) = frames.send(frame) {
            tracing::warn!(error = %e, "frame not published");
        }
    };
    let policy = |world: &mut W, obs: &Observation| {
        if !recording {
            if let (Some(r), Some(out)) = (renderer.borrow_mut().as_deref_mut(), images.as_ref()) {
                publish_images(r, world, obs, out);
            }
        }
        match ports.exchange(obs, replay, instruction_ids, timeout) {
            Ok(chunk) => {
                tally.add(&chunk);
                Some(chunk)
            }
            Err(status) => {
                abort = Some(status);
                None
            }
        }
    };
    let outcome = run_episode_observed(env, req.episode_id, max_steps, policy, each_step);
    (ports.images, ports.frames) = (images, frames);
    tally.write_hops(resp);
    match (outcome, abort) {
        (Some(outcome), _) => {
            tally.write_outcome(resp, &outcome);
            Ok(Ok(()))
        }
        (None, status) => {
            let status = status.unwrap_or(EpisodeStatus::Internal);
            let msg = match status {
                EpisodeStatus::Timeout => format!("no action chunk within {timeout:?}"),
                EpisodeStatus::Aborted => "simulator shutting down".to_string(),
                _ => "cannot publish the observation".to_string(),
            };
            Ok(Err((status, msg)))
        }
    }
}

impl Ports<'_> {
    /// Publishes one chunk boundary's observation and instruction and waits for the action chunk
    /// that answers it: `Timeout` when none comes in time, `Aborted` when asked to terminate,
    /// `Internal` when publishing fails.
    fn exchange(
        &mut self,
        obs: &Observation,
        replay: u64,
        instruction_ids: &[u32],
        timeout: Duration,
    ) -> Result<ActionChunk, EpisodeStatus> {
        let mut obs = *obs;
        obs.replay_key = replay;
        obs.stamp.origin_ns = monotonic_ns();
        self.instruction_sequence += 1;
        let mut ih = TokenHeader {
            episode_id: obs.episode_id,
            step: obs.step,
            sequence: self.instruction_sequence,
            replay_key: replay,
            ..TokenHeader::default()
        };
        ih.stamp.origin_ns = obs.stamp.origin_ns;
        ih.stamp.mark_send(self.instruction_hop);
        obs.stamp.mark_send(Hop::Observation);
        if self.observations.send(obs).is_err() || self.instructions.send(ih, instruction_ids).is_err() {
            return Err(EpisodeStatus::Internal);
        }
        let (key, forged) = (self.key, &mut self.forged);
        let authentic = |chunk: &ActionChunk| {
            let ok = key.is_none_or(|k| k.verify_chunk(chunk));
            if !ok {
                *forged += 1;
                tracing::warn!(
                    episode = chunk.episode_id,
                    step = chunk.step,
                    forged = *forged,
                    "action chunk without the actor's tag dropped"
                );
            }
            ok
        };
        match await_chunk(self.actions, self.action_waitset, (obs.episode_id, obs.step), timeout, authentic)? {
            Some(mut chunk) => {
                chunk.stamp.mark_recv(Hop::Action);
                Ok(chunk)
            }
            None => Err(EpisodeStatus::Timeout),
        }
    }
}

/// What one episode's action chunks said: the guard's counts, what each hop delivered, and the
/// per-hop latencies of each chunk.
#[derive(Debug, Default)]
struct EpisodeTally {
    guard: GuardCounts,
    delivered: [HopDelivery; 2],
    hop_rows: Vec<[u32; ipc_schema::HOP_COUNT]>,
}

impl EpisodeTally {
    fn add(&mut self, chunk: &ActionChunk) {
        self.guard.add(chunk.flags);
        for (total, hop) in self.delivered.iter_mut().zip(&chunk.delivered) {
            total.add(hop);
        }
        self.hop_rows.push(chunk.stamp.latencies_ns());
    }

    /// The per-chunk hop latencies (the first `MAX_CHUNKS`), recorded whatever the outcome.
    fn write_hops(&self, resp: &mut EpisodeResponse) {
        for (dst, src) in resp.hop_ns.iter_mut().zip(self.hop_rows.iter().take(MAX_CHUNKS)) {
            *dst = *src;
        }
    }

    /// A completed episode's outcome, deliveries and guard counts.
    fn write_outcome(&self, resp: &mut EpisodeResponse, outcome: &EpisodeOutcome) {
        resp.status = EpisodeStatus::Completed as u32;
        resp.success = outcome.success as u32;
        resp.steps = outcome.steps;
        resp.chunks = outcome.chunks;
        resp.delivered = self.delivered;
        let g = &self.guard;
        (resp.guarded, resp.corrupted, resp.flagged, resp.flagged_corrupted) =
            (g.guarded, g.corrupted, g.flagged, g.both);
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
    env: &mut impl World,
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

/// Waits for the chunk answering `key` that is `authentic`; chunks of other cycles (a stale
/// attempt) and chunks without the actor's tag (a rogue publisher) are dropped. `Ok(None)` on
/// timeout, `Err(Aborted)` when asked to terminate.
fn await_chunk(
    actions: &ipc_schema::bus::Inbox<ActionChunk>,
    waitset: &WaitSet<bus::Svc>,
    key: (u64, u32),
    timeout: Duration,
    mut authentic: impl FnMut(&ActionChunk) -> bool,
) -> Result<Option<ActionChunk>, EpisodeStatus> {
    let deadline = Instant::now() + timeout;
    loop {
        while let Some(chunk) = actions.try_recv().map_err(|_| EpisodeStatus::Internal)? {
            if (chunk.episode_id, chunk.step) == key && authentic(&chunk) {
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
