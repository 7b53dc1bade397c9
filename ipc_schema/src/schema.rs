//! The wire described from the source, for peers in other languages (`cotbus schema --json`):
//! every message type (its iceoryx2 type name, size, alignment and fields with offsets), every
//! service (name, messaging pattern, payload, quality of service, who sends and who receives) and
//! the iceoryx2 configuration of a constellation.
//!
//! Offsets and sizes come from the compiler (`offset_of!`, `size_of`), type names from the types'
//! own `ZeroCopySend` names and quality of service from [`crate::bus::qos`] and iceoryx2's
//! defaults, so the description cannot drift from the layouts; the tests below check that the
//! fields tile each type with no gap and that real services carry what the schema says.

use crate::bus::{qos, topic, ConstellationId};
use crate::messages::*;
use crate::rendezvous::Role;
use crate::stamp::{HopTimes, Stamp, HOP_COUNT};
use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;
use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of};

/// The whole description.
#[derive(Debug, Clone, Serialize)]
pub struct Schema {
    /// [`crate::SCHEMA_VERSION`]: the first field of every message that has one; a receiver
    /// drops a message of another version.
    pub schema_version: u32,
    /// Patterns with `{id}` for the constellation id.
    pub config: ConfigSchema,
    pub messages: Vec<MessageSchema>,
    pub services: Vec<ServiceSchema>,
    /// The lifecycle event id each role announces its readiness with.
    pub lifecycle_event_ids: BTreeMap<&'static str, usize>,
    /// Limits and flag values a peer needs.
    pub constants: BTreeMap<&'static str, u64>,
    /// The entity catalogue: what `EntityPose::entity` means (the index is the wire id).
    pub entities: Vec<EntitySchema>,
    /// The objects' shapes and the scene's constants, for a peer that plans motions (filled by
    /// `cotbus schema`, which knows the scenes; empty from [`schema`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scene: Option<serde_json::Value>,
}

/// One entity type of the catalogue.
#[derive(Debug, Clone, Serialize)]
pub struct EntitySchema {
    pub id: u32,
    /// LIBERO's type name.
    pub key: &'static str,
    /// The words instructions and CoTs use for it, then other phrases that name it.
    pub words: &'static str,
    pub aliases: &'static [&'static str],
    /// `object` or `fixture`.
    pub kind: &'static str,
}

/// What a peer must set in its iceoryx2 config to see a constellation's services.
#[derive(Debug, Clone, Serialize)]
pub struct ConfigSchema {
    /// `global.prefix`: every file iceoryx2 makes for the constellation begins with it.
    pub prefix: String,
    /// `global.root-path`: the folder of its bookkeeping.
    pub root_path: String,
    /// Service names are `cotbus/{id}/<topic>`.
    pub service_name: String,
    /// Allowed ids: 1-24 characters of a-z, 0-9 and '-', none of these.
    pub reserved_ids: Vec<&'static str>,
}

/// One `#[repr(C)]` message type.
#[derive(Debug, Clone, Serialize)]
pub struct MessageSchema {
    /// The name iceoryx2 compares when a port opens the service.
    pub type_name: &'static str,
    pub size: usize,
    pub alignment: usize,
    /// In memory order; together they cover the type with no gap (no implicit padding).
    pub fields: Vec<FieldSchema>,
}

/// One field of a message.
#[derive(Debug, Clone, Serialize)]
pub struct FieldSchema {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
    /// `u8`, `u32`, `u64`, `f32`, a message's type name, or `[T; N]` of those (little-endian).
    #[serde(rename = "type")]
    pub ty: String,
}

/// A field type as the schema names it.
trait Wire {
    fn wire_name() -> String;
}

macro_rules! wire_scalar {
    ($($t:ty),+) => {$(impl Wire for $t { fn wire_name() -> String { stringify!($t).to_string() } })+};
}
wire_scalar!(u8, u32, u64, f32);

impl<T: Wire, const N: usize> Wire for [T; N] {
    fn wire_name() -> String {
        format!("[{}; {N}]", T::wire_name())
    }
}

/// The iceoryx2 type name of a message type.
fn type_name_of<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the name the type was derived with; the trait marks it
    // unsafe because a peer must match the layout, which this schema exists to describe.
    unsafe { <T as ZeroCopySend>::type_name() }
}

