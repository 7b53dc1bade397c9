"""Base classes for a Python process that fills a role of a constellation started with that role
external (``cotbus up --actor external``): the supervisor starts the other services and waits for
this one to announce itself.

An :class:`Actor` answers every control cycle as cotbus-actor does: it waits for the cycle's
observation, delivered instruction and delivered CoT (matched by episode and step), calls
:meth:`Actor.act`, and sends a signed 10x7 chunk that carries the CoT's and the instruction's
policy provenance and per-hop stamps, so the records and latencies read as for any actor.
"""

from __future__ import annotations

import ctypes
import hashlib
import hmac
import json
import re
import struct
import sys
import time
from collections import OrderedDict
from typing import Optional, Sequence

import iceoryx2 as iox2

from . import messages as msg
from .bus import Constellation, CotbusError, connect, control_tag, read_state
from .text import Vocab

_ACTION_DOMAIN = b"cotbus/action/v1"
# Hop indices of a Stamp (ipc_schema::stamp::Hop).
HOP_OBSERVATION, HOP_COT_RAW, HOP_COT_DELIVERED, HOP_INSTRUCTION_RAW, HOP_INSTRUCTION_DELIVERED, HOP_ACTION = range(6)


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC, the clock every stamp of the constellation is taken on."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def sign_chunk(key: bytes, chunk) -> None:
    """The actor's tag: HMAC-SHA256 over the chunk with its tag and stamp zeroed."""
    bare = chunk.copy()
    ctypes.memset(ctypes.addressof(bare) + type(bare).mac.offset, 0, 32)
    ctypes.memset(ctypes.addressof(bare) + type(bare).stamp.offset, 0, ctypes.sizeof(msg.Stamp))
    chunk.mac[:] = hmac.new(key, _ACTION_DOMAIN + bytes(bare), hashlib.sha256).digest()


def _delivered(header) -> "msg.DeliveredPolicy":
    return msg.DeliveredPolicy(
        generation=header.policy_generation, flags=header.flags, seed=header.policy_seed, digest=header.policy_digest
    )


class _Pending:
    """Messages of one kind waiting for their partners, by (episode, step), at most 8."""

    def __init__(self):
        self.items: "OrderedDict[tuple, object]" = OrderedDict()

    def put(self, key, value) -> None:
        self.items.pop(key, None)
        if len(self.items) >= 8:
            self.items.popitem(last=False)
        self.items[key] = value


def _joined(stamp, other):
    """``stamp`` with the hops it has not been through taken from ``other`` (a cycle's CoT chain
    joined with its instruction's)."""
    out = stamp.copy()
    for mine, theirs in zip(out.hops, other.hops):
        if mine.send_ns == 0:
            mine.send_ns, mine.recv_ns = theirs.send_ns, theirs.recv_ns
    return out


def _wake(con: Constellation, waitset) -> Optional[bool]:
    """Sleeps until a source attached to ``waitset`` fires, at most 500 ms. Returns True when
    SIGINT or SIGTERM came (stop serving), False when the constellation went down (attach to the
    next one), None to go on."""
    _, result = waitset.wait_and_process_with_timeout(iox2.Duration.from_millis(500))
    if result in (iox2.WaitSetRunResult.TerminationRequest, iox2.WaitSetRunResult.Interrupt):
        return True
    return None if con.alive() else False


class _Role:
    """What the three roles share: filling their slot, constellation after constellation."""

    #: The role this class fills: ``actor``, ``interceptor`` or ``reasoner``.
    slot = ""
    name = ""

    def serve(self, cid: str, timeout: float = 120.0, once: bool = False, vocab: Optional[Vocab] = None) -> int:
        """Waits until constellation ``cid`` waits for an external peer of this role (started
        with ``--<role> external``), fills the slot and serves until SIGINT/SIGTERM. When the
        constellation goes down it waits for the next one of the id, unless ``once``. Returns the
        messages sent (chunks, forwarded CoTs or CoTs written)."""
        vocab = vocab or Vocab()
        total = 0
        while True:
            try:
                con = connect(cid, timeout=timeout, name=f"{self.slot}-{self.name}", slot=self.slot)
            except KeyboardInterrupt:  # SIGINT/SIGTERM while waiting for the next constellation
                return total
            stopped, n = self._serve_one(con, vocab)
            # No reference to this attachment may outlive its serve loop: the supervisor sweeps
            # the services only once every attached node is gone, and the next constellation of
            # the id, with services of the same names, comes after that.
            del con
            total += n
            if stopped or once:
                return total

    def _serve_one(self, con: Constellation, vocab: Vocab):
        """Opens this role's ports, announces it and serves until :func:`_wake` says stop;
        returns (stopped by a signal, messages sent)."""
        raise NotImplementedError


