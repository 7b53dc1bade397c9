//! Opening the services of one constellation over iceoryx2.
//!
//! Every service of constellation `ID` is named `cotbus/ID/<topic>` and every file iceoryx2 creates
//! for it carries the prefix `iox2_cb_ID_` (in /dev/shm) and lives under `/tmp/iceoryx2-cotbus-ID`,
//! so constellations never cross and [`ConstellationId::remove_leftovers`] can clean one up without
//! touching any other. Each publish-subscribe or request-response service is paired with an event
//! service of the same name, so receivers sleep on a WaitSet instead of polling.

use crate::messages::{TokenHeader, Versioned};
use core::fmt::Debug;
use core::time::Duration;
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::config::Config;
use iceoryx2::port::client::Client as IoxClient;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server as IoxServer;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

/// The iceoryx2 service flavour every cotbus port uses: inter-process, single-threaded ports.
pub type Svc = ipc::Service;

/// Topics of a constellation, relative to `cotbus/ID/`.
pub mod topic {
    pub const OBSERVATION: &str = "observation";
    pub const COT_RAW: &str = "cot/raw";
    pub const COT_DELIVERED: &str = "cot/delivered";
    /// The actor asks the reasoner for a cycle's CoT again (`--on-reject regenerate`): a token
    /// header naming the cycle and the first draft wanted, with no tokens.
    pub const COT_REGENERATE: &str = "cot/regenerate";
    pub const INSTRUCTION_RAW: &str = "instruction/raw";
    pub const INSTRUCTION_DELIVERED: &str = "instruction/delivered";
    pub const ACTION: &str = "action";
    pub const EPISODE: &str = "episode";
    pub const INTERCEPTOR_CONTROL: &str = "interceptor/control";
    /// Event only: each service announces here, with its role's event id, that its ports are up.
    pub const LIFECYCLE: &str = "lifecycle";
    /// Camera images, published by the simulator only when started with `--render` (at every
    /// chunk boundary) or `--record` (at every control step).
    pub const IMAGE: &str = "image";
    /// Every control step's state (an observation), published by the simulator only when
    /// started with `--record`: what a recording's timeline shows.
    pub const FRAME: &str = "frame";
}

/// iceoryx2's own error, kept typed as the source of a [`BusError`].
pub type Iceoryx2Error = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Errors of opening or using the bus, each naming the topic it concerns; iceoryx2's error is the
/// source.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("invalid constellation id {0:?}: use 1-24 characters from a-z, 0-9 and '-'")]
    InvalidId(String),
    #[error("constellation id {0:?} is reserved (the names of the runtime directory's folders); pick another")]
    ReservedId(String),
    #[error("cannot create the iceoryx2 node {node}: {source}")]
    Node {
        node: String,
        #[source]
        source: Iceoryx2Error,
    },
    #[error("cannot open service {service}: {source}")]
    Service {
        service: String,
        #[source]
        source: Iceoryx2Error,
    },
    #[error("cannot create a port on {service}: {source}")]
    Port {
        service: String,
        #[source]
        source: Iceoryx2Error,
    },
    #[error("cannot send on {service}: {source}")]
    Send {
        service: String,
        #[source]
        source: Iceoryx2Error,
    },
    #[error("cannot receive on {service}: {source}")]
    Receive {
        service: String,
        #[source]
        source: Iceoryx2Error,
    },
    #[error("message for {service} has {len} tokens, over the maximum of {max}")]
    Oversize { service: String, len: usize, max: usize },
    #[error("waiting failed: {0}")]
    Wait(#[source] Iceoryx2Error),
}

fn err_service(service: &str, e: impl std::error::Error + Send + Sync + 'static) -> BusError {
    BusError::Service { service: service.to_string(), source: Box::new(e) }
}
fn err_port(service: &str, e: impl std::error::Error + Send + Sync + 'static) -> BusError {
    BusError::Port { service: service.to_string(), source: Box::new(e) }
}
fn err_send(service: &str, e: impl std::error::Error + Send + Sync + 'static) -> BusError {
    BusError::Send { service: service.to_string(), source: Box::new(e) }
}
fn err_recv(service: &str, e: impl std::error::Error + Send + Sync + 'static) -> BusError {
    BusError::Receive { service: service.to_string(), source: Box::new(e) }
}
fn err_wait(e: impl std::error::Error + Send + Sync + 'static) -> BusError {
    BusError::Wait(Box::new(e))
}

