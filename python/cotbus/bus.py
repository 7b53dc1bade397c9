"""Attaching to a running cotbus constellation over the PyPI iceoryx2 bindings.

A constellation's services exist only while it is up: ``cotbus up`` removes whatever a previous
constellation of the same id left and creates every service anew, so a peer never creates a
service (a service it made before ``up`` would be orphaned by it). :func:`connect` waits until
the supervisor says the constellation is ready, then opens each service with exactly the type
names and quality of service that ``cotbus schema --json`` lists. When the supervisor that the
peer attached to is gone (``cotbus down``, a crash, a new ``up``), :meth:`Constellation.alive`
turns false and :meth:`Constellation.reattach` waits for the next one and opens everything again.
"""

from __future__ import annotations

import ctypes
import hashlib
import hmac
import json
import os
import re
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import iceoryx2 as iox2

from . import messages as msg

SCHEMA = msg.SCHEMA
_SERVICES = {s["name"].split("/", 2)[2]: s for s in SCHEMA["services"]}
_ID = re.compile(r"^[a-z0-9-]{1,24}$")


class CotbusError(Exception):
    """Something about the constellation that a peer cannot work around: says what and where."""


def _check_id(cid: str) -> str:
    if not _ID.match(cid) or cid in SCHEMA["config"]["reserved_ids"]:
        raise CotbusError(
            f"invalid constellation id {cid!r}: use 1-24 characters from a-z, 0-9 and '-', "
            f"not one of {SCHEMA['config']['reserved_ids']}"
        )
    return cid


def runtime_root() -> Path:
    """The supervisor's runtime folder: ``$XDG_RUNTIME_DIR/cotbus`` where that is a private
    folder of this user, else ``/tmp/cotbus-<uid>`` (the same rule as the supervisor's)."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg:
        try:
            st = os.lstat(xdg)
            if stat.S_ISDIR(st.st_mode) and st.st_uid == os.geteuid() and st.st_mode & 0o077 == 0:
                return Path(xdg) / "cotbus"
        except OSError:
            pass
    return Path(f"/tmp/cotbus-{os.geteuid()}")


def state_dir(cid: str) -> Path:
    """The private folder of constellation ``cid``'s state and keys."""
    return runtime_root() / "state" / cid


@dataclass(frozen=True)
class Supervisor:
    """The supervisor a peer attached to: a pid is reused by the kernel, a start time is not."""

    pid: int
    start_ticks: int
    #: Drawn by the supervisor at every start: one supervisor process may start several
    #: constellations of an id in turn.
    instance: int = 0

    def runs(self) -> bool:
        try:
            fields = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return False
        return int(fields[19]) == self.start_ticks


def read_state(cid: str) -> Optional[dict]:
    """The supervisor's state file of ``cid``, if there is one that parses."""
    try:
        return json.loads((state_dir(cid) / "state.json").read_text())
    except (OSError, ValueError):
        return None


def running_supervisor(cid: str, slot: Optional[str] = None) -> Optional[Supervisor]:
    """The supervisor of ``cid`` if it runs and has said that every service is up, or, with
    ``slot``, that it waits for an external peer to fill that role."""
    state = read_state(cid)
    if not state or not state.get("supervisor"):
        return None
    if not (state.get("ready") or (slot is not None and slot in state.get("awaiting", []))):
        return None
    sup = Supervisor(state["supervisor"]["pid"], state["supervisor"]["start_ticks"], state.get("instance", 0))
    return sup if sup.runs() else None


