#!/usr/bin/env bash
# miles-sim, miles-perception and a daemon on DATA, all on loopback; then `miles ARGS…` against
# them, and everything stopped afterwards (the miles-sim twin of scripts/robosuite-daemon.sh).
#
#   bash scripts/sim-daemon.sh out/b5/marker_in_bin -- start evaluate --task marker_in_bin_i4 \
#     --set 'evaluation.methods=["miles-nearest"]' --set 'evaluation.nearest_among=[...]' --watch
#
# BIN (default target/debug) holds the binaries; MODELS (default .cache/models) is the models
# directory of perception and the daemon; PERCEPTION_ARGS are more flags for miles-perception
# (e.g. "--feature-model dino-int8-168").
set -euo pipefail
cd "$(dirname "$0")/.."
[ "$#" -ge 2 ] && [ "$2" = "--" ] || { echo "usage: $0 DATA -- MILES_ARGS..." >&2; exit 2; }
export BIN="${BIN:-$PWD/target/debug}" DATA="$1" MODELS="${MODELS:-.cache/models}"
shift 2
mkdir -p "$DATA"
bash scripts/with-service.sh MILES_ROBOT "$BIN/miles-sim" -- \
  bash scripts/with-service.sh MILES_PERCEPTION "$BIN/miles-perception" --models "$MODELS" ${PERCEPTION_ARGS:-} -- \
  bash -c 'exec bash scripts/with-service.sh MILES_ADDR "$BIN/miles-orchestrator" \
    --robot "$MILES_ROBOT" --perception "$MILES_PERCEPTION" --data "$DATA" \
    --models "$MODELS" --trainer "$BIN/miles-trainer" --no-resume -- "$BIN/miles" "$@"' _ "$@"
