#!/usr/bin/env bash
# README command 2: set up, then run the whole test suite (release build, built once).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
if cargo nextest --version >/dev/null 2>&1; then
  # One process per test suits iceoryx2; every test uses its own constellation id. The fast
  # library tests first, then the end-to-end ones (.config/nextest.toml).
  cargo nextest run --release --locked --workspace --no-fail-fast --profile unit
  cargo nextest run --release --locked --workspace --no-fail-fast --profile e2e
else
  cargo test --release --locked --workspace --no-fail-fast
fi