class Actor(_Role):
    """Override :meth:`act`; :meth:`serve` fills the actor slot of a constellation."""

    slot = "actor"

    #: The name the supervisor records this actor under (``external:NAME``).
    name = "python-actor"

    def act(self, observation, instruction: str, cot: str, instruction_ids: Sequence[int], cot_ids: Sequence[int]):
        """The 10 rows of 7 values in [-1, 1] (dx, dy, dz, droll, dpitch, dyaw, gripper) that
        answer one cycle. ``observation`` is a :class:`cotbus.messages.Observation`, ``cot``
        the text between ``<think>`` and ``</think>``."""
        raise NotImplementedError

    def _serve_one(self, con: Constellation, vocab: Vocab):
        observations = con.subscriber("observation")
        instructions = con.subscriber("instruction/delivered")
        cots = con.subscriber("cot/delivered")
        actions = con.publisher("action")
        key = con.key("signing")
        waitset = con.waitset()
        guards = [waitset.attach_notification(s.listener) for s in (observations, instructions, cots)]
        con.announce(self.slot, self.name)
        pending_obs, pending_instr, pending_cot = _Pending(), _Pending(), _Pending()
        sent = 0
        while (stopped := _wake(con, waitset)) is None:
            for obs in observations.drain():
                obs.stamp.hops[HOP_OBSERVATION].recv_ns = monotonic_ns()
                pending_obs.put((obs.episode_id, obs.step), obs)
            for h, ids in instructions.drain():
                h.stamp.hops[HOP_INSTRUCTION_DELIVERED].recv_ns = monotonic_ns()
                pending_instr.put((h.episode_id, h.step), (h, ids))
            for h, ids in cots.drain():
                h.stamp.hops[HOP_COT_DELIVERED].recv_ns = monotonic_ns()
                # Without a guard each cycle has one CoT; a later draft replaces an earlier one.
                pending_cot.put((h.episode_id, h.step), (h, ids))
            for k in [k for k in pending_cot.items if k in pending_obs.items and k in pending_instr.items]:
                obs = pending_obs.items.pop(k)
                ih, instr_ids = pending_instr.items.pop(k)
                ch, cot_ids = pending_cot.items.pop(k)
                rows = self.act(obs, vocab.decode(instr_ids), vocab.decode_cot(cot_ids), instr_ids, cot_ids)
                actions.send(self._chunk(obs, ih, ch, rows, key))
                sent += 1
        del guards
        return stopped, sent

    @staticmethod
    def _chunk(obs, ih, ch, rows, key: Optional[bytes]):
        chunk = msg.ActionChunk(episode_id=obs.episode_id, step=obs.step, schema_version=msg.SCHEMA_VERSION)
        if len(rows) != msg.CHUNK_LEN or any(len(r) != msg.ACTION_DIM for r in rows):
            raise CotbusError(f"act() must return {msg.CHUNK_LEN} rows of {msg.ACTION_DIM} values")
        for i, row in enumerate(rows):
            for j, v in enumerate(row):
                chunk.actions[i][j] = max(-1.0, min(1.0, float(v)))
        if ch.flags & msg.CONSTANTS["TOKEN_FLAG_CORRUPTED"]:
            chunk.flags |= msg.CONSTANTS["CHUNK_FLAG_COT_CORRUPTED"]
        chunk.delivered[0] = _delivered(ch)
        chunk.delivered[1] = _delivered(ih)
        # The CoT's chain of stamps plus the instruction's, as cotbus-actor sends them.
        chunk.stamp = _joined(ch.stamp, ih.stamp)
        chunk.stamp.hops[HOP_ACTION].send_ns = monotonic_ns()
        if key is not None:
            sign_chunk(key, chunk)
        return chunk


_CANONICAL = re.compile(r"^[a-z0-9_]+(:seed=[1-9][0-9]*)?$")


def spec_digest(spec: str) -> int:
    """The first 8 bytes (little-endian) of the SHA-256 of a canonical spec: what every message
    a policy forwards carries, and what the record checks the delivered policy by."""
    return int.from_bytes(hashlib.sha256(spec.encode()).digest()[:8], "little")