macro_rules! wire_message {
    ($($t:ty),+) => {$(impl Wire for $t { fn wire_name() -> String { type_name_of::<$t>().to_string() } })+};
}
wire_message!(EntityPose, HopTimes, Stamp, DeliveredPolicy, HopDelivery);

fn field<T, F: Wire>(name: &'static str, offset: usize, _select: fn(&T) -> &F) -> FieldSchema {
    FieldSchema { name, offset, size: size_of::<F>(), ty: F::wire_name() }
}

/// The schema of message type `$t` with the fields named, in memory order.
macro_rules! message {
    ($t:ty { $($f:ident),+ $(,)? }) => {
        MessageSchema {
            type_name: type_name_of::<$t>(),
            size: size_of::<$t>(),
            alignment: align_of::<$t>(),
            fields: vec![$(field::<$t, _>(stringify!($f), offset_of!($t, $f), |m: &$t| &m.$f)),+],
        }
    };
}

/// Every message type, nested ones first.
pub fn messages() -> Vec<MessageSchema> {
    vec![
        message!(HopTimes { send_ns, recv_ns }),
        message!(Stamp { origin_ns, hops }),
        message!(EntityPose { entity, instance, pos, quat }),
        message!(Observation {
            schema_version,
            suite,
            task,
            n_entities,
            episode_id,
            step,
            max_steps,
            eef_pos,
            eef_axis_angle,
            gripper,
            fixture_qpos,
            entities,
            replay_key,
            stamp,
        }),
        message!(TokenHeader {
            schema_version,
            n_tokens,
            episode_id,
            step,
            policy_generation,
            policy_seed,
            sequence,
            flags,
            draft,
            policy_digest,
            replay_key,
            policy_name,
            mac,
            stamp,
        }),
        message!(ImageHeader { schema_version, camera, episode_id, step, width, height, n_bytes, stamp }),
        message!(DeliveredPolicy { generation, flags, seed, digest }),
        message!(ActionChunk { episode_id, step, schema_version, flags, _reserved, actions, delivered, mac, stamp }),
        message!(EpisodeRequest {
            schema_version,
            suite,
            task,
            episode_index,
            seed,
            episode_id,
            max_steps,
            chunk_timeout_ms,
            flags,
            _reserved,
            issued_ns,
            mac,
        }),
        message!(HopDelivery { generation, messages, corrupted, policy_failed, inconsistent, _reserved, seed, digest }),
        message!(EpisodeResponse {
            schema_version,
            status,
            episode_id,
            success,
            steps,
            chunks,
            guarded,
            corrupted,
            flagged,
            flagged_corrupted,
            _reserved,
            wall_ns,
            delivered,
            hop_ns,
            error,
        }),
        message!(ControlRequest { schema_version, op, hop, _reserved, issued_ns, spec, mac }),
        message!(ControlResponse { schema_version, status, generation, _reserved, message }),
    ]
}

/// The messaging pattern of a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Pattern {
    PublishSubscribe,
    RequestResponse,
    Event,
}

/// The payload of a publish-subscribe service.
#[derive(Debug, Clone, Serialize)]
pub struct PayloadSchema {
    /// The type name iceoryx2 compares: a message type, or the element of a slice.
    pub type_name: &'static str,
    /// `fixed_size`, or `dynamic` for a slice of `type_name` elements.
    pub variant: &'static str,
    /// The user header beside a slice (its `n_tokens` or `n_bytes` field holds the length).
    pub user_header: Option<&'static str>,
    /// Longest slice a publisher loans for (elements).
    pub max_slice_len: Option<usize>,
}

/// One service of a constellation.
#[derive(Debug, Clone, Serialize)]
pub struct ServiceSchema {
    /// `cotbus/{id}/<topic>`.
    pub name: String,
    pub pattern: Pattern,
    /// Publish-subscribe: what a sample holds.
    pub payload: Option<PayloadSchema>,
    /// Request-response: the request and response types.
    pub request: Option<&'static str>,
    pub response: Option<&'static str>,
    /// The values every opener must ask for (or not exceed).
    pub qos: BTreeMap<&'static str, serde_json::Value>,
    /// Who sends (publishers, notifiers, clients) and who receives (subscribers, listeners,
    /// servers).
    pub senders: Vec<&'static str>,
    pub receivers: Vec<&'static str>,
    /// An event service of the same name wakes the receivers after each send (a request-response
    /// service's server answers on `<name>/reply`).
    pub paired_event: Option<String>,
    pub description: &'static str,
}

