#!/usr/bin/env bash
# The project's main command (README): build the services, start the simulator on loopback and
# drive it end to end from a gRPC client in another language: read state, capture the wrist
# camera, reset the default task, run its demonstrator and report the ground-truth outcome.
# Images land in out/.
set -euo pipefail
cd "$(dirname "$0")/.."
task="${1:-usb_insertion}"
seed="${2:-0}"
cargo build --release --locked -p miles-robot-sim
py="$(bash scripts/python-env.sh)"
bash scripts/with-service.sh MILES_SIM_ADDR target/release/miles-sim -- \
  bash -c '"$0" examples/python/client.py --addr "$MILES_SIM_ADDR" --out out --demo --task "$1" --seed "$2"' "$py" "$task" "$seed"