/// Ids no constellation may have: the runtime directory's own folders.
pub const RESERVED_IDS: &[&str] = &["state", "logs", "keys"];

/// The name of one constellation; everything it creates in shared memory is keyed by it.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ConstellationId(String);

impl ConstellationId {
    /// Validates an id: 1-24 characters of `a-z`, `0-9`, `-` (it becomes part of file names, so
    /// no separators and no dots), not one of the [`RESERVED_IDS`].
    pub fn new(id: &str) -> Result<Self, BusError> {
        let ok = !id.is_empty()
            && id.len() <= 24
            && id.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-');
        if !ok {
            return Err(BusError::InvalidId(id.to_string()));
        }
        if RESERVED_IDS.contains(&id) {
            return Err(BusError::ReservedId(id.to_string()));
        }
        Ok(Self(id.to_string()))
    }

    /// The id as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Prefix of this constellation's files in /dev/shm.
    pub fn shm_prefix(&self) -> String {
        format!("iox2_cb_{}_", self.0)
    }

    /// Folder of this constellation's iceoryx2 bookkeeping.
    pub fn root_dir(&self) -> PathBuf {
        // A folder of its own directly under /tmp, with no shared parent: removing a shared
        // parent when it looked empty raced with another constellation creating its folder in it.
        PathBuf::from(format!("/tmp/iceoryx2-cotbus-{}", self.0))
    }

    /// The iceoryx2 configuration of this constellation (built in code: no config file is needed).
    pub fn config(&self) -> Config {
        let mut config = Config::default();
        // Both values are validated above to be short and file-name safe.
        if let Ok(prefix) = FileName::new(self.shm_prefix().as_bytes()) {
            config.global.prefix = prefix;
        }
        if let Ok(root) = Path::new(self.root_dir().to_string_lossy().as_bytes()) {
            config.global.set_root_path(&root);
        }
        config
    }

    /// The full iceoryx2 service name of `topic`.
    pub fn service_name(&self, topic: &str) -> String {
        format!("cotbus/{}/{}", self.0, topic)
    }

    /// Removes every file this constellation left in /dev/shm and its bookkeeping folder. Call only
    /// when none of its processes runs any more. Returns how many /dev/shm files were removed.
    pub fn remove_leftovers(&self) -> usize {
        let prefix = self.shm_prefix();
        let mut removed = 0;
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for entry in entries.flatten() {
                if entry.file_name().to_string_lossy().starts_with(&prefix)
                    && std::fs::remove_file(entry.path()).is_ok()
                {
                    removed += 1;
                }
            }
        }
        let _ = std::fs::remove_dir_all(self.root_dir());
        removed
    }

    /// How many nodes of live processes this constellation's root folder lists: after its own
    /// services stopped, the external peers and observers still attached. Their ports must be
    /// dropped before the files are swept: a port dropped after the sweep, once a next
    /// constellation of the id has created services of the same names, removes those instead.
    pub fn alive_nodes(&self) -> usize {
        let mut alive = 0;
        let _ = Node::<Svc>::list(&self.config(), |state| {
            if matches!(state, NodeState::Alive(_)) {
                alive += 1;
            }
            CallbackProgression::Continue
        });
        alive
    }

    /// Names of this constellation's files still in /dev/shm (for checks and tests).
    pub fn shm_files(&self) -> Vec<String> {
        let prefix = self.shm_prefix();
        std::fs::read_dir("/dev/shm")
            .map(|entries| {
                entries
                    .flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with(&prefix))
                    .collect()
            })
            .unwrap_or_default()
    }
}

/// A publisher factory with the backpressure its topic asks for (one macro for the factories of
/// fixed-size and slice publishers, which are different types).
macro_rules! with_backpressure {
    ($bus:expr, $topic:expr, $factory:expr) => {
        match (lossless($topic), $bus.wait_for_subscribers) {
            (true, true) => $factory
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(wait_a_while),
            (true, false) => $factory.backpressure_strategy(BackpressureStrategy::DiscardData),
            (false, _) => $factory,
        }
    };
}

/// A waiting publisher's backpressure handler: retry for [`LOSSLESS_WAIT`], then drop the
/// sample for that subscriber.
fn wait_a_while(info: &iceoryx2::port::BackpressureInfo) -> iceoryx2::port::BackpressureAction {
    if info.elapsed_time < LOSSLESS_WAIT {
        iceoryx2::port::BackpressureAction::Retry
    } else {
        iceoryx2::port::BackpressureAction::DiscardData
    }
}