def wait_up(cid: str, timeout: float = 60.0, poll: float = 0.05, slot: Optional[str] = None) -> Supervisor:
    """Waits until constellation ``cid`` is up (``cotbus up`` or a command that starts one), or
    with ``slot`` until it waits for an external peer of that role (``--actor external``)."""
    deadline = time.monotonic() + timeout
    # A WaitSet paces the polls: once a node of this process exists, iceoryx2's handler takes
    # SIGINT and SIGTERM for good (Python's KeyboardInterrupt no longer comes), and a WaitSet is
    # where a termination request shows. It is raised here as KeyboardInterrupt.
    pacer = _waitset()
    # The interval's guard must live as long as the loop: dropping it detaches the interval.
    guards = [pacer.attach_interval(iox2.Duration.from_secs_f64(poll))]
    while True:
        sup = running_supervisor(cid, slot)
        if sup:
            return sup
        if time.monotonic() >= deadline:
            wanted = f"waits for an external {slot}" if slot else "is up"
            how = f"cotbus up --id {cid} --{slot} external" if slot else f"cotbus up --id {cid}"
            raise CotbusError(
                f"no supervisor of constellation {cid} {wanted} after {timeout:.0f} s "
                f"({state_dir(cid) / 'state.json'}); start one with `{how}`"
            )
        _, result = pacer.wait_and_process_with_timeout(iox2.Duration.from_secs_f64(poll))
        if result in (iox2.WaitSetRunResult.TerminationRequest, iox2.WaitSetRunResult.Interrupt):
            del guards
            raise KeyboardInterrupt(f"terminated while waiting for constellation {cid}")


def _waitset():
    return iox2.WaitSetBuilder.new().signal_handling_mode(iox2.SignalHandlingMode.HandleTerminationRequests).create(
        iox2.ServiceType.Ipc
    )


def config_for(cid: str):
    """The iceoryx2 config of constellation ``cid``: its file prefix and root folder."""
    cfg = iox2.config.default()
    cfg.global_cfg.prefix = iox2.FileName.new(SCHEMA["config"]["prefix"].replace("{id}", cid))
    root = SCHEMA["config"]["root_path"].replace("{id}", cid)
    cfg.global_cfg.root_path = iox2.Path.new(root if root.endswith("/") else root + "/")
    return cfg


def _service(topic: str, pattern: str) -> dict:
    svc = _SERVICES.get(topic)
    if svc is None or svc["pattern"] != pattern:
        raise CotbusError(f"no {pattern} service {topic!r} in the schema (known: {sorted(_SERVICES)})")
    return svc


_ELEMENTS = {"u32": ctypes.c_uint32, "u8": ctypes.c_uint8}


def _publish_subscribe(con: "Constellation", topic: str):
    """The builder of a publish-subscribe service with the payload type and the quality of
    service the schema gives it (what publishers and subscribers share), and that QoS."""
    svc = _service(topic, "publish_subscribe")
    q, payload = svc["qos"], svc["payload"]
    builder = con.node.service_builder(con.name(topic))
    if payload["variant"] == "dynamic":
        builder = builder.publish_subscribe(iox2.Slice[_ELEMENTS[payload["type_name"]]])
        builder = builder.user_header(msg.MESSAGES[payload["user_header"]])
    else:
        builder = builder.publish_subscribe(msg.MESSAGES[payload["type_name"]])
    builder = (
        builder.max_publishers(q["max_publishers"])
        .max_subscribers(q["max_subscribers"])
        .max_nodes(q["max_nodes"])
        .subscriber_max_buffer_size(q["subscriber_max_buffer_size"])
        .history_size(q["history_size"])
        .enable_safe_overflow(q["safe_overflow"])
    )
    return builder, q


