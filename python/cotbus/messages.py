"""The messages of a cotbus constellation as ctypes structures.

Each structure names the iceoryx2 type it is (``type_name``), so a service opens only when the
Rust side created it with the same type. At import every layout is compared, field by field,
with ``schema.json`` (the output of ``cotbus schema --json`` for the cotbus this package belongs
to); a mismatch raises :class:`SchemaMismatch` naming the type and the field, instead of
reading shared memory through a wrong layout.
"""

from __future__ import annotations

import ctypes
import json
from importlib import resources

u8, u32, u64, f32 = ctypes.c_uint8, ctypes.c_uint32, ctypes.c_uint64, ctypes.c_float


class SchemaMismatch(Exception):
    """A ctypes layout of this package differs from the schema it was built for."""


class _Message(ctypes.Structure):
    """A message type; ``_type_name_`` is what iceoryx2 compares."""

    _type_name_ = ""

    @classmethod
    def type_name(cls) -> str:
        return cls._type_name_

    def copy(self):
        """A copy that owns its memory (a received sample's payload is only lent)."""
        out = type(self)()
        ctypes.memmove(ctypes.byref(out), ctypes.byref(self), ctypes.sizeof(self))
        return out


def _message(name: str, fields: list) -> type:
    return type(name, (_Message,), {"_fields_": fields, "_type_name_": f"cotbus::{name}"})


def _text(field) -> str:
    """A NUL-padded UTF-8 field as text."""
    raw = bytes(field)
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


HOP_COUNT = 6
MAX_ENTITIES = 16
MAX_FIXTURE_JOINTS = 8
CHUNK_LEN = 10
ACTION_DIM = 7
MAX_CHUNKS = 64
CONTROL_TEXT_LEN = 496

HopTimes = _message("HopTimes", [("send_ns", u64), ("recv_ns", u64)])
Stamp = _message("Stamp", [("origin_ns", u64), ("hops", HopTimes * HOP_COUNT)])
EntityPose = _message(
    "EntityPose", [("entity", u32), ("instance", u32), ("pos", f32 * 3), ("quat", f32 * 4)]
)
Observation = _message(
    "Observation",
    [
        ("schema_version", u32),
        ("suite", u32),
        ("task", u32),
        ("n_entities", u32),
        ("episode_id", u64),
        ("step", u32),
        ("max_steps", u32),
        ("eef_pos", f32 * 3),
        ("eef_axis_angle", f32 * 3),
        ("gripper", f32 * 2),
        ("fixture_qpos", f32 * MAX_FIXTURE_JOINTS),
        ("entities", EntityPose * MAX_ENTITIES),
        ("replay_key", u64),
        ("stamp", Stamp),
    ],
)
TokenHeader = _message(
    "TokenHeader",
    [
        ("schema_version", u32),
        ("n_tokens", u32),
        ("episode_id", u64),
        ("step", u32),
        ("policy_generation", u32),
        ("policy_seed", u64),
        ("sequence", u64),
        ("flags", u32),
        ("draft", u32),
        ("policy_digest", u64),
        ("replay_key", u64),
        ("policy_name", u8 * 32),
        ("mac", u8 * 32),
        ("stamp", Stamp),
    ],
)
TokenHeader.policy = property(lambda self: _text(self.policy_name))
ImageHeader = _message(
    "ImageHeader",
    [
        ("schema_version", u32),
        ("camera", u32),
        ("episode_id", u64),
        ("step", u32),
        ("width", u32),
        ("height", u32),
        ("n_bytes", u32),
        ("stamp", Stamp),
    ],
)
DeliveredPolicy = _message(
    "DeliveredPolicy", [("generation", u32), ("flags", u32), ("seed", u64), ("digest", u64)]
)
ActionChunk = _message(
    "ActionChunk",
    [
        ("episode_id", u64),
        ("step", u32),
        ("schema_version", u32),
        ("flags", u32),
        ("_reserved", u32),
        ("actions", (f32 * ACTION_DIM) * CHUNK_LEN),
        ("delivered", DeliveredPolicy * 2),
        ("mac", u8 * 32),
        ("stamp", Stamp),
    ],
)
EpisodeRequest = _message(
    "EpisodeRequest",
    [
        ("schema_version", u32),
        ("suite", u32),
        ("task", u32),
        ("episode_index", u32),
        ("seed", u64),
        ("episode_id", u64),
        ("max_steps", u32),
        ("chunk_timeout_ms", u32),
        ("flags", u32),
        ("_reserved", u32),
        ("issued_ns", u64),
        ("mac", u8 * 32),
    ],
)
HopDelivery = _message(
    "HopDelivery",
    [
        ("generation", u32),
        ("messages", u32),
        ("corrupted", u32),
        ("policy_failed", u32),
        ("inconsistent", u32),
        ("_reserved", u32),
        ("seed", u64),
        ("digest", u64),
    ],
)
EpisodeResponse = _message(
    "EpisodeResponse",
    [
        ("schema_version", u32),
        ("status", u32),
        ("episode_id", u64),
        ("success", u32),
        ("steps", u32),
        ("chunks", u32),
        ("guarded", u32),
        ("corrupted", u32),
        ("flagged", u32),
        ("flagged_corrupted", u32),
        ("_reserved", u32),
        ("wall_ns", u64),
        ("delivered", HopDelivery * 2),
        ("hop_ns", (u32 * HOP_COUNT) * MAX_CHUNKS),
        ("error", u8 * 128),
    ],
)
ControlRequest = _message(
    "ControlRequest",
    [
        ("schema_version", u32),
        ("op", u32),
        ("hop", u32),
        ("_reserved", u32),
        ("issued_ns", u64),
        ("spec", u8 * CONTROL_TEXT_LEN),
        ("mac", u8 * 32),
    ],
)
ControlResponse = _message(
    "ControlResponse",
    [
        ("schema_version", u32),
        ("status", u32),
        ("generation", u32),
        ("_reserved", u32),
        ("message", u8 * CONTROL_TEXT_LEN),
    ],
)
ControlResponse.text = property(lambda self: _text(self.message))

