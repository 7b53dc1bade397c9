#!/usr/bin/env bash
# Trains the three shipped models from scratch into assets/models (or $OUT). Every step is seeded.
#  1. Expert demonstrations on training initial states (the 50 evaluation states of every task
#     held out), half of them DART-perturbed.
#  2. The reasoner, on the demonstrations.
#  3. A first reasoning actor, on the demonstrations alone.
#  4. DAgger rounds: the latest actor drives rollouts from fresh training states (it executes four
#     chunks in five, the expert the fifth, the expert labels every chunk; the learned reasoner
#     writes the CoT of 60 % of the chunks, the oracle the rest, since at test time the actor
#     reads the reasoner's CoT and must act right where it differs); the next actor is the
#     previous one fine-tuned on the demonstrations and every DAgger round so far. (A first
#     round's actor trained from scratch instead, for 8000 steps, on 60 states a task, took
#     5.7 h in all and scored 72.5 % on the check; docs/dev/log.md.)
#  5. Polish: the last round's actor fine-tuned once more on the same data; the last actor ships.
#     SCHEDULE orders steps 4 and 5, a word a stage, each fine-tuning the latest actor:
#     "dagger" on a new round it drives, "polish" on the data so far; "dagger:SUITE" or
#     "dagger:SUITE:TASKS", e.g. dagger:long or dagger:goal:3,5, on a round aimed at the tasks an
#     actor fails, FOCUS_INITS states a task, the expert executing FOCUS_EXPERT_SHARE of the
#     chunks (DAgger's mixing share decays, so the actor meets the states its own errors lead
#     to); a word ending in "+ema", e.g. polish+ema, saves the moving average of its fine-tune's
#     weights (decay EMA) instead of the last step's. The default schedule is the one the
#     shipped weights came from (90.3 % under the paper's protocol; the plain "dagger dagger
#     polish" plateaus at 82 % on the check, an EMA polish took that to 85.8 % and the EMA
#     fine-tune on a second LIBERO-10 round to 90.0 %; docs/models.md).
#  6. The control actor (no CoT), from scratch on the shipped reasoning actor's data, saving the
#     moving average of its weights (3000 steps left it at 1.5 % clean, 9000 at 62.2 %).
# Steps and data sizes are the defaults below; override them with the variables. The actors read
# the part slots (drawer handles) from their first step. The weights shipped before 2026-12-18
# came another way (a lineage whose expert changed under it; docs/dev/log.md).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
OUT=${OUT:-assets/models}
WORK=${WORK:-data/train}
INITS=${INITS:-160}
DAGGER_INITS=${DAGGER_INITS:-120}
FOCUS_INITS=${FOCUS_INITS:-240}
FOCUS_EXPERT_SHARE=${FOCUS_EXPERT_SHARE:-0.1}
SCHEDULE=${SCHEDULE:-dagger dagger dagger:long polish polish+ema dagger:long+ema}
NOISE=${NOISE:-0.15}
REASONER_STEPS=${REASONER_STEPS:-4000}
FIRST_STEPS=${FIRST_STEPS:-5000}
FINETUNE_STEPS=${FINETUNE_STEPS:-4000}
CONTROL_STEPS=${CONTROL_STEPS:-9000}
CHECKPOINT_EVERY=${CHECKPOINT_EVERY:-250}
EMA=${EMA:-0.999}
# A misspelt step fails here, not hours in.
[[ $EMA =~ ^0?\.[0-9]+$ ]] || {
  echo "EMA: '$EMA' is not a decay at least 0 and below 1, e.g. 0.999" >&2
  exit 2
}
for word in $SCHEDULE; do
  step=${word%+ema}
  case $step in
    dagger | polish | dagger:spatial | dagger:object | dagger:goal | dagger:long | dagger:all) ;;
    dagger:spatial:* | dagger:object:* | dagger:goal:* | dagger:long:* | dagger:all:*)
      [[ ${step#dagger:*:} =~ ^[0-9]+(-[0-9]+)?(,[0-9]+(-[0-9]+)?)*$ ]] || {
        echo "SCHEDULE: step '$word': the tasks after the suite are ids and ranges, e.g. 3,5 or 0-9" >&2
        exit 2
      }
      ;;
    *)
      echo "SCHEDULE: unknown step '$word' in '$SCHEDULE' (the steps are dagger, dagger:SUITE[:TASKS] and polish, each optionally ending in +ema)" >&2
      exit 2
      ;;
  esac
done
cotbus=./target/release/cotbus
train=("$cotbus" train --checkpoint-every "$CHECKPOINT_EVERY")
mkdir -p "$OUT" "$WORK"
# shellcheck source=scripts/stage.sh
source scripts/stage.sh
stage demos "" "$cotbus" data collect --suite all --inits "$INITS" --noise "$NOISE" --out "$WORK/demos"
stage reasoner "$OUT/reasoner.json" \
  "${train[@]}" reasoner --data "$WORK/demos" --steps "$REASONER_STEPS" --seed 0 --out "$OUT"
stage actor0 "$WORK/actor0/actor_reasoning.json" \
  "${train[@]}" actor --data "$WORK/demos" --steps "$FIRST_STEPS" --seed 0 --out "$WORK/actor0"
data="$WORK/demos"
# Stage actorN: the actor PREV fine-tuned on all the data so far ($data), seed N; with a third
# argument, saving the moving average of its weights with that decay.
finetune() {
  local n=$1 prev=$2 ema=(${3:+--ema "$3"})
  stage "actor$n" "$WORK/actor$n/actor_reasoning.json" \
    "${train[@]}" actor --data "$data" --init "$prev" --lr 5e-4 --steps "$FINETUNE_STEPS" \
    --seed "$n" "${ema[@]}" --out "$WORK/actor$n"
}
# The actor was undertrained after two rounds, not short of data: a polish (4000 more steps on
# the same data) took the check from 69.6 to 79.2 %, a second one did not move it; one saving the
# weights' moving average (polish+ema) took an 82.1 % actor to 85.8 %.
last=0 round=0 first=$INITS
for word in $SCHEDULE; do
  step=${word%+ema} decay=
  [ "$step" = "$word" ] || decay=$EMA
  prev="$WORK/actor$last"
  case $step in
    dagger*)
      round=$((round + 1))
      suite=all tasks=0-9 inits=$DAGGER_INITS share=0.2
      if [ "$step" != dagger ]; then
        IFS=: read -r _ suite tasks <<<"$step"
        tasks=${tasks:-0-9} inits=$FOCUS_INITS share=$FOCUS_EXPERT_SHARE
      fi
      # Each round's states follow the last one's (--first), so no training state is used
      # twice. The rollouts read the driver and the reasoner from one models folder.
      cp "$OUT"/reasoner.{json,safetensors} "$prev/"
      stage "dagger$round" "" "$cotbus" data collect --suite "$suite" --tasks "$tasks" --driver reasoning \
        --models "$prev" --expert-share "$share" --reasoner-share 0.6 --first "$first" --inits "$inits" \
        --out "$WORK/dagger$round"
      first=$((first + inits))
      data="$data,$WORK/dagger$round"
      ;;
    polish) ;;
  esac
  last=$((last + 1))
  finetune "$last" "$prev" "$decay"
done
stage control "$OUT/actor_control.json" \
  "${train[@]}" control --data "$data" --steps "$CONTROL_STEPS" --seed 0 --ema "$EMA" --out "$OUT"
cp "$WORK/actor$last"/actor_reasoning{.json,.safetensors,_loss.csv} "$OUT/"
echo "trained all three in $(awk '{s += $2} END {printf "%.0f", s}' "$WORK/stages.log") s of stages ($WORK/stages.log); weights in $OUT"
