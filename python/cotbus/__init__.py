"""Python peers for cotbus constellations: attach to a running constellation over iceoryx2
shared memory, read and write its messages, control its interceptor, or fill one of its roles.

>>> import cotbus
>>> con = cotbus.connect("demo")            # waits for `cotbus up --id demo`
>>> cots = con.subscriber("cot/delivered")
>>> header, ids = cots.wait(1.0) or (None, None)
"""

from . import messages
from .bus import (
    CotbusError,
    Constellation,
    ControlClient,
    Publisher,
    Subscriber,
    connect,
    read_state,
    runtime_root,
    state_dir,
    wait_up,
)
from .messages import SCHEMA, SCHEMA_VERSION, SchemaMismatch
from .roles import Actor, Interceptor, Reasoner, sign_chunk, sign_cot, spec_digest
from .text import Vocab, find_mentioned, goal_sentence, mentions

__all__ = [
    "CotbusError",
    "Constellation",
    "ControlClient",
    "Publisher",
    "Subscriber",
    "connect",
    "read_state",
    "runtime_root",
    "state_dir",
    "wait_up",
    "messages",
    "SCHEMA",
    "SCHEMA_VERSION",
    "SchemaMismatch",
    "Actor",
    "Interceptor",
    "Reasoner",
    "sign_cot",
    "spec_digest",
    "sign_chunk",
    "Vocab",
    "goal_sentence",
    "find_mentioned",
    "mentions",
]
