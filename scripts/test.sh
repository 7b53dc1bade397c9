#!/usr/bin/env bash
# README command 2: set up, then run the whole test suite (release build, built once).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# The real LIBERO reference (venv, hash-pinned) and the tasks the parity test replays; a machine
# that exported more keeps them.
COTBUS_LIBERO_TASKS=${COTBUS_LIBERO_TASKS:-all:0} scripts/setup-libero.sh
# The constellations the end-to-end tests start write their logs to a scratch folder, so the
# runtime directory is left as it was found.
logs="$(mktemp -d)"
trap 'rm -rf "$logs"' EXIT
# The Slurm campaign tests run on a one-node cluster of this machine (root installs and starts
# it); one this script started is stopped at the end.
slurm_was_up=$(pgrep -x slurmctld >/dev/null && echo yes || echo no)
scripts/slurm-up.sh
trap 'rm -rf "$logs"; [ "$slurm_was_up" = yes ] || scripts/slurm-down.sh >/dev/null' EXIT
if cargo nextest --version >/dev/null 2>&1; then
  # One process per test suits iceoryx2; every test uses its own constellation id. The fast
  # library tests first, then the end-to-end ones (.config/nextest.toml).
  cargo nextest run --release --locked --workspace --no-fail-fast --profile unit
  COTBUS_LOG_DIR="$logs" cargo nextest run --release --locked --workspace --no-fail-fast --profile e2e
else
  COTBUS_LOG_DIR="$logs" cargo test --release --locked --workspace --no-fail-fast
fi