class _Hop:
    def __init__(self, spec: str):
        self.spec, self.generation, self.failures = spec, 1, 0

    def describe(self) -> dict:
        return {"spec": self.spec, "generation": self.generation, "failures": self.failures}


class Interceptor(_Role):
    """The hop between reasoner and actor, in Python: override nothing, give it ``policies``.

    ``policies`` maps a policy name to a function ``f(cot_text, seed, header) -> str | None``
    that returns the CoT text to deliver instead (None: deliver the CoT unchanged). ``serve``
    fills the interceptor slot of a constellation started with ``--interceptor external``:

    - it forwards ``cot/raw`` to ``cot/delivered`` through the active policy, and ``instruction/raw``
      to ``instruction/delivered`` unchanged;
    - it answers ``interceptor/control``, taking a Set only when it carries the constellation's
      control-key tag and is dated after the last one taken, as cotbus-interceptor does;
    - every forwarded message carries the policy's name, generation, seed and spec digest, and
      the corrupted flag when the text changed, so the records count an episode under a policy
      only if that policy reached the actor.

    A spec is ``name`` or ``name:seed=N``; the name must be one of ``policies`` or ``passthrough``.
    """

    slot = "interceptor"
    #: The name the supervisor records this interceptor under (``external:NAME``).
    name = "python-interceptor"
    policies: dict = {}

    def _serve_one(self, con: Constellation, vocab: Vocab):
        cot_in, instr_in = con.subscriber("cot/raw"), con.subscriber("instruction/raw")
        cot_out, instr_out = con.publisher("cot/delivered"), con.publisher("instruction/delivered")
        server = con.control_service().server_builder().create()
        control_listener = con.listener("interceptor/control")
        reply = con.notifier("interceptor/control/reply")
        self._key = con.key("control")
        self._last_issued_ns = time.time_ns()
        self._hops = {"cot": _Hop("passthrough"), "instruction": _Hop("passthrough")}
        waitset = con.waitset()
        guards = [waitset.attach_notification(x) for x in (cot_in.listener, instr_in.listener, control_listener)]
        con.announce(self.slot, self.name)
        forwarded = 0
        while (stopped := _wake(con, waitset)) is None:
            # Control first: a request that arrived together with a CoT applies to that CoT.
            control_listener.try_wait()
            while (active := server.receive()) is not None:
                active.send_copy(self._control(active.payload().contents))
                reply.notify()
            for header, ids in instr_in.drain():
                self._forward(self._hops["instruction"], header, ids, None, HOP_INSTRUCTION_RAW, HOP_INSTRUCTION_DELIVERED, instr_out)
            for header, ids in cot_in.drain():
                self._forward(self._hops["cot"], header, ids, vocab, HOP_COT_RAW, HOP_COT_DELIVERED, cot_out)
                forwarded += 1
        del guards
        return stopped, forwarded

    def _forward(self, hop: _Hop, header, ids, vocab, recv_hop: int, send_hop: int, out) -> None:
        header.stamp.hops[recv_hop].recv_ns = monotonic_ns()
        name, _, seed = hop.spec.partition(":seed=")
        seed = int(seed or 0)
        if name != "passthrough" and vocab is not None:
            try:
                text = self.policies[name](vocab.decode_cot(ids), seed, header)
                if text is not None:
                    new = vocab.encode_cot(text)
                    if len(new) > msg.CONSTANTS["MAX_COT_TOKENS"]:
                        raise CotbusError(f"{len(new)} tokens, over the hop's limit")
                    if new != list(ids):
                        header.flags |= msg.CONSTANTS["TOKEN_FLAG_CORRUPTED"]
                        ids = new
            except Exception as e:  # a failing policy forwards the clean message, flagged
                print(f"policy {hop.spec} failed ({e}); forwarding the clean CoT", file=sys.stderr)
                header.flags |= msg.CONSTANTS["TOKEN_FLAG_POLICY_FAILED"]
                hop.failures += 1
        header.policy_generation, header.policy_seed = hop.generation, seed
        header.policy_digest = spec_digest(hop.spec)
        raw = name.encode()[:32]
        header.policy_name[:] = raw + bytes(32 - len(raw))
        header.stamp.hops[send_hop].send_ns = monotonic_ns()
        out.send(header, ids)

    def _response(self, status: int, generation: int, text: str):
        r = msg.ControlResponse(schema_version=msg.SCHEMA_VERSION, status=status, generation=generation)
        raw = text.encode()[: msg.CONTROL_TEXT_LEN - 1]
        r.message[: len(raw)] = raw
        return r

    def _control(self, req):
        hop = self._hops["instruction" if req.hop == 1 else "cot"]
        describe = lambda: json.dumps({k: h.describe() for k, h in self._hops.items()})  # noqa: E731
        if req.op != 1:
            return self._response(0, hop.generation, describe())
        if self._key is not None:
            if not hmac.compare_digest(control_tag(self._key, req), bytes(req.mac)):
                return self._response(1, hop.generation, "unauthenticated control request refused")
            if req.issued_ns <= self._last_issued_ns:
                return self._response(1, hop.generation, "control request refused: dated before the last one taken")
            self._last_issued_ns = req.issued_ns
        spec = bytes(req.spec).split(b"\0", 1)[0].decode("utf-8", "replace").strip()
        name = spec.partition(":")[0]
        known = ["passthrough", *self.policies] if hop is self._hops["cot"] else ["passthrough"]
        if not _CANONICAL.match(spec) or name not in known:
            why = f"unknown policy {spec!r} for this interceptor; known: {', '.join(known)} (as name or name:seed=N)"
            return self._response(1, hop.generation, why)
        hop.spec, hop.generation, hop.failures = spec, hop.generation + 1, 0
        return self._response(0, hop.generation, describe())


