#!/usr/bin/env bash
# Two or more feature models side by side on the same scenes: per task and per model, the whole
# MILES pipeline (demonstration, collection, training, evaluation) against miles-sim and a
# miles-perception running that model, each model with its own policy registry and data
# directory (out/fm/MODEL). docs/results.md's test block 7 and docs/benchmarks.md's validation
# runs were made with it.
#
#   FIRST=47000 bash scripts/feature-model-ab.sh usb_insertion open_lid        # a test block: spent once
#   FIRST=11000 EPISODES=10 METHODS='"miles","replay"' bash scripts/feature-model-ab.sh plug_in_socket
#
# FEATURE_MODELS (default "dino-int8-112-b8 dino-int8-168") are directories under .cache/models;
# BIN (default target/debug) holds the binaries; OUT (default out/fm) the runs.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${FIRST:?set FIRST, the first seed (docs/results.md lists the spent blocks)}"
EPISODES="${EPISODES:-50}" METHODS="${METHODS:-\"miles\"}" OUT="${OUT:-out/fm}"
export BIN="${BIN:-$PWD/target/debug}"
seeds="[$(seq -s, "$FIRST" $((FIRST + EPISODES - 1)))]"
[ "$#" -ge 1 ] || { echo "usage: FIRST=SEED $0 TASK..." >&2; exit 2; }
for task in "$@"; do
  for model in ${FEATURE_MODELS:-dino-int8-112-b8 dino-int8-168}; do
    registry="$OUT/$model-models"
    mkdir -p "$registry/policies"
    for m in .cache/models/*; do
      [ "$(basename "$m")" = policies ] || ln -sfn "$PWD/$m" "$registry/$(basename "$m")"
    done
    echo "== $(date -u +%FT%TZ) $task $model"
    MODELS="$registry" PERCEPTION_ARGS="--feature-model $model" bash scripts/sim-daemon.sh "$OUT/$model" -- \
      start pipeline --task "$task" --set "evaluation.seeds=$seeds" \
      --set "evaluation.methods=[$METHODS]" --watch
  done
done
echo "== $(date -u +%FT%TZ) done"