class Subscriber:
    """Receives one topic. ``receive()`` returns the next message of this schema version, copied
    out of shared memory, or None; messages of another version are counted in ``dropped``.
    ``listener`` wakes on every send (attach it to a WaitSet, or call :meth:`wait`)."""

    def __init__(self, con: "Constellation", topic: str):
        builder, q = _publish_subscribe(con, topic)
        payload = _service(topic, "publish_subscribe")["payload"]
        self.topic = topic
        self.header_type = msg.MESSAGES.get(payload["user_header"]) if payload["user_header"] else None
        self._element = _ELEMENTS[payload["type_name"]] if payload["variant"] == "dynamic" else None
        # Only a subscriber may ask for this: a publisher that does fails to open.
        builder = builder.subscriber_max_borrowed_samples(q["subscriber_max_borrowed_samples"])
        service = con.open(topic, builder)
        self._sub = service.subscriber_builder().buffer_size(q["subscriber_max_buffer_size"]).create()
        self.listener = con.listener(topic)
        self.dropped = 0

    def _admit(self, version: int) -> bool:
        if version == msg.SCHEMA_VERSION:
            return True
        self.dropped += 1
        return False

    def receive(self):
        """The next message: a structure, or for a slice topic ``(header, list_of_elements)``."""
        while True:
            sample = self._sub.receive()
            if sample is None:
                return None
            if self._element is None:
                value = sample.payload().contents.copy()
                if self._admit(value.schema_version):
                    return value
                continue
            header = sample.user_header().contents.copy()
            if not self._admit(header.schema_version):
                continue
            # The bindings' Slice.len() counts bytes, not elements, for a u32 slice: the header
            # says how many elements were sent.
            n = header.n_tokens if hasattr(header, "n_tokens") else header.n_bytes
            data = (self._element * n).from_address(sample.payload().as_ptr())
            return header, list(data) if self._element is ctypes.c_uint32 else bytes(data)

    def drain(self):
        """Every waiting message, oldest first (the pending wake-ups consumed too)."""
        self.listener.try_wait()
        out = []
        while (m := self.receive()) is not None:
            out.append(m)
        return out

    def wait(self, timeout: float):
        """Sleeps until a message comes (or ``timeout`` seconds pass); returns it or None."""
        m = self.receive()
        if m is not None:
            return m
        self.listener.timed_wait(iox2.Duration.from_secs_f64(timeout))
        return self.receive()


class Publisher:
    """Sends on one topic and wakes its subscribers."""

    def __init__(self, con: "Constellation", topic: str):
        builder, _ = _publish_subscribe(con, topic)
        payload = _service(topic, "publish_subscribe")["payload"]
        self.topic = topic
        self._slice = payload["variant"] == "dynamic"
        if self._slice:
            self._element = _ELEMENTS[payload["type_name"]]
            self.header_type = msg.MESSAGES[payload["user_header"]]
        service = con.open(topic, builder)
        factory = service.publisher_builder()
        if self._slice:
            self.max_len = payload["max_slice_len"]
            factory = factory.initial_max_slice_len(self.max_len).allocation_strategy(iox2.AllocationStrategy.Static)
        self._pub = factory.create()
        self.notifier = con.notifier(topic)

    def send(self, value, data=None) -> None:
        """Sends a structure, or for a slice topic ``send(header, elements)`` (the header's
        length field is set here; more than the topic's limit is refused)."""
        if not self._slice:
            self._pub.send_copy(value)
        else:
            data = list(data or [])
            if len(data) > self.max_len:
                raise CotbusError(f"{self.topic}: {len(data)} elements, over the limit of {self.max_len}")
            if hasattr(value, "n_tokens"):
                value.n_tokens = len(data)
            else:
                value.n_bytes = len(data)
            sample = self._pub.loan_slice_uninit(len(data))
            if data:
                array = (self._element * len(data))(*data)
                ctypes.memmove(sample.payload().as_ptr(), array, ctypes.sizeof(array))
            ctypes.memmove(sample.user_header_ptr, ctypes.byref(value), ctypes.sizeof(value))
            sample.assume_init().send()
        self.notifier.notify()