MESSAGES = {
    cls.type_name(): cls
    for cls in (
        HopTimes,
        Stamp,
        EntityPose,
        Observation,
        TokenHeader,
        ImageHeader,
        DeliveredPolicy,
        ActionChunk,
        EpisodeRequest,
        HopDelivery,
        EpisodeResponse,
        ControlRequest,
        ControlResponse,
    )
}

_SCALARS = {ctypes.c_uint8: "u8", ctypes.c_uint32: "u32", ctypes.c_uint64: "u64", ctypes.c_float: "f32"}


def wire_name(ctype) -> str:
    """A ctypes type in the schema's notation: ``u32``, ``[f32; 3]``, ``cotbus::Stamp``."""
    if isinstance(ctype, type) and issubclass(ctype, _Message):
        return ctype.type_name()
    if isinstance(ctype, type) and issubclass(ctype, ctypes.Array):
        return f"[{wire_name(ctype._type_)}; {ctype._length_}]"
    return _SCALARS.get(ctype, getattr(ctype, "__name__", str(ctype)))


def load_schema() -> dict:
    """The schema this package was built against (``cotbus schema --json``)."""
    return json.loads(resources.files(__package__).joinpath("schema.json").read_text())


def check_layouts(schema: dict) -> None:
    """Raises :class:`SchemaMismatch` unless every message of ``schema`` has a ctypes structure
    here with the same size, alignment and fields (name, offset, size, type) in the same order."""
    problems = []
    for m in schema["messages"]:
        cls = MESSAGES.get(m["type_name"])
        if cls is None:
            problems.append(f"{m['type_name']}: no ctypes structure")
            continue
        got = (ctypes.sizeof(cls), ctypes.alignment(cls))
        if got != (m["size"], m["alignment"]):
            problems.append(f"{m['type_name']}: size, alignment {got}, schema {(m['size'], m['alignment'])}")
        ours = [(name, getattr(cls, name).offset, getattr(cls, name).size, wire_name(t)) for name, t in cls._fields_]
        theirs = [(f["name"], f["offset"], f["size"], f["type"]) for f in m["fields"]]
        for k in range(max(len(ours), len(theirs))):
            a = ours[k] if k < len(ours) else None
            b = theirs[k] if k < len(theirs) else None
            if a != b:
                problems.append(f"{m['type_name']} field {k}: here {a}, schema {b}")
                break
    if problems:
        raise SchemaMismatch("message layouts differ from the schema: " + "; ".join(problems))


SCHEMA = load_schema()
check_layouts(SCHEMA)
SCHEMA_VERSION = SCHEMA["schema_version"]
CONSTANTS = SCHEMA["constants"]
