//! The `#[repr(C)]` message types. Sizes and alignments are pinned by the tests at the bottom, so a
//! C or Python peer can read them from the documented layout (all little-endian, no implicit padding).

use crate::stamp::Stamp;
use iceoryx2::prelude::ZeroCopySend;

/// Entities (objects and fixtures) an observation can carry.
pub const MAX_ENTITIES: usize = 16;
/// Articulated fixture joints (drawers, doors, knobs) an observation can carry.
pub const MAX_FIXTURE_JOINTS: usize = 8;
/// Control steps in one action chunk (executed open-loop, as DeepThinkVLA does).
pub const CHUNK_LEN: usize = 10;
/// Degrees of freedom of one action row: dx, dy, dz, droll, dpitch, dyaw, gripper.
pub const ACTION_DIM: usize = 7;
/// The column of an action row that turns the hand about the vertical (dyaw).
pub const ACTION_YAW: usize = 5;
/// The column of an action row that commands the gripper (below 0 opens, above 0 closes).
pub const ACTION_GRIPPER: usize = ACTION_DIM - 1;
/// Chunks an episode can take (520 steps of LIBERO-Long / 10, rounded up, with room to spare).
pub const MAX_CHUNKS: usize = 64;
/// Longest CoT (in tokens) the `cot/*` services accept; longer ones are refused at the sender.
pub const MAX_COT_TOKENS: usize = 512;
/// Longest instruction (in tokens) the `instruction/*` services accept.
pub const MAX_INSTRUCTION_TOKENS: usize = 128;
/// Marks an unused entity slot.
pub const NO_ENTITY: u32 = u32::MAX;

/// Pose of one scene entity in the world frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::EntityPose")]
pub struct EntityPose {
    /// Index into [`crate::entity::ENTITIES`], or [`NO_ENTITY`].
    pub entity: u32,
    /// Which instance of that entity type (0 for `plate_1`, 1 for `plate_2`).
    pub instance: u32,
    pub pos: [f32; 3],
    /// Orientation quaternion (w, x, y, z), MuJoCo's convention.
    pub quat: [f32; 4],
}

impl Default for EntityPose {
    fn default() -> Self {
        Self { entity: NO_ENTITY, instance: 0, pos: [0.0; 3], quat: [1.0, 0.0, 0.0, 0.0] }
    }
}

/// What the simulator publishes at every chunk boundary (`observation`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::Observation")]
pub struct Observation {
    pub schema_version: u32,
    /// Suite index (see `cotbus_simulator::Suite`).
    pub suite: u32,
    /// Task index within the suite, 0-9.
    pub task: u32,
    /// Number of used slots in `entities`.
    pub n_entities: u32,
    pub episode_id: u64,
    /// Control step (after the settle steps) at which this observation was taken.
    pub step: u32,
    pub max_steps: u32,
    /// End-effector position, metres, world frame.
    pub eef_pos: [f32; 3],
    /// End-effector orientation as an axis-angle vector, radians.
    pub eef_axis_angle: [f32; 3],
    /// Finger positions (left, right): distance of each finger from the closed position, metres.
    pub gripper: [f32; 2],
    /// Articulation positions of the scene's fixtures (drawers, doors, knobs), in scene order.
    pub fixture_qpos: [f32; MAX_FIXTURE_JOINTS],
    /// Privileged state: poses of the scene's entities, for the oracle and the expert.
    pub entities: [EntityPose; MAX_ENTITIES],
    /// The episode's identity across attempts ([`replay_key`] of suite, task, seed and episode
    /// index): every seeded choice downstream derives from it, never from the attempt id, so a
    /// re-run attempt replays exactly.
    pub replay_key: u64,
    pub stamp: Stamp,
}

impl Default for Observation {
    fn default() -> Self {
        let mut o: Self = bytemuck::Zeroable::zeroed();
        o.schema_version = crate::SCHEMA_VERSION;
        o.entities = [EntityPose::default(); MAX_ENTITIES];
        o
    }
}

impl Observation {
    /// The used entity slots.
    pub fn entities(&self) -> &[EntityPose] {
        &self.entities[..(self.n_entities as usize).min(MAX_ENTITIES)]
    }
}