class Constellation:
    """One peer's attachment to constellation ``id``: an iceoryx2 node with its config."""

    def __init__(self, cid: str, timeout: float = 60.0, name: str = "python-peer", slot: Optional[str] = None):
        self.id = _check_id(cid)
        self.node_name = name
        self.slot = slot
        self._timeout = timeout
        self._attach()

    def _attach(self) -> None:
        self.supervisor = wait_up(self.id, self._timeout, slot=self.slot)
        iox2.set_log_level(iox2.LogLevel.Error)
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(self.node_name))
            .config(config_for(self.id))
            .signal_handling_mode(iox2.SignalHandlingMode.HandleTerminationRequests)
            .create(iox2.ServiceType.Ipc)
        )

    def name(self, topic: str):
        return iox2.ServiceName.new(SCHEMA["config"]["service_name"].replace("{id}", self.id).replace("<topic>", topic))

    def open(self, topic: str, builder):
        """Opens a service of the running constellation. An observer never creates one (a
        service it made before ``up`` would be orphaned). A peer filling a slot may: it attaches
        only while the supervisor waits for it, after ``up`` has set everything up anew, and
        the services it serves itself (the interceptor's control service) exist only once it
        makes them."""
        try:
            return builder.open_or_create() if self.slot else builder.open()
        except Exception as e:  # the bindings raise one exception class per failure kind
            if not self.alive():
                raise CotbusError(f"constellation {self.id} went down while opening {topic}") from e
            raise CotbusError(
                f"cannot open {topic} of constellation {self.id}: {type(e).__name__} {e} "
                f"(this package's schema is version {msg.SCHEMA_VERSION}; "
                f"compare with `cotbus schema --json` of the cotbus that runs)"
            ) from e

    def _event(self, topic: str):
        q = next(s for s in SCHEMA["services"] if s["pattern"] == "event")["qos"]
        builder = (
            self.node.service_builder(self.name(topic))
            .event()
            .max_nodes(q["max_nodes"])
            .max_listeners(q["max_listeners"])
            .max_notifiers(q["max_notifiers"])
            .event_id_max_value(q["event_id_max_value"])
        )
        return self.open(topic + " (event)", builder)

    def listener(self, topic: str):
        """A listener on the event service paired with ``topic``."""
        return self._event(topic).listener_builder().create()

    def notifier(self, topic: str):
        """A notifier on the event service paired with ``topic``."""
        return self._event(topic).notifier_builder().create()

    def control_service(self):
        """The interceptor's control service (request-response), with the schema's QoS: its
        clients and its server open it alike."""
        q = _service("interceptor/control", "request_response")["qos"]
        builder = (
            self.node.service_builder(self.name("interceptor/control"))
            .request_response(msg.ControlRequest, msg.ControlResponse)
            .max_clients(q["max_clients"])
            .max_servers(q["max_servers"])
            .max_nodes(q["max_nodes"])
            .max_active_requests_per_client(q["max_active_requests_per_client"])
            .max_response_buffer_size(q["max_response_buffer_size"])
            .max_loaned_requests(q["max_loaned_requests"])
            .max_borrowed_responses_per_pending_response(q["max_borrowed_responses_per_pending_response"])
            .enable_safe_overflow_for_requests(q["safe_overflow_for_requests"])
            .enable_safe_overflow_for_responses(q["safe_overflow_for_responses"])
        )
        return self.open("interceptor/control", builder)

    def subscriber(self, topic: str) -> Subscriber:
        return Subscriber(self, topic)

    def publisher(self, topic: str) -> Publisher:
        return Publisher(self, topic)

    def alive(self) -> bool:
        """Whether the supervisor this peer attached to still runs (false after ``cotbus down``,
        a crash or a new ``up``: the services the peer holds are then orphaned)."""
        state = read_state(self.id) or {}
        recorded = state.get("supervisor") or {}
        now = (recorded.get("pid"), recorded.get("start_ticks"), state.get("instance", 0))
        same = now == (self.supervisor.pid, self.supervisor.start_ticks, self.supervisor.instance)
        return same and self.supervisor.runs()

    def reattach(self) -> None:
        """Waits for the constellation to be up again and opens a fresh node; ports opened
        before are orphaned and must be opened again."""
        self.node = None
        self._attach()

    def waitset(self):
        """A WaitSet that reports SIGINT and SIGTERM as termination requests."""
        return _waitset()

    def announce(self, role: str, name: str) -> None:
        """Tells the supervisor that this process fills ``role`` under ``name`` (1-48 characters
        of a-z, 0-9, '-', '_', '.'; records name the role ``external:NAME``): its file in the
        state folder first, then the lifecycle event with the role's id. Open every port first:
        the supervisor starts episodes as soon as it hears this."""
        if not re.match(r"^[a-z0-9._-]{1,48}$", name):
            raise CotbusError(f"peer name {name!r}: use 1-48 characters of a-z, 0-9, '-', '_', '.'")
        event_id = SCHEMA["lifecycle_event_ids"][role]
        body = json.dumps({"name": name, "pid": os.getpid()}).encode()
        _write_atomically(state_dir(self.id) / f"external-{role}.json", body)
        self.notifier("lifecycle").notify_with_custom_event_id(iox2.EventId.new(event_id))

    def key(self, which: str = "signing") -> Optional[bytes]:
        """The constellation's ``signing`` key (CoT and chunk tags) or ``control`` key, read from
        its private state folder; None for a constellation without one."""
        path = state_dir(self.id) / f"{which}.key"
        return path.read_bytes() if path.exists() else None

    def control(self) -> "ControlClient":
        return ControlClient(self)


