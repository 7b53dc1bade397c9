#!/usr/bin/env bash
# Where should a sleeping relay run? The event-mode bench (passthrough, 16/256/4096 tokens) under
# three placements, alternated for ROUNDS rounds (default 2), on an otherwise idle machine:
#   sched      the scheduler's own placement (what `cotbus bench` and the constellation do);
#   onecpu     every endpoint on CPU 0 (`taskset -c 0`), so each wake-up is a same-CPU one;
#   relaysink  the source on CPU 0, the relay and the sink on CPU 1 (their threads repinned with
#              `taskset -a -p` within about 5 ms of each bench-node's start; a run in which a
#              role was never pinned is refused), so the relay's wake-up of the sink is a
#              same-CPU one.
# Prints, per placement and payload, the direct path's p50 and what the iceoryx2 relay and the
# Unix-socket relay add (p50, p99), with each relay's CPU per message. Needs two CPUs and a
# release build (cargo build --release -p cotbus). Results under OUT (default /tmp/bench-placement).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/cotbus}
OUT=${OUT:-/tmp/bench-placement}
ARGS=(bench --payload-tokens 16,256,4096 --wait event --policy passthrough --samples 2000 --period-us 500)
mkdir -p "$OUT"

# Pins every bench-node of ROLE (and all its threads) to CPU while the bench runs, and lists
# the pids it pinned in OUT/pinned-ROLE, so a run whose nodes were not pinned is refused.
repin() {
  local role=$1 cpu=$2 seen=" "
  : >"$OUT/pinned-$role"
  while [ -e "$OUT/.running" ]; do
    for pid in $(pgrep -f "bench-node --role $role" || true); do
      case "$seen" in
        *" $pid "*) ;;
        *) taskset -a -p -c "$cpu" "$pid" >/dev/null 2>&1 && seen="$seen$pid " && echo "$pid" >>"$OUT/pinned-$role" ;;
      esac
    done
    sleep 0.005
  done
}

one() {
  local mode=$1 out="$OUT/$1-$2"
  rm -rf "$out"
  case $mode in
    sched) "$BIN" "${ARGS[@]}" --out "$out" >"$out.log" 2>&1 ;;
    onecpu) taskset -c 0 "$BIN" "${ARGS[@]}" --out "$out" >"$out.log" 2>&1 ;;
    relaysink)
      touch "$OUT/.running"
      repin source 0 & repin relay 1 & repin sink 1 &
      "$BIN" "${ARGS[@]}" --out "$out" >"$out.log" 2>&1 || { rm -f "$OUT/.running"; wait; return 1; }
      rm -f "$OUT/.running"
      wait
      for role in source relay sink; do
        [ -s "$OUT/pinned-$role" ] || { echo "bench-placement: no $role node was pinned; not counting $out" >&2; return 1; }
      done ;;
  esac
  python3 - "$out" "$mode" <<'PY'
import json, sys
d = json.load(open(sys.argv[1] + "/summary.json"))
direct = {r["payload_tokens"]: r["p50_ns"] for r in d["rows"] if r["path"] == "direct" and r["wait"] == "event"}
us = lambda ns: ns / 1e3
for a in d["added"]:
    n = a["payload_tokens"]
    print(f"{sys.argv[2]:9s} {n:5d} tokens: direct {us(direct[n]):5.1f} us; relay adds {us(a['added_p50_ns']):5.1f} "
          f"(p99 {us(a['added_p99_ns']):6.1f}); uds-relay adds {us(a['uds_relay_added_p50_ns']):5.1f} "
          f"(p99 {us(a['uds_relay_added_p99_ns']):6.1f}); CPU/msg {us(a['relay_cpu_ns_per_message']):4.1f} "
          f"vs {us(a['uds_relay_cpu_ns_per_message']):4.1f} us")
PY
}

for round in $(seq 1 "${ROUNDS:-2}"); do
  for mode in sched onecpu relaysink; do one "$mode" "$round"; done
done