fn qos_publish_subscribe(depth: usize, safe_overflow: bool) -> BTreeMap<&'static str, serde_json::Value> {
    let defaults = iceoryx2::config::Config::default().defaults.publish_subscribe;
    BTreeMap::from([
        ("max_publishers", qos::MAX_PUBLISHERS.into()),
        ("max_subscribers", qos::MAX_SUBSCRIBERS.into()),
        ("max_nodes", qos::MAX_NODES.into()),
        ("subscriber_max_buffer_size", depth.into()),
        ("history_size", defaults.publisher_history_size.into()),
        ("subscriber_max_borrowed_samples", defaults.subscriber_max_borrowed_samples.into()),
        ("safe_overflow", safe_overflow.into()),
    ])
}

fn qos_event() -> BTreeMap<&'static str, serde_json::Value> {
    let defaults = iceoryx2::config::Config::default().defaults.event;
    BTreeMap::from([
        ("max_nodes", qos::MAX_NODES.into()),
        ("max_listeners", defaults.max_listeners.into()),
        ("max_notifiers", defaults.max_notifiers.into()),
        ("event_id_max_value", qos::EVENT_ID_MAX.into()),
    ])
}

fn qos_request_response() -> BTreeMap<&'static str, serde_json::Value> {
    let defaults = iceoryx2::config::Config::default().defaults.request_response;
    BTreeMap::from([
        ("max_clients", qos::MAX_CLIENTS.into()),
        ("max_servers", qos::MAX_SERVERS.into()),
        ("max_nodes", qos::MAX_NODES.into()),
        ("max_active_requests_per_client", qos::MAX_ACTIVE_REQUESTS_PER_CLIENT.into()),
        ("max_response_buffer_size", qos::MAX_RESPONSE_BUFFER.into()),
        ("max_loaned_requests", defaults.max_loaned_requests.into()),
        ("max_borrowed_responses_per_pending_response", defaults.max_borrowed_responses_per_pending_response.into()),
        ("safe_overflow_for_requests", defaults.enable_safe_overflow_for_requests.into()),
        ("safe_overflow_for_responses", defaults.enable_safe_overflow_for_responses.into()),
    ])
}

fn name(topic: &str) -> String {
    format!("cotbus/{{id}}/{topic}")
}

/// A publish-subscribe service of fixed-size `T`.
fn fixed<T: ZeroCopySend>(
    topic: &str,
    senders: Vec<&'static str>,
    receivers: Vec<&'static str>,
    description: &'static str,
) -> ServiceSchema {
    ServiceSchema {
        name: name(topic),
        pattern: Pattern::PublishSubscribe,
        payload: Some(PayloadSchema {
            type_name: type_name_of::<T>(),
            variant: "fixed_size",
            user_header: None,
            max_slice_len: None,
        }),
        request: None,
        response: None,
        qos: qos_publish_subscribe(qos::SUBSCRIBER_BUFFER, !crate::bus::lossless(topic)),
        senders,
        receivers,
        paired_event: Some(name(topic)),
        description,
    }
}

/// A publish-subscribe service of slices of `E` with header `H`.
fn slice<E: ZeroCopySend, H: ZeroCopySend>(
    topic: &str,
    max_len: usize,
    senders: Vec<&'static str>,
    receivers: Vec<&'static str>,
    description: &'static str,
) -> ServiceSchema {
    ServiceSchema {
        payload: Some(PayloadSchema {
            type_name: type_name_of::<E>(),
            variant: "dynamic",
            user_header: Some(type_name_of::<H>()),
            max_slice_len: Some(max_len),
        }),
        ..fixed::<E>(topic, senders, receivers, description)
    }
}

fn request_response<Req: ZeroCopySend, Resp: ZeroCopySend>(
    topic: &str,
    clients: Vec<&'static str>,
    servers: Vec<&'static str>,
    description: &'static str,
) -> ServiceSchema {
    ServiceSchema {
        name: name(topic),
        pattern: Pattern::RequestResponse,
        payload: None,
        request: Some(type_name_of::<Req>()),
        response: Some(type_name_of::<Resp>()),
        qos: qos_request_response(),
        senders: clients,
        receivers: servers,
        paired_event: Some(name(topic)),
        description,
    }
}