def connect(cid: str, timeout: float = 60.0, name: str = "python-peer", slot: Optional[str] = None) -> Constellation:
    """Waits for constellation ``cid`` to be up (with ``slot``: to wait for an external peer of
    that role) and attaches to it."""
    return Constellation(cid, timeout, name, slot)


_CONTROL_DOMAIN = b"cotbus/control/v1"
HOPS = {"cot": 0, "instruction": 1}


def control_tag(key: bytes, req) -> bytes:
    """The control key's HMAC-SHA256 over a control request with its tag zeroed: what a client
    signs and the interceptor verifies."""
    bare = req.copy()
    bare.mac[:] = bytes(32)
    return hmac.new(key, _CONTROL_DOMAIN + bytes(bare), hashlib.sha256).digest()


class ControlClient:
    """Gets and sets the interceptor's policies, as ``cotbus policy`` does: a Set is signed with
    the constellation's control key (read from its private state folder) and dated, so the
    interceptor takes it once."""

    def __init__(self, con: Constellation):
        self._client = con.control_service().client_builder().create()
        self._notifier = con.notifier("interceptor/control")
        self._reply = con.listener("interceptor/control/reply")
        self._id = con.id
        key_file = state_dir(con.id) / "control.key"
        self._key = key_file.read_bytes() if key_file.exists() else None

    def _call(self, req, timeout: float):
        req.schema_version = msg.SCHEMA_VERSION
        if self._key is not None:
            req.mac[:] = control_tag(self._key, req)
        pending = self._client.send_copy(req)
        self._notifier.notify()
        deadline = time.monotonic() + timeout
        while True:
            response = pending.receive()
            if response is not None:
                return response.payload().contents.copy()
            left = deadline - time.monotonic()
            if left <= 0:
                raise CotbusError(f"the interceptor did not answer within {timeout} s")
            self._reply.timed_wait(iox2.Duration.from_secs_f64(min(left, 0.1)))

    def get(self, timeout: float = 5.0) -> dict:
        """The active policies, as the interceptor reports them."""
        req = msg.ControlRequest(op=0, hop=HOPS["cot"])
        r = self._call(req, timeout)
        return json.loads(r.text)

    def set(self, spec: str, hop: str = "cot", timeout: float = 5.0) -> int:
        """Replaces the policy of ``hop`` (a name, short form or JSON spec); returns the new
        generation. A refused spec raises CotbusError with the interceptor's reason."""
        raw = spec.encode()
        if len(raw) >= msg.CONTROL_TEXT_LEN:
            raise CotbusError(f"policy spec of {len(raw)} bytes, over the limit of {msg.CONTROL_TEXT_LEN - 1}")
        req = msg.ControlRequest(op=1, hop=HOPS[hop], issued_ns=time.time_ns())
        req.spec[: len(raw)] = raw
        r = self._call(req, timeout)
        if r.status != 0:
            raise CotbusError(f"policy {spec!r} refused: {r.text}")
        # As `cotbus policy set` does: the interceptor's report of both hops becomes the desired
        # state, so an interceptor the supervisor restarts comes back with this policy.
        _write_atomically(state_dir(self._id) / "policies.json", json.dumps(json.loads(r.text), indent=2).encode())
        return r.generation


def _write_atomically(path: Path, data: bytes) -> None:
    """A fresh 0600 file beside ``path`` (never through a link), renamed over it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.rename(tmp, path)
