#!/usr/bin/env bash
# The habits CI keeps before the tests: formatting, clippy with warnings as errors, and the crate
# graph's rule that only the simulator (and the tools that run the world in process) link MuJoCo.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo fmt --all --check
cargo clippy --release --locked --workspace --all-targets -- -D warnings
for crate in ipc_schema cotbus-libero cotbus-learn cotbus-reasoner cotbus-interceptor cotbus-actor; do
  if cargo tree --locked -p "$crate" -e normal --prefix none | grep -q '^mujoco-rs '; then
    echo "lint: $crate depends on mujoco-rs; only the simulator may link MuJoCo:" >&2
    cargo tree --locked -p "$crate" -e normal -i mujoco-rs >&2
    exit 1
  fi
done
echo "lint: fmt, clippy and the MuJoCo boundary hold"
