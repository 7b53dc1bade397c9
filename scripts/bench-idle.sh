#!/usr/bin/env bash
# Benchmark: CPU use of an idle constellation (services wait on iceoryx2 events, no polling).
# Starts `cotbus up`, samples each service's utime+stime from /proc over WINDOW seconds, prints
# the share of one core, and stops the constellation.
set -euo pipefail
cd "$(dirname "$0")/.."
WINDOW=${WINDOW:-10}
id="idle-$$"
./target/release/cotbus up --id "$id" >/dev/null &
up=$!
trap 'kill -TERM $up 2>/dev/null; wait $up 2>/dev/null || true' EXIT
for _ in $(seq 100); do ./target/release/cotbus status --id "$id" >/dev/null 2>&1 && break; sleep 0.1; done
pids=$(./target/release/cotbus status --id "$id" --json | python3 -c 'import json,sys; st=json.load(sys.stdin)["state"]; print(" ".join(["cotbus-up:" + str(st["supervisor_pid"])] + [s["name"] + ":" + str(s["pid"]) for s in st["services"]]))')
ticks() { awk '{print $14 + $15}' "/proc/$1/stat"; }
declare -A before
for np in $pids; do before[$np]=$(ticks "${np#*:}"); done
sleep "$WINDOW"
hz=$(getconf CLK_TCK)
for np in $pids; do
  after=$(ticks "${np#*:}")
  python3 -c "print(f'{\"${np%%:*}\":<20} {100*($after-${before[$np]})/$hz/$WINDOW:6.2f} % of one core over ${WINDOW} s idle')"
done
./target/release/cotbus down --id "$id" >/dev/null