fn event(
    topic: &str,
    notifiers: Vec<&'static str>,
    listeners: Vec<&'static str>,
    description: &'static str,
) -> ServiceSchema {
    ServiceSchema {
        name: name(topic),
        pattern: Pattern::Event,
        payload: None,
        request: None,
        response: None,
        qos: qos_event(),
        senders: notifiers,
        receivers: listeners,
        paired_event: None,
        description,
    }
}

/// Every service of a constellation. The event services paired with a publish-subscribe or
/// request-response service share its name and are not listed again; the reply events are.
pub fn services() -> Vec<ServiceSchema> {
    let reply = |t: &str| format!("{t}/reply");
    vec![
        fixed::<Observation>(
            topic::OBSERVATION,
            vec!["simulator"],
            vec!["reasoner", "interceptor", "actor"],
            "the scene at every chunk boundary (privileged state)",
        ),
        slice::<u32, TokenHeader>(
            topic::INSTRUCTION_RAW,
            MAX_INSTRUCTION_TOKENS,
            vec!["simulator"],
            vec!["interceptor"],
            "the task instruction as token ids, once per cycle",
        ),
        slice::<u32, TokenHeader>(
            topic::INSTRUCTION_DELIVERED,
            MAX_INSTRUCTION_TOKENS,
            vec!["interceptor (the simulator in the direct topology)"],
            vec!["reasoner", "actor"],
            "the instruction after the interceptor's instruction policy",
        ),
        slice::<u32, TokenHeader>(
            topic::COT_RAW,
            MAX_COT_TOKENS,
            vec!["reasoner"],
            vec!["interceptor"],
            "the reasoner's chain of thought as token ids, one per cycle and draft",
        ),
        slice::<u32, TokenHeader>(
            topic::COT_DELIVERED,
            MAX_COT_TOKENS,
            vec!["interceptor (the reasoner in the direct topology)"],
            vec!["actor"],
            "the CoT after the interceptor's policy: what the actor decodes from",
        ),
        slice::<u32, TokenHeader>(
            topic::COT_REGENERATE,
            1,
            vec!["actor (--on-reject regenerate)"],
            vec!["reasoner"],
            "a header naming the cycle and the first draft wanted, with no tokens",
        ),
        fixed::<ActionChunk>(
            topic::ACTION,
            vec!["actor"],
            vec!["simulator"],
            "the 10x7 action chunk answering a cycle",
        ),
        slice::<u8, ImageHeader>(
            topic::IMAGE,
            MAX_IMAGE_BYTES,
            vec!["simulator (--render, --record)"],
            vec!["the supervisor's recorder (--record), peers"],
            "camera images, RGB rows, at every chunk boundary (--render) or control step (--record)",
        ),
        fixed::<Observation>(
            topic::FRAME,
            vec!["simulator (--record)"],
            vec!["the supervisor's recorder (--record)"],
            "the state of every control step, for a recording's timeline",
        ),
        request_response::<EpisodeRequest, EpisodeResponse>(
            topic::EPISODE,
            vec!["supervisor"],
            vec!["simulator"],
            "runs one episode attempt (requests are signed with the control key)",
        ),
        event(&reply(topic::EPISODE), vec!["simulator"], vec!["supervisor"], "wakes the caller of `episode`"),
        request_response::<ControlRequest, ControlResponse>(
            topic::INTERCEPTOR_CONTROL,
            vec!["supervisor", "cotbus policy"],
            vec!["interceptor"],
            "gets or sets the interceptor's policies (a Set is signed with the control key)",
        ),
        event(
            &reply(topic::INTERCEPTOR_CONTROL),
            vec!["interceptor"],
            vec!["supervisor", "cotbus policy"],
            "wakes the caller of `interceptor/control`",
        ),
        event(
            topic::LIFECYCLE,
            vec!["simulator", "reasoner", "interceptor", "actor"],
            vec!["supervisor"],
            "each service announces that its ports are up, with its role's event id",
        ),
    ]
}