/// Keeps iceoryx2 quiet unless something is wrong (it logs to stderr, which is the service log).
pub fn quiet_iceoryx2_logs() {
    set_log_level(LogLevel::Error);
}

/// One process's attachment to a constellation: an iceoryx2 node and the factories of its ports.
pub struct Bus {
    id: ConstellationId,
    node: Node<Svc>,
    /// How many unread samples a subscriber of a slice topic holds before the publisher
    /// overwrites the oldest (iceoryx2's safe overflow). Every opener of a topic must agree.
    slice_buffer: usize,
    /// This node's publishers of the [`lossless`] topics wait for a full subscriber (a
    /// recording simulator) instead of dropping the sample for it.
    wait_for_subscribers: bool,
}

/// Topics a recording must not lose: camera images and the per-step state. Their services have
/// no safe overflow (a full subscriber's queue is never overwritten). A recording simulator's
/// publishers wait for a full subscriber, up to [`LOSSLESS_WAIT`] a sample; any other
/// publisher of them drops the sample for that subscriber.
pub fn lossless(topic: &str) -> bool {
    matches!(topic, topic::IMAGE | topic::FRAME)
}

/// How long a waiting publisher of a [`lossless`] topic waits for one full subscriber before it
/// drops the sample for it (a subscriber that hangs must not hang the simulator).
pub const LOSSLESS_WAIT: Duration = Duration::from_secs(5);

/// Quality of service shared by every creator and opener of a constellation's services (they
/// must agree to open one); what these leave out is iceoryx2's default ([`crate::schema`] lists
/// both).
pub mod qos {
    /// Publishers per publish-subscribe service.
    pub const MAX_PUBLISHERS: usize = 4;
    /// Subscribers per publish-subscribe service.
    pub const MAX_SUBSCRIBERS: usize = 8;
    /// Unread samples a subscriber holds before the publisher overwrites the oldest.
    pub const SUBSCRIBER_BUFFER: usize = 16;
    /// Nodes per service, of every pattern.
    pub const MAX_NODES: usize = 16;
    /// Clients per request-response service.
    pub const MAX_CLIENTS: usize = 8;
    /// Servers per request-response service.
    pub const MAX_SERVERS: usize = 2;
    /// Requests one client may have in flight.
    pub const MAX_ACTIVE_REQUESTS_PER_CLIENT: usize = 4;
    /// Responses a client holds per request before the server's next one waits.
    pub const MAX_RESPONSE_BUFFER: usize = 4;
    /// The largest event id an event service carries. Data topics notify with id 0 and the
    /// lifecycle event with the roles' ids (1-4). Kept small on purpose: a listener's every
    /// drain swaps one shared counter per possible id, and iceoryx2's default of 255 made that
    /// 256 atomic swaps per wake-up (several microseconds a relayed message).
    pub const EVENT_ID_MAX: usize = 7;
    const _: () = assert!(crate::rendezvous::Role::Actor as usize <= EVENT_ID_MAX);
}
use qos::{EVENT_ID_MAX, MAX_NODES, MAX_PUBLISHERS, MAX_SUBSCRIBERS, SUBSCRIBER_BUFFER};

impl Bus {
    /// Creates this process's node in constellation `id`.
    pub fn open(id: &ConstellationId, node_name: &str) -> Result<Self, BusError> {
        quiet_iceoryx2_logs();
        let config = id.config();
        let name = NodeName::new(node_name)
            .map_err(|e| BusError::Node { node: node_name.to_string(), source: Box::new(e) })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            // The services handle SIGINT/SIGTERM themselves through their WaitSets.
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Svc>()
            .map_err(|e| BusError::Node { node: node_name.to_string(), source: Box::new(e) })?;
        // A crashed predecessor (kill -9) leaves its node marked dead; reclaim its resources now.
        let _ = node.try_cleanup_dead_nodes();
        Ok(Self { id: id.clone(), node, slice_buffer: SUBSCRIBER_BUFFER, wait_for_subscribers: false })
    }

    /// This node's publishers of the [`lossless`] topics wait for full subscribers (up to
    /// [`LOSSLESS_WAIT`] a sample) instead of dropping: for a simulator that is recorded.
    pub fn waiting_for_subscribers(mut self) -> Self {
        self.wait_for_subscribers = true;
        self
    }