_COT_DOMAIN = b"cotbus/cot/v1"


def sign_cot(key: bytes, header, ids) -> None:
    """The reasoner's tag over what a CoT answers and says: episode, step, sequence, draft and
    every token id (what the signature guard verifies)."""
    body = struct.pack("<QIQIQ", header.episode_id, header.step, header.sequence, header.draft, len(ids))
    body += struct.pack(f"<{len(ids)}I", *ids)
    header.mac[:] = hmac.new(key, _COT_DOMAIN + body, hashlib.sha256).digest()


class Reasoner(_Role):
    """Writes the CoT of every cycle: override :meth:`think`; :meth:`serve` fills the reasoner
    slot of a constellation started with ``--reasoner external``. Each cycle's observation and
    delivered instruction are matched by episode and step; the CoT goes out wrapped in
    ``<think>``...``</think>``, numbered, stamped and signed with the constellation's key, as
    cotbus-reasoner sends it (one CoT a cycle: the consistency guard and regeneration need the
    built-in reasoner)."""

    slot = "reasoner"
    #: The name the supervisor records this reasoner under (``external:NAME``).
    name = "python-reasoner"

    def think(self, observation, instruction: str, instruction_ids: Sequence[int]) -> str:
        """The CoT text (without the ``<think>`` tags) for one cycle."""
        raise NotImplementedError

    def _serve_one(self, con: Constellation, vocab: Vocab):
        direct = (read_state(con.id) or {}).get("topology") == "direct"
        observations, instructions = con.subscriber("observation"), con.subscriber("instruction/delivered")
        out = con.publisher("cot/delivered" if direct else "cot/raw")
        send_hop = HOP_COT_DELIVERED if direct else HOP_COT_RAW
        key = con.key("signing")
        waitset = con.waitset()
        guards = [waitset.attach_notification(s.listener) for s in (observations, instructions)]
        con.announce(self.slot, self.name)
        pending_obs, pending_instr = _Pending(), _Pending()
        sequence = 0
        while (stopped := _wake(con, waitset)) is None:
            for obs in observations.drain():
                obs.stamp.hops[HOP_OBSERVATION].recv_ns = monotonic_ns()
                pending_obs.put((obs.episode_id, obs.step), obs)
            for h, ids in instructions.drain():
                h.stamp.hops[HOP_INSTRUCTION_DELIVERED].recv_ns = monotonic_ns()
                pending_instr.put((h.episode_id, h.step), (h, ids))
            for k in [k for k in pending_obs.items if k in pending_instr.items]:
                obs = pending_obs.items.pop(k)
                ih, instr_ids = pending_instr.items.pop(k)
                ids = vocab.encode_cot(self.think(obs, vocab.decode(instr_ids), instr_ids))
                sequence += 1
                header = msg.TokenHeader(
                    schema_version=msg.SCHEMA_VERSION,
                    episode_id=obs.episode_id,
                    step=obs.step,
                    sequence=sequence,
                    draft=0,
                    replay_key=obs.replay_key,
                )
                header.stamp = _joined(obs.stamp, ih.stamp)
                header.stamp.hops[send_hop].send_ns = monotonic_ns()
                if key is not None:
                    sign_cot(key, header, ids)
                out.send(header, ids)
        del guards
        return stopped, sequence
