#!/usr/bin/env bash
# Everything a fresh machine needs, from the project's own pinned files: the MuJoCo library
# (hash-pinned wheel) and a release build of every binary.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup-mujoco.sh
cargo build --release --locked --workspace --bins