    /// Deeper subscriber queues on this node's slice topics: for a process (the latency bench)
    /// whose receiver may fall more than the default 16 samples behind and must not lose one.
    /// Every process on those topics must ask for the same depth.
    pub fn with_slice_buffer(mut self, depth: usize) -> Self {
        self.slice_buffer = depth.max(1);
        self
    }

    /// The constellation this bus belongs to.
    pub fn id(&self) -> &ConstellationId {
        &self.id
    }

    /// The underlying node.
    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }

    /// Announces on the lifecycle event that `role`'s ports are up (the supervisor waits for it).
    pub fn announce_ready(&self, role: crate::rendezvous::Role) -> Result<(), BusError> {
        let notifier = self.notifier(topic::LIFECYCLE)?;
        notifier.notify_with_custom_event_id(EventId::new(role as usize)).map_err(|e| err_send(topic::LIFECYCLE, e))?;
        Ok(())
    }

    fn name(&self, topic: &str) -> Result<(String, ServiceName), BusError> {
        let full = self.id.service_name(topic);
        let name = ServiceName::new(&full).map_err(|e| err_service(&full, e))?;
        Ok((full, name))
    }

    /// The event service paired with `topic`, opened or created with the schema's QoS.
    fn event_service(
        &self,
        topic: &str,
    ) -> Result<(String, iceoryx2::service::port_factory::event::PortFactory<Svc>), BusError> {
        let (full, name) = self.name(topic)?;
        let ev = self
            .node
            .service_builder(&name)
            .event()
            .max_nodes(MAX_NODES)
            .event_id_max_value(EVENT_ID_MAX)
            .open_or_create()
            .map_err(|e| err_service(&full, e))?;
        Ok((full, ev))
    }

    /// A notifier on the event service paired with `topic`.
    pub fn notifier(&self, topic: &str) -> Result<Notifier<Svc>, BusError> {
        let (full, ev) = self.event_service(topic)?;
        ev.notifier_builder().create().map_err(|e| err_port(&full, e))
    }

    /// A listener on the event service paired with `topic`.
    pub fn listener(&self, topic: &str) -> Result<Listener<Svc>, BusError> {
        let (full, ev) = self.event_service(topic)?;
        ev.listener_builder().create().map_err(|e| err_port(&full, e))
    }

    /// A publisher of fixed-size messages on `topic`.
    pub fn outbox<T: Debug + Copy + ZeroCopySend + 'static>(&self, topic: &str) -> Result<Outbox<T>, BusError> {
        let (full, name) = self.name(topic)?;
        let service = self
            .node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .max_nodes(MAX_NODES)
            .enable_safe_overflow(!lossless(topic))
            .open_or_create()
            .map_err(|e| err_service(&full, e))?;
        let publisher = service.publisher_builder();
        let publisher = with_backpressure!(self, topic, publisher);
        let publisher = publisher.create().map_err(|e| err_port(&full, e))?;
        Ok(Outbox { publisher, notifier: self.notifier(topic)?, service: full })
    }

    /// A subscriber of fixed-size messages on `topic`.
    pub fn inbox<T: Debug + Copy + ZeroCopySend + 'static>(&self, topic: &str) -> Result<Inbox<T>, BusError> {
        let (full, name) = self.name(topic)?;
        let service = self
            .node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .max_nodes(MAX_NODES)
            .enable_safe_overflow(!lossless(topic))
            .open_or_create()
            .map_err(|e| err_service(&full, e))?;
        let subscriber =
            service.subscriber_builder().buffer_size(SUBSCRIBER_BUFFER).create().map_err(|e| err_port(&full, e))?;
        Ok(Inbox { subscriber, listener: self.listener(topic)?, service: full, dropped: VersionGate::default() })
    }

    fn slice_service<T: SliceElement, H: SliceHeader>(
        &self,
        topic: &str,
    ) -> Result<(String, iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [T], H>), BusError> {
        let (full, name) = self.name(topic)?;
        let service = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[T]>()
            .user_header::<H>()
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(self.slice_buffer)
            .max_nodes(MAX_NODES)
            .enable_safe_overflow(!lossless(topic))
            .open_or_create()
            .map_err(|e| err_service(&full, e))?;
        Ok((full, service))
    }

    /// A publisher of slices of at most `max_len` elements with a fixed header.
    pub fn slice_outbox<T: SliceElement, H: SliceHeader>(
        &self,
        topic: &str,
        max_len: usize,
    ) -> Result<SliceOutbox<T, H>, BusError> {
        let (full, service) = self.slice_service::<T, H>(topic)?;
        // iceoryx2's default maximum slice length is 1: size the loans for the longest allowed message.
        let publisher =
            service.publisher_builder().initial_max_slice_len(max_len).allocation_strategy(AllocationStrategy::Static);
        let publisher = with_backpressure!(self, topic, publisher);
        let publisher = publisher.create().map_err(|e| err_port(&full, e))?;
        Ok(SliceOutbox { publisher, notifier: self.notifier(topic)?, service: full, max_len })
    }

    /// A subscriber of slices with a fixed header.
    pub fn slice_inbox<T: SliceElement, H: SliceHeader>(&self, topic: &str) -> Result<SliceInbox<T, H>, BusError> {
        let (full, service) = self.slice_service::<T, H>(topic)?;
        let subscriber =
            service.subscriber_builder().buffer_size(self.slice_buffer).create().map_err(|e| err_port(&full, e))?;
        Ok(SliceInbox { subscriber, listener: self.listener(topic)?, service: full, dropped: VersionGate::default() })
    }

    /// A publisher of token-id slices (CoT, instruction) of at most `max_tokens` ids.
    pub fn token_outbox(&self, topic: &str, max_tokens: usize) -> Result<TokenOutbox, BusError> {
        self.slice_outbox(topic, max_tokens)
    }

    /// A subscriber of token-id slices.
    pub fn token_inbox(&self, topic: &str) -> Result<TokenInbox, BusError> {
        self.slice_inbox(topic)
    }

    fn rr_service<Req, Resp>(
        &self,
        topic: &str,
    ) -> Result<
        (String, iceoryx2::service::port_factory::request_response::PortFactory<Svc, Req, (), Resp, ()>),
        BusError,
    >
    where
        Req: Debug + Copy + ZeroCopySend + 'static,
        Resp: Debug + Copy + ZeroCopySend + 'static,
    {
        let (full, name) = self.name(topic)?;
        let service = self
            .node
            .service_builder(&name)
            .request_response::<Req, Resp>()
            .max_clients(qos::MAX_CLIENTS)
            .max_servers(qos::MAX_SERVERS)
            .max_nodes(MAX_NODES)
            .max_active_requests_per_client(qos::MAX_ACTIVE_REQUESTS_PER_CLIENT)
            .max_response_buffer_size(qos::MAX_RESPONSE_BUFFER)
            .open_or_create()
            .map_err(|e| err_service(&full, e))?;
        Ok((full, service))
    }

    /// The serving side of the request-response service `topic`.
    pub fn server<Req, Resp>(&self, topic: &str) -> Result<Server<Req, Resp>, BusError>
    where
        Req: Debug + Copy + ZeroCopySend + 'static,
        Resp: Debug + Copy + ZeroCopySend + 'static,
    {
        let (full, service) = self.rr_service::<Req, Resp>(topic)?;
        let server = service.server_builder().create().map_err(|e| err_port(&full, e))?;
        let reply_topic = format!("{topic}/reply");
        Ok(Server {
            server,
            listener: self.listener(topic)?,
            reply_notifier: self.notifier(&reply_topic)?,
            service: full,
            dropped: VersionGate::default(),
        })
    }

    /// The calling side of the request-response service `topic`.
    pub fn client<Req, Resp>(&self, topic: &str) -> Result<Client<Req, Resp>, BusError>
    where
        Req: Debug + Copy + ZeroCopySend + 'static,
        Resp: Debug + Copy + ZeroCopySend + 'static,
    {
        let (full, service) = self.rr_service::<Req, Resp>(topic)?;
        let client = service.client_builder().create().map_err(|e| err_port(&full, e))?;
        let reply_topic = format!("{topic}/reply");
        Ok(Client {
            client,
            notifier: self.notifier(topic)?,
            reply_listener: self.listener(&reply_topic)?,
            service: full,
        })
    }
}

