#!/usr/bin/env bash
# The MILES pipeline on TASK with `miles run` (see scripts/run.sh), keeping each task's data
# apart: out/pipeline-TASK. Extra arguments go to `miles run` (e.g. --trajectories 10
# --episodes 50 --epochs 30).
set -euo pipefail
cd "$(dirname "$0")/.."
task="${1:-usb_insertion}"
shift || true
bash scripts/fetch-models.sh
cargo build --locked -p miles-robot-sim -p miles-perception -p miles-trainer -p miles-orchestrator \
  --features miles-orchestrator/rerun   # the same build as run.sh and the test command
exec target/debug/miles run --models .cache/models --task "$task" --data "out/pipeline-$task" "$@"
