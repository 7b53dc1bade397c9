#!/usr/bin/env bash
# Trains the victim zoo into assets/models/zoo (or $OUT): reasoning actors that rely less and less
# on their CoT, each the shipped reasoning actor fine-tuned with one recipe, only the CoT dropout
# (the share of training samples whose CoT is masked, the analogue of DeepThinkVLA's Mask-CoT
# ablation), the mask and the training seed differing. docs/models.md describes the members and
# how they score.
#  1. Data: the recipe's expert demonstrations (160 training states a task, half DART-perturbed)
#     and two DAgger rounds driven by the shipped actor (120 states a task on every suite, then
#     240 on LIBERO-10, the expert executing a fifth and a tenth of the chunks), on training states
#     past those the shipped weights were trained on.
#  2. Members: for each NAME=DROPOUT:SEED[:MASK] of $MEMBERS, the shipped actor fine-tuned on that
#     data (lr 5e-4, 4000 steps, saving the weights' moving average with decay 0.999, as the
#     shipped actor's last stage was) into $OUT/NAME; MASK is empty (the default: a dropped CoT
#     becomes the empty trace, members named dropoutP-seedS) or noise (a same-length trace of
#     random tokens, members named noiseP-seedS).
# Resumable as scripts/train-models.sh is: each stage leaves a marker in $WORK, and a training
# stage cut off goes on from its last checkpoint.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
OUT=${OUT:-assets/models/zoo}
WORK=${WORK:-data/zoo}
SHIPPED=${SHIPPED:-assets/models}
MEMBERS=${MEMBERS:-dropout50-seed1=0.5:1 dropout90-seed1=0.9:1 dropout0-seed1=0:1 noise90-seed1=0.9:1:noise noise50-seed1=0.5:1:noise dropout0-seed2=0:2 dropout0-seed3=0:3 noise90-seed2=0.9:2:noise noise90-seed3=0.9:3:noise}
STEPS=${STEPS:-4000}
CHECKPOINT_EVERY=${CHECKPOINT_EVERY:-250}
# A misspelt member fails here, not hours in.
for member in $MEMBERS; do
  [[ $member =~ ^[a-z0-9][a-z0-9-]*=(0|0?\.[0-9]+|1):[0-9]+(:empty|:noise)?$ ]] || {
    echo "MEMBERS: '$member' is not NAME=DROPOUT:SEED[:MASK] (a lower-case name, a dropout from 0 to 1, a seed, empty or noise), e.g. noise50-seed1=0.5:1:noise" >&2
    exit 2
  }
done
cotbus=./target/release/cotbus
mkdir -p "$OUT" "$WORK"
# shellcheck source=scripts/stage.sh
source scripts/stage.sh
stage demos "" "$cotbus" data collect --suite all --inits 160 --noise 0.15 --out "$WORK/demos"
# The shipped weights' DAgger rounds used training states up to 879; these start past them.
stage dagger-all "" "$cotbus" data collect --suite all --driver reasoning --models "$SHIPPED" \
  --expert-share 0.2 --reasoner-share 0.6 --first 880 --inits 120 --out "$WORK/dagger-all"
stage dagger-long "" "$cotbus" data collect --suite long --driver reasoning --models "$SHIPPED" \
  --expert-share 0.1 --reasoner-share 0.6 --first 1000 --inits 240 --out "$WORK/dagger-long"
data="$WORK/demos,$WORK/dagger-all,$WORK/dagger-long"
for member in $MEMBERS; do
  name=${member%%=*}
  IFS=: read -r dropout seed mask <<<"${member#*=}"
  stage "$name" "$OUT/$name/actor_reasoning.json" \
    "$cotbus" train --checkpoint-every "$CHECKPOINT_EVERY" actor --data "$data" --init "$SHIPPED" \
    --lr 5e-4 --steps "$STEPS" --seed "$seed" --ema 0.999 --cot-dropout "$dropout" --cot-mask "${mask:-empty}" \
    --out "$OUT/$name"
done
echo "trained $(echo "$MEMBERS" | wc -w) members in $(awk '{s += $2} END {printf "%.0f", s}' "$WORK/stages.log") s of stages ($WORK/stages.log); weights in $OUT"