/// Publishes fixed-size messages and wakes the subscribers.
pub struct Outbox<T: Debug + Copy + ZeroCopySend + 'static> {
    publisher: Publisher<Svc, T, ()>,
    notifier: Notifier<Svc>,
    service: String,
}

impl<T: Debug + Copy + ZeroCopySend + 'static> Outbox<T> {
    /// Sends one message (written straight into shared memory) and notifies. Returns how many
    /// subscribers received it.
    pub fn send(&self, value: T) -> Result<usize, BusError> {
        let sample = self.publisher.loan_uninit().map_err(|e| err_send(&self.service, e))?;
        let n = sample.write_payload(value).send().map_err(|e| err_send(&self.service, e))?;
        self.notifier.notify().map_err(|e| err_send(&self.service, e))?;
        Ok(n)
    }
}

/// Receives fixed-size messages; attach [`Inbox::listener`] to a WaitSet to sleep until one comes.
pub struct Inbox<T: Debug + Copy + ZeroCopySend + 'static> {
    subscriber: Subscriber<Svc, T, ()>,
    listener: Listener<Svc>,
    service: String,
    dropped: VersionGate,
}

/// Counts (and logs) the messages a receiver drops for another schema version.
#[derive(Default)]
struct VersionGate(std::cell::Cell<u64>);