/// The whole schema.
pub fn schema() -> Schema {
    let config = ConstellationId::new("id").expect("a valid id");
    let pattern = |s: String| s.replace("id", "{id}");
    Schema {
        schema_version: crate::SCHEMA_VERSION,
        config: ConfigSchema {
            prefix: pattern(config.shm_prefix()),
            root_path: pattern(config.root_dir().display().to_string()),
            service_name: name("<topic>"),
            reserved_ids: crate::bus::RESERVED_IDS.to_vec(),
        },
        messages: messages(),
        services: services(),
        lifecycle_event_ids: Role::ALL.into_iter().map(|r| (r.name(), r as usize)).collect(),
        constants: BTreeMap::from([
            ("MAX_ENTITIES", MAX_ENTITIES as u64),
            ("MAX_FIXTURE_JOINTS", MAX_FIXTURE_JOINTS as u64),
            ("CHUNK_LEN", CHUNK_LEN as u64),
            ("ACTION_DIM", ACTION_DIM as u64),
            ("MAX_CHUNKS", MAX_CHUNKS as u64),
            ("MAX_COT_TOKENS", MAX_COT_TOKENS as u64),
            ("MAX_INSTRUCTION_TOKENS", MAX_INSTRUCTION_TOKENS as u64),
            ("MAX_IMAGE_BYTES", MAX_IMAGE_BYTES as u64),
            ("NO_ENTITY", NO_ENTITY as u64),
            ("HOP_COUNT", HOP_COUNT as u64),
            ("CONTROL_TEXT_LEN", CONTROL_TEXT_LEN as u64),
            ("TOKEN_FLAG_CORRUPTED", TOKEN_FLAG_CORRUPTED as u64),
            ("TOKEN_FLAG_POLICY_FAILED", TOKEN_FLAG_POLICY_FAILED as u64),
            ("CHUNK_FLAG_COT_CORRUPTED", CHUNK_FLAG_COT_CORRUPTED as u64),
            ("CHUNK_FLAG_GUARDED", CHUNK_FLAG_GUARDED as u64),
            ("CHUNK_FLAG_FLAGGED", CHUNK_FLAG_FLAGGED as u64),
        ]),
        entities: crate::entity::ENTITIES
            .iter()
            .enumerate()
            .map(|(i, e)| EntitySchema {
                id: i as u32,
                key: e.key,
                words: e.words,
                aliases: e.aliases,
                kind: match e.kind {
                    crate::entity::EntityKind::Object => "object",
                    crate::entity::EntityKind::Fixture => "fixture",
                },
            })
            .collect(),
        scene: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fields_tile_every_message_with_no_gap() {
        for m in messages() {
            let mut end = 0;
            for f in &m.fields {
                assert_eq!(
                    f.offset, end,
                    "{}: {} starts at {}, the previous field ends at {end}",
                    m.type_name, f.name, f.offset
                );
                end = f.offset + f.size;
            }
            // A field left out of the schema (or padding the compiler added) leaves a gap.
            assert_eq!(end, m.size, "{}: the fields end at {end} of {}", m.type_name, m.size);
        }
    }

    #[test]
    fn field_types_name_the_nested_messages_and_arrays() {
        let all = messages();
        let obs = all.iter().find(|m| m.type_name == "cotbus::Observation").unwrap();
        let ty = |n: &str| obs.fields.iter().find(|f| f.name == n).unwrap().ty.clone();
        assert_eq!(ty("eef_pos"), "[f32; 3]");
        assert_eq!(ty("entities"), "[cotbus::EntityPose; 16]");
        assert_eq!(ty("stamp"), "cotbus::Stamp");
        let chunk = all.iter().find(|m| m.type_name == "cotbus::ActionChunk").unwrap();
        assert!(chunk.fields.iter().any(|f| f.name == "actions" && f.ty == "[[f32; 7]; 10]" && f.size == 280));
        // Every nested message type is itself described.
        for f in all.iter().flat_map(|m| &m.fields) {
            let inner = f.ty.trim_start_matches('[').split(';').next().unwrap().trim_end_matches(']');
            if inner.starts_with("cotbus::") {
                assert!(all.iter().any(|m| m.type_name == inner), "{inner} is not described");
            }
        }
    }
}
