#!/usr/bin/env bash
# The MILES pipeline on loopback: builds the services (dev profile, dependencies optimised),
# starts miles-sim and miles-perception, and runs `miles-orchestrator pipeline` on TASK:
# demonstration → collection → fusion → training → evaluation against replay and demo-only BC.
# Extra arguments go to the orchestrator (e.g. --trajectories 10 --episodes 20).
set -euo pipefail
cd "$(dirname "$0")/.."
task="${1:-usb_insertion}"
shift || true
bash scripts/fetch-models.sh
cargo build --locked -p miles-robot-sim -p miles-perception -p miles-trainer -p miles-orchestrator
out="out/pipeline-$task"
mkdir -p "$out"
bash scripts/with-service.sh MILES_SIM_ADDR target/debug/miles-sim -- \
  bash scripts/with-service.sh MILES_PERCEPTION_ADDR target/debug/miles-perception -- \
  bash -c 'target/debug/miles-orchestrator pipeline --robot "$MILES_SIM_ADDR" --perception "$MILES_PERCEPTION_ADDR" \
    --task "$0" --data-dir "$1" --trainer target/debug/miles-trainer --json "$1/report.json" "${@:2}"' \
  "$task" "$out" "$@"