impl VersionGate {
    /// Whether a message of `version` may be read; one of another is counted and logged.
    fn admit(&self, service: &str, version: u32) -> bool {
        if version == crate::SCHEMA_VERSION {
            return true;
        }
        self.0.set(self.0.get() + 1);
        tracing::warn!(
            service,
            version,
            expected = crate::SCHEMA_VERSION,
            dropped = self.0.get(),
            "message of another schema version dropped"
        );
        false
    }

    fn count(&self) -> u64 {
        self.0.get()
    }
}

/// The next message `receive` yields that `gate` admits (by the schema version `version` reads).
/// The listener is drained only once the subscriber looks empty, and the subscriber read once
/// more after it: a receive loop pays one drain (a recv(2) and a pass over the event counters)
/// per wake-up rather than per message, and a message whose wake-up that drain consumed is
/// still returned, so no message is left waiting without a wake-up pending.
fn next_admitted<S>(
    listener: &Listener<Svc>,
    gate: &VersionGate,
    service: &str,
    mut receive: impl FnMut() -> Result<Option<S>, BusError>,
    version: impl Fn(&S) -> u32,
) -> Result<Option<S>, BusError> {
    let mut drained = false;
    loop {
        match receive()? {
            Some(sample) if gate.admit(service, version(&sample)) => return Ok(Some(sample)),
            Some(_) => {}
            None if drained => return Ok(None),
            None => {
                let _ = listener.try_wait(|_| {});
                drained = true;
            }
        }
    }
}

impl<T: Debug + Copy + ZeroCopySend + Versioned + 'static> Inbox<T> {
    /// The listener woken on every send.
    pub fn listener(&self) -> &Listener<Svc> {
        &self.listener
    }

    /// The next waiting message of this schema version, copied out, if any (one of another
    /// version is dropped, logged and counted in [`Inbox::dropped`]). Pending wake-ups are
    /// consumed by the call that finds the inbox empty.
    pub fn try_recv(&self) -> Result<Option<T>, BusError> {
        let sample = next_admitted(
            &self.listener,
            &self.dropped,
            &self.service,
            || self.subscriber.receive().map_err(|e| err_recv(&self.service, e)),
            |s| s.payload().schema_version(),
        )?;
        Ok(sample.map(|s| *s.payload()))
    }

    /// Messages dropped for another schema version since this inbox opened.
    pub fn dropped(&self) -> u64 {
        self.dropped.count()
    }

    /// The full service name.
    pub fn service(&self) -> &str {
        &self.service
    }
}

/// An element type of a slice payload.
pub trait SliceElement: Debug + Copy + ZeroCopySend + 'static {}
impl SliceElement for u32 {}
impl SliceElement for u8 {}

/// A fixed header beside a slice payload, which records the slice's length.
pub trait SliceHeader: Debug + Copy + Default + ZeroCopySend + Versioned + 'static {
    /// Records the payload length (elements).
    fn set_len(&mut self, len: usize);
}

impl SliceHeader for TokenHeader {
    fn set_len(&mut self, len: usize) {
        self.n_tokens = len as u32;
    }
}

impl SliceHeader for crate::messages::ImageHeader {
    fn set_len(&mut self, len: usize) {
        self.n_bytes = len as u32;
    }
}

/// Publishes slices (token ids, image bytes) with a fixed header.
pub struct SliceOutbox<T: SliceElement, H: SliceHeader> {
    publisher: Publisher<Svc, [T], H>,
    notifier: Notifier<Svc>,
    service: String,
    max_len: usize,
}

