#!/usr/bin/env bash
# `miles calibrate` (the disturbance check's labelled checks, docs/results.md) once per feature
# model, each against its own simulator, perception service and daemon, on the same seeds:
#
#   bash scripts/fetch-models.sh --variant 126:8          # derive a smaller model first
#   bash scripts/feature-model-calibrate.sh dino-int8-168 dino-int8-126-b8
#
# SEEDS_PER_TASK (default 2: seeds 20000–20001); BIN=DIR skips the build. Tables land in out/feature-models/MODEL.md.
set -euo pipefail
cd "$(dirname "$0")/.."
[ "$#" -gt 0 ] || { echo "usage: $0 FEATURE_MODEL..." >&2; exit 2; }
if [ -z "${BIN:-}" ]; then   # BIN=DIR: binaries built already (protocol-v2.sh's out/v2/bin)
  cargo build --locked -p miles-robot-sim -p miles-perception -p miles-trainer -p miles-orchestrator \
    --features miles-orchestrator/rerun   # the same build as run.sh and the test command
  BIN="$PWD/target/debug"
fi
bin="$(cd "$BIN" && pwd)"
export BIN="$bin" SEEDS="${SEEDS_PER_TASK:-2}"
for model in "$@"; do
  export DATA="out/feature-models/$model"
  rm -rf "$DATA"; mkdir -p "$DATA"
  echo "== $model ($(git rev-parse --short HEAD), $(date -u +%FT%TZ))"
  bash scripts/with-service.sh MILES_SIM "$bin/miles-sim" -- \
    bash scripts/with-service.sh MILES_PERCEPTION "$bin/miles-perception" --models .cache/models \
      --feature-model "$model" -- \
    bash -c 'exec bash scripts/with-service.sh MILES_ADDR "$BIN/miles-orchestrator" \
      --robot "$MILES_SIM" --perception "$MILES_PERCEPTION" --data "$DATA" --models .cache/models -- \
      bash -c "time \"\$BIN/miles\" calibrate --seeds-per-task \"\$SEEDS\""'
  cp "$DATA/calibration.md" "out/feature-models/$model.md"
done
