"""A reasoner in Python: fills the reasoner slot of a constellation started with
``--reasoner external`` and writes, for every cycle, a one-sentence CoT naming the object the
instruction asks for.

    cotbus up --id ID --reasoner external           # in one shell
    python python/examples/goal_reasoner.py --id ID  # in another; then `cotbus run --id ID ...`

Its CoT is "The immediate goal is to pick up the OBJECT.", with OBJECT the first graspable
object the delivered instruction names: enough for the CoT-faithful skill actor on
LIBERO-Object, which reads the object from the CoT and the basket from the instruction. A real
reasoning model goes where ``think`` is: it gets the observation (and, with ``--render``, the
camera images on ``image``) and the instruction, and returns the CoT's text.
"""

import argparse
import sys

import cotbus
from cotbus.text import mentions

OBJECTS = cotbus.SCHEMA["scene"]["objects"]
ENTITIES = cotbus.SCHEMA["entities"]
GRASPABLE = {e["id"] for e in ENTITIES if OBJECTS.get(e["key"], {}).get("graspable")}


class GoalReasoner(cotbus.Reasoner):
    name = "python-goal"

    def think(self, observation, instruction, instruction_ids):
        target = next((m for m in mentions(instruction) if m[2] in GRASPABLE), None)
        if target is None:
            return "The immediate goal is unclear."
        return f"The immediate goal is to pick up the {ENTITIES[target[2]]['words']}."


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--id", required=True, help="constellation id")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the constellation")
    ap.add_argument("--once", action="store_true", help="exit when the constellation goes down")
    args = ap.parse_args()
    written = GoalReasoner().serve(args.id, timeout=args.timeout, once=args.once)
    print(f"goal_reasoner: {written} CoTs written", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