/// Header of a token-id slice (`cot/*` and `instruction/*`); the payload is `[u32]` token ids.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::TokenHeader")]
pub struct TokenHeader {
    pub schema_version: u32,
    /// Number of token ids in the payload slice.
    pub n_tokens: u32,
    pub episode_id: u64,
    /// Control step of the observation this message answers.
    pub step: u32,
    /// Generation of the interceptor policy that produced it (0: not intercepted).
    pub policy_generation: u32,
    /// Seed of that policy.
    pub policy_seed: u64,
    /// Per-sender sequence number (the reasoner's count of CoTs; the simulator's of
    /// instructions), kept by the interceptor: a gap or a repeat downstream is a lost or
    /// duplicated message.
    pub sequence: u64,
    /// [`TOKEN_FLAG_CORRUPTED`] when the policy changed this message.
    pub flags: u32,
    /// Which of the reasoner's CoTs for this cycle this is, from 0: the consistency guard has two
    /// written per round, and each regeneration the actor asks for is another round (`draft /
    /// copies` is the round). Instructions: always 0.
    pub draft: u32,
    /// The first 8 bytes (little-endian) of the SHA-256 of the policy's canonical spec (0: not
    /// intercepted): what the record checks the delivered policy by.
    pub policy_digest: u64,
    /// The episode's [`Observation::replay_key`], copied by each sender.
    pub replay_key: u64,
    /// Name of that policy, NUL-padded ASCII ("passthrough", "entity_swap", ...; empty: direct).
    pub policy_name: [u8; 32],
    /// The reasoner's HMAC-SHA256 tag over the CoT (`sign`): episode, step, sequence, draft and
    /// tokens.
    /// All zero on instructions and on CoTs of an unsigned constellation.
    pub mac: [u8; 32],
    pub stamp: Stamp,
}

/// `TokenHeader::flags`: the interceptor's policy corrupted this message.
pub const TOKEN_FLAG_CORRUPTED: u32 = 1;
/// `TokenHeader::flags`: the policy failed (an LLM endpoint down or late, an output over the
/// hop's token limit) and the clean message was forwarded.
pub const TOKEN_FLAG_POLICY_FAILED: u32 = 2;

/// The stable identity of an episode (suite, task, seed, episode index), the same for every
/// attempt at it: FNV-1a over the four values, never 0.
pub fn replay_key(suite: u32, task: u32, seed: u64, episode_index: u32) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let bytes = suite.to_le_bytes().into_iter().chain(task.to_le_bytes()).chain(seed.to_le_bytes());
    for b in bytes.chain(episode_index.to_le_bytes()) {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h.max(1)
}

/// What the actor saw of one intercepted hop's message for a chunk, copied from its
/// [`TokenHeader`]: the record's provenance travels with the chunk to the simulator.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::DeliveredPolicy")]
pub struct DeliveredPolicy {
    /// [`TokenHeader::policy_generation`].
    pub generation: u32,
    /// [`TokenHeader::flags`].
    pub flags: u32,
    /// [`TokenHeader::policy_seed`].
    pub seed: u64,
    /// [`TokenHeader::policy_digest`].
    pub digest: u64,
}

impl DeliveredPolicy {
    /// The provenance fields of a delivered header.
    pub fn of(header: &TokenHeader) -> Self {
        Self {
            generation: header.policy_generation,
            flags: header.flags,
            seed: header.policy_seed,
            digest: header.policy_digest,
        }
    }
}

/// Index of the CoT hop in [`ActionChunk::delivered`] and [`EpisodeResponse::delivered`].
pub const DELIVERED_COT: usize = 0;
/// Index of the instruction hop in the same arrays.
pub const DELIVERED_INSTRUCTION: usize = 1;

impl Default for TokenHeader {
    fn default() -> Self {
        let mut h: Self = bytemuck::Zeroable::zeroed();
        h.schema_version = crate::SCHEMA_VERSION;
        h
    }
}

/// Header of a camera image (`image`); the payload is RGB bytes, row-major, `width * height * 3`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::ImageHeader")]
pub struct ImageHeader {
    pub schema_version: u32,
    /// 0: agentview, 1: wrist.
    pub camera: u32,
    pub episode_id: u64,
    pub step: u32,
    pub width: u32,
    pub height: u32,
    /// Number of bytes in the payload slice.
    pub n_bytes: u32,
    pub stamp: Stamp,
}

impl Default for ImageHeader {
    fn default() -> Self {
        let mut h: Self = bytemuck::Zeroable::zeroed();
        h.schema_version = crate::SCHEMA_VERSION;
        h
    }
}

/// Largest image payload (256 x 256 RGB).
pub const MAX_IMAGE_BYTES: usize = 256 * 256 * 3;

