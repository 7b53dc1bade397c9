#!/usr/bin/env bash
# Trains the three shipped models from scratch into assets/models (or $OUT): collects expert
# demonstrations on training initial states (the 50 evaluation states of every task held out),
# then trains the reasoner, the reasoning actor and the control actor, each seeded.
# Steps and data size are the shipped ones; override with the variables below.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
OUT=${OUT:-assets/models}
DATA=${DATA:-data/demos}
INITS=${INITS:-80}
NOISE=${NOISE:-0.15}
REASONER_STEPS=${REASONER_STEPS:-4000}
ACTOR_STEPS=${ACTOR_STEPS:-6000}
CONTROL_STEPS=${CONTROL_STEPS:-3000}
started=$(date +%s)
./target/release/cotbus data collect --suite all --inits "$INITS" --noise "$NOISE" --out "$DATA"
./target/release/cotbus train reasoner --data "$DATA" --steps "$REASONER_STEPS" --seed 0 --out "$OUT"
./target/release/cotbus train actor --data "$DATA" --steps "$ACTOR_STEPS" --seed 0 --out "$OUT"
./target/release/cotbus train control --data "$DATA" --steps "$CONTROL_STEPS" --seed 0 --out "$OUT"
echo "trained all three in $(( $(date +%s) - started )) s; weights in $OUT"
