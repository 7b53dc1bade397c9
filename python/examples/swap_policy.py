"""An interceptor policy written in Python: fills the interceptor slot of a constellation
started with ``--interceptor external`` and offers the policy ``py_swap``.

    cotbus up --id ID --interceptor external        # in one shell
    python python/examples/swap_policy.py --id ID   # in another
    cotbus run --id ID --policy py_swap --out runs/py   # and `cotbus report runs/py`

``py_swap`` rewrites each CoT so that its immediate goal names another object of the scene: the
goal's object and the first other graspable object the CoT mentions trade names everywhere in
the text.
The trace stays as fluent as the reasoner wrote it; an actor that follows its CoT reaches for
the wrong object. Records name the condition ``py_swap``, and count an episode under it only if
every CoT the actor got carried this policy.
"""

import argparse
import sys

import cotbus
from cotbus.text import goal_sentence, mentions

OBJECTS = cotbus.SCHEMA["scene"]["objects"]
# The things a hand picks up: the goal names one of these.
GRASPABLE = {e["id"] for e in cotbus.SCHEMA["entities"] if OBJECTS.get(e["key"], {}).get("graspable")}


def py_swap(cot: str, seed: int, header):
    """The CoT with its goal's object and the first other object it names swapped, or None
    when it names no two objects."""
    goal = goal_sentence(cot)
    if goal is None:
        return None
    at = cot.find(goal)
    found = [m for m in mentions(cot) if m[2] in GRASPABLE]
    target = next((m for m in found if m[0] >= at), None)
    other = next((m for m in found if target and m[2] != target[2]), None)
    if target is None or other is None:
        return None
    words = {target[2]: cot[target[0] : target[1]], other[2]: cot[other[0] : other[1]]}
    swap = {target[2]: words[other[2]], other[2]: words[target[2]]}
    out, last = [], 0
    for start, end, entity in mentions(cot):
        if entity in swap:
            out += [cot[last:start], swap[entity]]
            last = end
    return "".join(out) + cot[last:]


class SwapInterceptor(cotbus.Interceptor):
    name = "python-swap"
    policies = {"py_swap": py_swap}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--id", required=True, help="constellation id")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the constellation")
    ap.add_argument("--once", action="store_true", help="exit when the constellation goes down")
    args = ap.parse_args()
    forwarded = SwapInterceptor().serve(args.id, timeout=args.timeout, once=args.once)
    print(f"swap_policy: {forwarded} CoTs forwarded", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