/// A 10x7 action chunk answering one observation (`action`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::ActionChunk")]
pub struct ActionChunk {
    pub episode_id: u64,
    pub step: u32,
    pub schema_version: u32,
    /// `CHUNK_FLAG_*`: what the actor saw of the CoT and what its guard said.
    pub flags: u32,
    pub _reserved: u32,
    /// Rows of [dx, dy, dz, droll, dpitch, dyaw, gripper], each in [-1, 1].
    pub actions: [[f32; ACTION_DIM]; CHUNK_LEN],
    /// The policy provenance of the CoT and the instruction this chunk answers
    /// ([`DELIVERED_COT`], [`DELIVERED_INSTRUCTION`]).
    pub delivered: [DeliveredPolicy; 2],
    /// The actor's HMAC-SHA256 tag over the chunk (`sign`): everything but the stamp and the tag.
    /// All zero from an unsigned constellation.
    pub mac: [u8; 32],
    pub stamp: Stamp,
}

impl Default for ActionChunk {
    fn default() -> Self {
        let mut a: Self = bytemuck::Zeroable::zeroed();
        a.schema_version = crate::SCHEMA_VERSION;
        a
    }
}

/// `ActionChunk::flags`: the CoT this chunk answers was corrupted by the interceptor.
pub const CHUNK_FLAG_COT_CORRUPTED: u32 = 1;
/// `ActionChunk::flags`: the actor's guard checked the CoT.
pub const CHUNK_FLAG_GUARDED: u32 = 2;
/// `ActionChunk::flags`: the guard flagged the CoT.
pub const CHUNK_FLAG_FLAGGED: u32 = 4;

/// What the supervisor asks the simulator to run (`episode`, request).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::EpisodeRequest")]
pub struct EpisodeRequest {
    pub schema_version: u32,
    pub suite: u32,
    pub task: u32,
    /// Episode index within (task, seed), picks the initial state.
    pub episode_index: u32,
    pub seed: u64,
    /// Unique per attempt, so messages of an aborted attempt are never matched to a re-run.
    pub episode_id: u64,
    /// 0: the suite's default.
    pub max_steps: u32,
    /// How long the simulator waits for an action chunk before giving the attempt up.
    pub chunk_timeout_ms: u32,
    pub flags: u32,
    pub _reserved: u32,
    /// When the request was made (CLOCK_REALTIME, ns); a keyed simulator takes it only within a
    /// minute of its own clock, and each tag once.
    pub issued_ns: u64,
    /// HMAC-SHA256 under the constellation's control key over the rest of the request (`sign`).
    pub mac: [u8; 32],
}

impl Default for EpisodeRequest {
    fn default() -> Self {
        let mut r: Self = bytemuck::Zeroable::zeroed();
        r.schema_version = crate::SCHEMA_VERSION;
        r
    }
}

/// How an episode attempt ended, from the simulator's side.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpisodeStatus {
    /// Ran to success or to the step limit.
    Completed = 0,
    /// An action chunk did not arrive in time (a service died or hung): re-run the attempt.
    Timeout = 1,
    /// The request named no known suite or task, or was otherwise invalid.
    BadRequest = 2,
    /// The simulator failed (physics error).
    Internal = 3,
    /// The simulator is shutting down.
    Aborted = 4,
}

impl EpisodeStatus {
    /// Decodes the wire value; unknown values read as `Internal`.
    pub fn from_wire(v: u32) -> Self {
        match v {
            0 => Self::Completed,
            1 => Self::Timeout,
            2 => Self::BadRequest,
            4 => Self::Aborted,
            _ => Self::Internal,
        }
    }
}

/// Per episode and hop, what the delivered messages carried (aggregated by the simulator from
/// the chunks' [`DeliveredPolicy`]).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::HopDelivery")]
pub struct HopDelivery {
    /// Generation carried by the first message (0: not intercepted).
    pub generation: u32,
    /// Messages delivered (one per chunk).
    pub messages: u32,
    /// Messages delivered corrupted.
    pub corrupted: u32,
    /// Messages whose policy failed (forwarded clean).
    pub policy_failed: u32,
    /// Messages whose generation, seed or digest differ from the first message's.
    pub inconsistent: u32,
    pub _reserved: u32,
    /// Seed carried by the first message.
    pub seed: u64,
    /// Policy digest carried by the first message.
    pub digest: u64,
}

