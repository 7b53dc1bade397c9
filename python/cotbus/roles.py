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
import time
from collections import OrderedDict
from typing import Optional, Sequence

import iceoryx2 as iox2

from . import messages as msg
from .bus import Constellation, CotbusError, connect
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


class Actor:
    """Override :meth:`act`; :meth:`serve` fills the actor slot of a constellation."""

    #: The name the supervisor records this actor under (``external:NAME``).
    name = "python-actor"

    def act(self, observation, instruction: str, cot: str, instruction_ids: Sequence[int], cot_ids: Sequence[int]):
        """The 10 rows of 7 values in [-1, 1] (dx, dy, dz, droll, dpitch, dyaw, gripper) that
        answer one cycle. ``observation`` is a :class:`cotbus.messages.Observation`, ``cot``
        the text between ``<think>`` and ``</think>``."""
        raise NotImplementedError

    def serve(self, cid: str, timeout: float = 120.0, once: bool = False, vocab: Optional[Vocab] = None) -> int:
        """Waits for constellation ``cid`` to wait for an external actor, fills the slot and
        answers cycles until SIGINT/SIGTERM. When the constellation goes down it waits for the
        next one of the same id, unless ``once``. Returns the chunks sent."""
        vocab = vocab or Vocab()
        sent = 0
        while True:
            con = connect(cid, timeout=timeout, name=f"actor-{self.name}", slot="actor")
            stopped, n = self._serve_one(con, vocab)
            sent += n
            if stopped or once:
                return sent

    def _serve_one(self, con: Constellation, vocab: Vocab):
        observations = con.subscriber("observation")
        instructions = con.subscriber("instruction/delivered")
        cots = con.subscriber("cot/delivered")
        actions = con.publisher("action")
        key = con.key("signing")
        waitset = con.waitset()
        guards = [waitset.attach_notification(s.listener) for s in (observations, instructions, cots)]
        con.announce("actor", self.name)
        pending_obs, pending_instr, pending_cot = _Pending(), _Pending(), _Pending()
        sent = 0
        while True:
            _, result = waitset.wait_and_process_with_timeout(iox2.Duration.from_millis(500))
            if result in (iox2.WaitSetRunResult.TerminationRequest, iox2.WaitSetRunResult.Interrupt):
                del guards
                return True, sent
            if not con.alive():
                del guards
                return False, sent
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
        chunk.stamp = ch.stamp
        for mine, theirs in zip(chunk.stamp.hops, ih.stamp.hops):
            if mine.send_ns == 0:
                mine.send_ns, mine.recv_ns = theirs.send_ns, theirs.recv_ns
        chunk.stamp.hops[HOP_ACTION].send_ns = monotonic_ns()
        if key is not None:
            sign_chunk(key, chunk)
        return chunk