/// Token-id slices with a [`TokenHeader`] (`cot/*`, `instruction/*`).
pub type TokenOutbox = SliceOutbox<u32, TokenHeader>;
/// Receives token-id slices.
pub type TokenInbox = SliceInbox<u32, TokenHeader>;

impl<T: SliceElement, H: SliceHeader> SliceOutbox<T, H> {
    /// Sends `data` with `header` (its length field is set here). Refuses more than the maximum.
    pub fn send(&self, header: H, data: &[T]) -> Result<usize, BusError> {
        self.send_marked(header, data, |_| {})
    }

    /// As [`Self::send`], with `mark` applied to the header once the payload is in shared memory,
    /// just before the send: a send stamp taken there times the transport, not the copy in.
    pub fn send_marked(&self, mut header: H, data: &[T], mark: impl FnOnce(&mut H)) -> Result<usize, BusError> {
        if data.len() > self.max_len {
            return Err(BusError::Oversize { service: self.service.clone(), len: data.len(), max: self.max_len });
        }
        header.set_len(data.len());
        let sample = self.publisher.loan_slice_uninit(data.len()).map_err(|e| err_send(&self.service, e))?;
        let mut sample = sample.write_from_slice(data);
        mark(&mut header);
        *sample.user_header_mut() = header;
        let n = sample.send().map_err(|e| err_send(&self.service, e))?;
        self.notifier.notify().map_err(|e| err_send(&self.service, e))?;
        Ok(n)
    }
}

/// Receives slices with a fixed header.
pub struct SliceInbox<T: SliceElement, H: SliceHeader> {
    subscriber: Subscriber<Svc, [T], H>,
    listener: Listener<Svc>,
    service: String,
    dropped: VersionGate,
}

impl<T: SliceElement, H: SliceHeader> SliceInbox<T, H> {
    /// The listener woken on every send.
    pub fn listener(&self) -> &Listener<Svc> {
        &self.listener
    }

    /// The next waiting message (header and data copied out), if any.
    pub fn try_recv(&self) -> Result<Option<(H, Vec<T>)>, BusError> {
        self.try_recv_with(|h, data| (*h, data.to_vec()))
    }

    /// The next waiting message of this schema version, read in place in shared memory by
    /// `read` (zero-copy), if any; one of another version is dropped, logged and counted.
    pub fn try_recv_with<R>(&self, read: impl FnOnce(&H, &[T]) -> R) -> Result<Option<R>, BusError> {
        let sample = next_admitted(
            &self.listener,
            &self.dropped,
            &self.service,
            || self.subscriber.receive().map_err(|e| err_recv(&self.service, e)),
            |s| s.user_header().schema_version(),
        )?;
        Ok(sample.map(|s| read(s.user_header(), s.payload())))
    }

    /// Messages dropped for another schema version since this inbox opened.
    pub fn dropped(&self) -> u64 {
        self.dropped.count()
    }
}

/// The serving side of a request-response service.
pub struct Server<Req: Debug + Copy + ZeroCopySend + 'static, Resp: Debug + Copy + ZeroCopySend + 'static> {
    server: IoxServer<Svc, Req, (), Resp, ()>,
    listener: Listener<Svc>,
    reply_notifier: Notifier<Svc>,
    service: String,
    dropped: VersionGate,
}

/// A request being served; answer it with [`Server::reply`].
pub struct Pending<Req: Debug + Copy + ZeroCopySend + 'static, Resp: Debug + Copy + ZeroCopySend + 'static> {
    active: ActiveRequest<Svc, Req, (), Resp, ()>,
}

impl<Req: Debug + Copy + ZeroCopySend + 'static, Resp: Debug + Copy + ZeroCopySend + 'static> Pending<Req, Resp> {
    /// The request.
    pub fn request(&self) -> Req {
        *self.active.payload()
    }
}

impl<Req: Debug + Copy + ZeroCopySend + 'static, Resp: Debug + Copy + ZeroCopySend + 'static> Server<Req, Resp> {
    /// The listener woken when a request arrives.
    pub fn listener(&self) -> &Listener<Svc> {
        &self.listener
    }

