"""CoT text: the project's tokenizer (a byte-level BPE with DeepThinkVLA's special tokens) and
the goal sentence a CoT-faithful actor reads."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

THINK, THINK_END, ACTION = "<think>", "</think>", "<action>"


def default_tokenizer_path() -> Path:
    """``$COTBUS_ASSETS/tokenizer.json``, else ``assets/tokenizer.json`` in the current folder or
    the nearest parent that has one (a cotbus checkout), as the Rust services find it."""
    assets = os.environ.get("COTBUS_ASSETS")
    if assets:
        return Path(assets) / "tokenizer.json"
    here = Path.cwd().resolve()
    for folder in (here, *here.parents):
        candidate = folder / "assets" / "tokenizer.json"
        if candidate.exists():
            return candidate
    return here / "assets" / "tokenizer.json"


class Vocab:
    """The shipped tokenizer (``tokenizers``, the library the Rust side uses)."""

    def __init__(self, path: Optional[Path] = None):
        from tokenizers import Tokenizer

        self.path = Path(path) if path else default_tokenizer_path()
        if not self.path.exists():
            raise FileNotFoundError(f"no tokenizer at {self.path}: set COTBUS_ASSETS to cotbus's assets folder")
        self._tok = Tokenizer.from_file(str(self.path))
        self.think = self._tok.token_to_id(THINK)
        self.think_end = self._tok.token_to_id(THINK_END)
        if self.think is None or self.think_end is None:
            raise ValueError(f"{self.path} lacks the special tokens {THINK} and {THINK_END}")

    def decode(self, ids: Sequence[int]) -> str:
        """Text of ``ids``, special tokens written out."""
        return self._tok.decode(list(ids), skip_special_tokens=False)

    def encode(self, text: str) -> list:
        return self._tok.encode(text, add_special_tokens=False).ids

    def decode_cot(self, ids: Sequence[int]) -> str:
        """The text between ``<think>`` and ``</think>`` (a missing tag tolerated)."""
        ids = list(ids)
        start = ids.index(self.think) + 1 if self.think in ids else 0
        rest = ids[start:]
        end = start + rest.index(self.think_end) if self.think_end in rest else len(ids)
        return self.decode(ids[start:end])

    def encode_cot(self, text: str) -> list:
        """``<think>`` + the tokens of ``text`` + ``</think>``: a CoT as it travels."""
        return [self.think, *self.encode(text), self.think_end]


def goal_sentence(cot: str) -> Optional[str]:
    """The CoT's "The immediate goal is ..." sentence (to its first full stop), if it has one."""
    at = cot.lower().find("the immediate goal is")
    if at < 0:
        return None
    return cot[at:].split(".", 1)[0]


# --- which entity a text names -----------------------------------------------------------------
# The same rules as the Rust side's `ipc_schema::entity::mentions`: whole words, the longest
# phrase first where phrases overlap ("black bowl" over "bowl"), in the order they appear.


def _is_word(c: str) -> bool:
    return c.isalnum() or c == "_"


def find_words(haystack: str, phrase: str) -> Optional[int]:
    """Offset of the first whole-word occurrence of ``phrase`` in ``haystack``."""
    start = 0
    while (at := haystack.find(phrase, start)) >= 0:
        end = at + len(phrase)
        if (at == 0 or not _is_word(haystack[at - 1])) and (end == len(haystack) or not _is_word(haystack[end])):
            return at
        start = at + 1
    return None


def mentions(text: str) -> list:
    """``(start, end, entity_id)`` of every entity ``text`` names, in text order."""
    from .messages import SCHEMA

    lower = text.lower()
    if len(lower.encode()) != len(text.encode()):
        return []
    phrases = [(i, w) for i, e in enumerate(SCHEMA["entities"]) for w in [e["words"], *e["aliases"]]]
    phrases.sort(key=lambda p: -len(p[1]))
    taken = [False] * len(text)
    found = []
    for entity, words in phrases:
        frm = 0
        while (rel := find_words(lower[frm:], words)) is not None:
            start = frm + rel
            end = start + len(words)
            if not any(taken[start:end]):
                taken[start:end] = [True] * (end - start)
                found.append((start, end, entity))
            frm = end
    found.sort(key=lambda m: m[0])
    return found


def find_mentioned(text: str, candidates) -> Optional[int]:
    """The first entity ``text`` names that is among ``candidates`` (wire ids)."""
    return next((entity for _, _, entity in mentions(text) if entity in candidates), None)