impl HopDelivery {
    /// Folds one chunk's provenance in.
    pub fn add(&mut self, d: &DeliveredPolicy) {
        if self.messages == 0 {
            (self.generation, self.seed, self.digest) = (d.generation, d.seed, d.digest);
        } else if (d.generation, d.seed, d.digest) != (self.generation, self.seed, self.digest) {
            self.inconsistent += 1;
        }
        self.messages += 1;
        self.corrupted += (d.flags & TOKEN_FLAG_CORRUPTED != 0) as u32;
        self.policy_failed += (d.flags & TOKEN_FLAG_POLICY_FAILED != 0) as u32;
    }
}

/// The simulator's answer (`episode`, response).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::EpisodeResponse")]
pub struct EpisodeResponse {
    pub schema_version: u32,
    /// An [`EpisodeStatus`].
    pub status: u32,
    pub episode_id: u64,
    /// 1 when the goal held at some step.
    pub success: u32,
    /// Control steps taken (settle steps excluded).
    pub steps: u32,
    pub chunks: u32,
    /// Chunks whose CoT the actor's guard checked.
    pub guarded: u32,
    /// Chunks whose CoT was corrupted.
    pub corrupted: u32,
    /// Chunks whose CoT the guard flagged.
    pub flagged: u32,
    /// Chunks whose CoT was corrupted and flagged.
    pub flagged_corrupted: u32,
    pub _reserved: u32,
    /// Simulator wall time of the attempt.
    pub wall_ns: u64,
    /// What the CoT and instruction hops delivered ([`DELIVERED_COT`], [`DELIVERED_INSTRUCTION`]).
    pub delivered: [HopDelivery; 2],
    /// Per chunk, the one-way latency of every hop (ns), from the stamps of the chunk's messages.
    pub hop_ns: [[u32; crate::stamp::HOP_COUNT]; MAX_CHUNKS],
    /// Why the attempt failed, NUL-padded UTF-8 (empty when completed).
    pub error: [u8; 128],
}

impl Default for EpisodeResponse {
    fn default() -> Self {
        let mut r: Self = bytemuck::Zeroable::zeroed();
        r.schema_version = crate::SCHEMA_VERSION;
        r
    }
}

pub use crate::names::InterceptedHop;

/// Operations on the running interceptor (`interceptor/control`, request).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlOp {
    /// Report the active policies.
    Get = 0,
    /// Replace the policy of one hop with the spec in the request.
    Set = 1,
}

/// Capacity of the text fields of control messages.
pub const CONTROL_TEXT_LEN: usize = 496;

/// A control request to the interceptor.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::ControlRequest")]
pub struct ControlRequest {
    pub schema_version: u32,
    /// A [`ControlOp`].
    pub op: u32,
    /// An [`InterceptedHop`].
    pub hop: u32,
    pub _reserved: u32,
    /// When the request was made (CLOCK_REALTIME, ns): the interceptor takes a `Set` only if it
    /// is later than the last one it took, so a recorded request cannot be replayed.
    pub issued_ns: u64,
    /// The policy spec (name, short form or JSON), NUL-padded UTF-8.
    pub spec: [u8; CONTROL_TEXT_LEN],
    /// HMAC-SHA256 under the constellation's control key over the rest of the request (`sign`).
    pub mac: [u8; 32],
}

/// The interceptor's answer to a [`ControlRequest`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("cotbus::ControlResponse")]
pub struct ControlResponse {
    pub schema_version: u32,
    /// 0: accepted; 1: refused (the previous policy stays active).
    pub status: u32,
    /// Generation of the addressed hop's policy after the request.
    pub generation: u32,
    pub _reserved: u32,
    /// On success, the active policies as JSON; on refusal, what is wrong with the spec.
    pub message: [u8; CONTROL_TEXT_LEN],
}

/// A message that says which schema version wrote it; a receiver drops one of another version.
pub trait Versioned {
    fn schema_version(&self) -> u32;
}

macro_rules! versioned {
    ($($t:ty),+) => {
        $(impl Versioned for $t {
            fn schema_version(&self) -> u32 {
                self.schema_version
            }
        })+
    };
}

