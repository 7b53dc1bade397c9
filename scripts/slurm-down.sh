#!/usr/bin/env bash
# Stops the one-node Slurm cluster scripts/slurm-up.sh started: cancels every job, then stops
# slurmd, slurmctld and munged, and waits until they are gone.
set -uo pipefail
if command -v scancel >/dev/null && pgrep -x slurmctld >/dev/null; then
  scancel --full --user="$(id -un)" 2>/dev/null || true
fi
for daemon in slurmd slurmctld munged; do
  pkill -TERM -x "$daemon" 2>/dev/null || true
done
for _ in $(seq 1 40); do
  if ! pgrep -x slurmd >/dev/null && ! pgrep -x slurmctld >/dev/null && ! pgrep -x munged >/dev/null; then
    echo "slurm-down: stopped"
    exit 0
  fi
  sleep 0.25
done
for daemon in slurmd slurmctld munged; do pkill -KILL -x "$daemon" 2>/dev/null || true; done
echo "slurm-down: killed what did not stop in 10 s"