    /// The next waiting request of this schema version, if any; one of another version is
    /// dropped unanswered (its caller times out), logged and counted.
    pub fn try_recv(&self) -> Result<Option<Pending<Req, Resp>>, BusError>
    where
        Req: Versioned,
    {
        let active = next_admitted(
            &self.listener,
            &self.dropped,
            &self.service,
            || self.server.receive().map_err(|e| err_recv(&self.service, e)),
            |a| a.payload().schema_version(),
        )?;
        Ok(active.map(|active| Pending { active }))
    }

    /// Answers a request and wakes the caller.
    pub fn reply(&self, pending: Pending<Req, Resp>, response: Resp) -> Result<(), BusError> {
        pending.active.send_copy(response).map_err(|e| err_send(&self.service, e))?;
        self.reply_notifier.notify().map_err(|e| err_send(&self.service, e))?;
        Ok(())
    }
}

/// The calling side of a request-response service.
pub struct Client<Req: Debug + Copy + ZeroCopySend + 'static, Resp: Debug + Copy + ZeroCopySend + 'static> {
    client: IoxClient<Svc, Req, (), Resp, ()>,
    notifier: Notifier<Svc>,
    reply_listener: Listener<Svc>,
    service: String,
}

/// Why a call returned without a response.
#[derive(Debug, thiserror::Error)]
pub enum CallError {
    #[error("no response within {0:?}")]
    Timeout(Duration),
    #[error("call given up by the caller")]
    Abandoned,
    #[error(transparent)]
    Bus(#[from] BusError),
}

impl<Req: Debug + Copy + ZeroCopySend + 'static, Resp: Debug + Copy + ZeroCopySend + 'static> Client<Req, Resp> {
    /// Sends `request` and sleeps on the reply event until the response comes, `timeout` passes, or
    /// `keep_waiting` (asked about every `slice`) says to give up.
    pub fn call(
        &self,
        request: Req,
        timeout: Duration,
        slice: Duration,
        mut keep_waiting: impl FnMut() -> bool,
    ) -> Result<Resp, CallError> {
        let pending = self.client.send_copy(request).map_err(|e| err_send(&self.service, e))?;
        self.notifier.notify().map_err(|e| err_send(&self.service, e))?;
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Some(response) = pending.receive().map_err(|e| err_recv(&self.service, e))? {
                return Ok(*response.payload());
            }
            let now = std::time::Instant::now();
            if now >= deadline {
                return Err(CallError::Timeout(timeout));
            }
            if !keep_waiting() {
                return Err(CallError::Abandoned);
            }
            let _ = self.reply_listener.timed_wait(|_| {}, slice.min(deadline - now));
        }
    }
}

/// A WaitSet that returns early on SIGINT/SIGTERM, so services stop cleanly.
pub fn new_waitset() -> Result<WaitSet<Svc>, BusError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Svc>()
        .map_err(err_wait)
}

/// Attaches a listener to a WaitSet; keep the guard alive as long as the attachment should last.
pub fn attach<'w, 'a>(
    waitset: &'w WaitSet<Svc>,
    listener: &'a Listener<Svc>,
) -> Result<WaitSetGuard<'w, 'a, Svc>, BusError> {
    waitset.attach_notification(listener).map_err(err_wait)
}

/// Set once any wait of this process saw SIGINT/SIGTERM. iceoryx2 reports a termination request
/// to the one wait that catches it and then forgets it, so a service whose inner loop (a chunk
/// wait) sees it would otherwise go on in its outer loop and never stop.
static TERMINATION_REQUESTED: AtomicBool = AtomicBool::new(false);

/// Whether this process was asked to terminate (sticky: true from the first wait that saw it).
pub fn termination_requested() -> bool {
    TERMINATION_REQUESTED.load(Ordering::SeqCst)
}

/// Records a termination request seen outside [`wait`] (a node's own wait).
pub fn note_termination_request() {
    TERMINATION_REQUESTED.store(true, Ordering::SeqCst);
}

/// Sleeps until any attached listener fires or `timeout` passes; false when the process was asked
/// to terminate (SIGINT/SIGTERM), at this wait or at any earlier one.
pub fn wait(waitset: &WaitSet<Svc>, timeout: Duration) -> Result<bool, BusError> {
    if termination_requested() {
        return Ok(false);
    }
    let result =
        waitset.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout).map_err(err_wait)?;
    if matches!(result, iceoryx2::waitset::WaitSetRunResult::TerminationRequest) {
        note_termination_request();
        return Ok(false);
    }
    Ok(true)
}
