#!/usr/bin/env bash
# The project's main command (README): builds the services, fetches the ONNX Runtime library and
# the DINO model, and runs `miles run`: the simulator, the perception service and the
# orchestrator daemon on loopback, and the whole MILES pipeline on the default task
# (usb_insertion) — demonstration, self-supervised collection, training of the MILES policy and
# the demo-only baseline, evaluation on held-out seeds against open-loop replay. Prints the
# result table; everything (runs, job logs, service logs, evaluation.png) lands in out/miles-run.
# Arguments go to `miles run`, e.g. `bash scripts/run.sh --task open_lid --episodes 20`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/fetch-models.sh
# The dev profile optimises every dependency (Cargo.toml), so one build serves run and test;
# the orchestrator with its Rerun recorder (`--rerun DIR`), as the test command builds it.
cargo build --locked -p miles-robot-sim -p miles-perception -p miles-trainer -p miles-orchestrator \
  --features miles-orchestrator/rerun
exec target/debug/miles run --models .cache/models "$@"