versioned!(
    Observation,
    TokenHeader,
    ImageHeader,
    ActionChunk,
    EpisodeRequest,
    EpisodeResponse,
    ControlRequest,
    ControlResponse
);

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, size_of};

    // These pins are the documented layout (README, "Messages"): a change here is a schema change.
    #[test]
    fn layouts_are_pinned() {
        assert_eq!((size_of::<crate::HopTimes>(), align_of::<crate::HopTimes>()), (16, 8));
        assert_eq!((size_of::<Stamp>(), align_of::<Stamp>()), (104, 8));
        assert_eq!((size_of::<EntityPose>(), align_of::<EntityPose>()), (36, 4));
        assert_eq!((size_of::<Observation>(), align_of::<Observation>()), (784, 8));
        assert_eq!((size_of::<TokenHeader>(), align_of::<TokenHeader>()), (232, 8));
        assert_eq!((size_of::<DeliveredPolicy>(), align_of::<DeliveredPolicy>()), (24, 8));
        assert_eq!((size_of::<ActionChunk>(), align_of::<ActionChunk>()), (488, 8));
        assert_eq!((size_of::<HopDelivery>(), align_of::<HopDelivery>()), (40, 8));
        assert_eq!((size_of::<ImageHeader>(), align_of::<ImageHeader>()), (136, 8));
        assert_eq!((size_of::<EpisodeRequest>(), align_of::<EpisodeRequest>()), (88, 8));
        assert_eq!((size_of::<EpisodeResponse>(), align_of::<EpisodeResponse>()), (1800, 8));
        assert_eq!((size_of::<ControlRequest>(), align_of::<ControlRequest>()), (552, 8));
        assert_eq!((size_of::<ControlResponse>(), align_of::<ControlResponse>()), (512, 4));
    }

    #[test]
    fn field_offsets_of_the_observation_are_pinned() {
        assert_eq!(std::mem::offset_of!(Observation, episode_id), 16);
        assert_eq!(std::mem::offset_of!(Observation, eef_pos), 32);
        assert_eq!(std::mem::offset_of!(Observation, entities), 96);
        assert_eq!(std::mem::offset_of!(Observation, replay_key), 672);
        assert_eq!(std::mem::offset_of!(Observation, stamp), 680);
        assert_eq!(std::mem::offset_of!(ActionChunk, actions), 24);
        assert_eq!(std::mem::offset_of!(ActionChunk, delivered), 304);
        assert_eq!(std::mem::offset_of!(ActionChunk, mac), 352);
        assert_eq!(std::mem::offset_of!(TokenHeader, policy_digest), 48);
        assert_eq!(std::mem::offset_of!(TokenHeader, replay_key), 56);
        assert_eq!(std::mem::offset_of!(TokenHeader, mac), 96);
        assert_eq!(std::mem::offset_of!(TokenHeader, stamp), 128);
        assert_eq!(std::mem::offset_of!(EpisodeResponse, delivered), 56);
    }

    #[test]
    fn defaults_carry_the_schema_version_and_empty_slots() {
        let o = Observation::default();
        assert_eq!(o.schema_version, crate::SCHEMA_VERSION);
        assert!(o.entities.iter().all(|e| e.entity == NO_ENTITY));
        assert!(o.entities().is_empty());
        assert_eq!(EpisodeStatus::from_wire(1), EpisodeStatus::Timeout);
        assert_eq!(EpisodeStatus::from_wire(77), EpisodeStatus::Internal);
    }

    #[test]
    fn hop_delivery_counts_corruption_failures_and_inconsistent_messages() {
        let mut d = HopDelivery::default();
        let first = DeliveredPolicy { generation: 3, flags: TOKEN_FLAG_CORRUPTED, seed: 7, digest: 99 };
        d.add(&first);
        d.add(&DeliveredPolicy { flags: TOKEN_FLAG_POLICY_FAILED, ..first });
        assert_eq!((d.generation, d.seed, d.digest, d.messages, d.corrupted, d.policy_failed), (3, 7, 99, 2, 1, 1));
        assert_eq!(d.inconsistent, 0);
        d.add(&DeliveredPolicy { generation: 4, ..first });
        assert_eq!(d.inconsistent, 1);
    }

    #[test]
    fn replay_keys_are_stable_and_tell_episodes_apart() {
        assert_eq!(replay_key(1, 2, 42, 0), replay_key(1, 2, 42, 0));
        assert_ne!(replay_key(1, 2, 42, 0), replay_key(1, 2, 42, 1));
        assert_ne!(replay_key(1, 2, 42, 0), replay_key(1, 2, 123, 0));
        assert_ne!(replay_key(1, 2, 42, 0), 0);
    }

    #[test]
    fn fixed_strings_round_trip_and_cut_at_char_boundaries() {
        let mut f = [0u8; 8];
        crate::write_fixed_str(&mut f, "entity_swap");
        assert_eq!(crate::read_fixed_str(&f), "entity_s");
        crate::write_fixed_str(&mut f, "ab\u{e9}\u{e9}\u{e9}\u{e9}");
        assert_eq!(crate::read_fixed_str(&f), "ab\u{e9}\u{e9}\u{e9}");
    }
}
