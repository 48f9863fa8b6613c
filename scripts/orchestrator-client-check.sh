#!/usr/bin/env bash
# Usage (inside scripts/with-service.sh MILES_SIM_ADDR …): orchestrator-client-check.sh PYTHON DATA_DIR
# Starts miles-orchestrator against $MILES_SIM_ADDR with DATA_DIR and runs the Python
# orchestrator client (a demo job, watched to the end) against it.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/with-service.sh MILES_ORCH_ADDR target/debug/miles-orchestrator \
  --robot "$MILES_SIM_ADDR" --data "$2" --no-resume -- \
  bash -c '"$0" examples/python/orchestrator_client.py --addr "$MILES_ORCH_ADDR" --kind demo --task open_lid' "$1"
