#!/usr/bin/env bash
# README command 1: set up, then run the main job.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec ./target/release/cotbus demo "$@"
