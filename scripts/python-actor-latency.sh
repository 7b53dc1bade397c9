#!/usr/bin/env bash
# The hops into and out of the actor with the Python skill actor (python/examples/skill_actor.py,
# in the external slot) beside the Rust skill actor, on the same episodes, one after the other in
# one run: LIBERO-Object, tasks 0-9, EPISODES episodes each (default 5), seed 42, oracle reasoner.
# Prints one JSON line per actor: the cot/delivered hop (interceptor -> actor: the actor's wake-up
# and receive) and the action hop (actor -> simulator), p50 and p99 in microseconds, and the
# episodes' wall time. Needs a python with the cotbus package (PYTHON, default: python3).
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES="${EPISODES:-5}"
PYTHON="${PYTHON:-python3}"
COTBUS="${COTBUS:-target/release/cotbus}"
id="lat-py-$$"
summary() {
  "$PYTHON" -c '
import json, sys
doc = json.load(sys.stdin)
hops = {h["hop"]: h for h in doc["latency"]}
out = {"actor": sys.argv[1], "episodes": len(doc["records"]),
       "successes": sum(e["success"] for e in doc["records"]),
       "wall_s": round(sum(e["wall_s"] for e in doc["records"]), 2)}
for hop in ("cot/delivered", "action"):
    out[hop] = {"samples": hops[hop]["samples"], "p50_us": hops[hop]["p50_us"], "p99_us": hops[hop]["p99_us"]}
print(json.dumps(out))' "$1"
}
"$COTBUS" up --id "$id" --actor external >/dev/null &
up=$!
"$PYTHON" python/examples/skill_actor.py --id "$id" --once 2>/dev/null &
peer=$!
trap 'kill "$up" "$peer" 2>/dev/null || true' EXIT
# `run` attaches only to a constellation that is up: wait until the peer has filled the slot.
for _ in $(seq 600); do "$COTBUS" status --id "$id" >/dev/null 2>&1 && break; sleep 0.2; done
"$COTBUS" run --id "$id" --actor external --tasks 0-9 --episodes "$EPISODES" --json | summary python-skill
kill -INT "$up"
wait "$up" "$peer" || true
"$COTBUS" run --id "lat-rs-$$" --actor skill --tasks 0-9 --episodes "$EPISODES" --json | summary skill
