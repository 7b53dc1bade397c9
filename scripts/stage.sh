# Shared by scripts/train-models.sh and scripts/train-zoo.sh (sourced; they set WORK).
# Resumable: each stage leaves a marker in $WORK and appends its wall time to $WORK/stages.log,
# so a run cut off goes on from the first unfinished stage when started
# again with the same WORK, and the total is the sum of the stages' times. A training stage cut
# off goes on from its last checkpoint (every $CHECKPOINT_EVERY steps, in its --out folder);
# its time is the one its manifest gives, which counts the training before the cut.
stage() {
  local name=$1 manifest=$2
  shift 2
  if [ -e "$WORK/.done-$name" ]; then
    echo "stage $name: done earlier"
    return
  fi
  local t0 took
  t0=$(date +%s)
  "$@"
  took=$(($(date +%s) - t0))
  if [ -n "$manifest" ]; then
    took=$(sed -n 's/.*"wall_s": *\([0-9.]*\).*/\1/p' "$manifest")
  fi
  echo "$name $took" >>"$WORK/stages.log"
  touch "$WORK/.done-$name"
}
