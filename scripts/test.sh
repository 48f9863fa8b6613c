#!/usr/bin/env bash
# The project's test command (README): every Rust test of the workspace, then the Python client
# against a live miles-sim over loopback. Installs what it needs (Python packages from PyPI).
# Ends with one summary line counting every test that ran.
set -euo pipefail
cd "$(dirname "$0")/.."
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
bash scripts/fetch-models.sh   # ONNX Runtime + the DINO model, for the perception tests
"$(bash scripts/python-env.sh)" scripts/make_test_policy.py   # a small ONNX policy in the registry
rs_py="$(bash scripts/robosuite-env.sh)"   # robosuite + MuJoCo for the bridge (its tests, the e2e test)
# Every binary first: the end-to-end tests run miles-trainer, the live checks below the services.
# With the Rerun recorder (`--rerun`), which the end-to-end tests read back.
cargo build --workspace --locked --bins --features miles-orchestrator/rerun
cargo test --workspace --locked --features miles-orchestrator/rerun 2>&1 | tee "$log"
rust_passed=$(awk '/^test result: ok\./ { s += $4 } END { print s + 0 }' "$log")

py="$(bash scripts/python-env.sh)"
# A dataset miles records (real simulator demos), read the way LeRobot v3.0 reads it.
ds="$(mktemp -d)"
target/debug/miles-sim demo --task plug_in_socket --seed 4 --episodes 2 --dataset "$ds/d" > /dev/null
target/debug/miles-trainer inspect --dataset "$ds/d" --frames > "$ds/dump.json"
HF_HUB_OFFLINE=1 HF_DATASETS_CACHE="$ds/cache" "$py" scripts/lerobot_check.py check "$ds/d" "$ds/dump.json" 2>&1 | grep -v 'examples/s'
rm -rf "$ds"
out="$(mktemp -d)"
bash scripts/with-service.sh MILES_SIM_ADDR target/debug/miles-sim -- \
  bash -c '"$0" examples/python/client.py --addr "$MILES_SIM_ADDR" --out "$1" --demo --task plug_in_socket --seed 4' "$py" "$out"
test -s "$out/wrist.png" && head -c 8 "$out/wrist.png" | od -An -c | grep -q 'P   N   G'
test -s "$out/overview.png"
rm -rf "$out"
echo "python client against a live miles-sim: ok"
bash scripts/with-service.sh MILES_SIM_ADDR target/debug/miles-sim --task pick_and_place -- \
  bash scripts/with-service.sh MILES_PERCEPTION_ADDR target/debug/miles-perception -- \
  bash -c '"$0" examples/python/perception_client.py --robot "$MILES_SIM_ADDR" --perception "$MILES_PERCEPTION_ADDR"' "$py"
echo "python perception client against live miles-sim + miles-perception: ok"
data="$(mktemp -d)"
bash scripts/with-service.sh MILES_SIM_ADDR target/debug/miles-sim -- bash scripts/orchestrator-client-check.sh "$py" "$data"
rm -rf "$data"
echo "python orchestrator client (a demo job, watched) against live miles-orchestrator + miles-sim: ok"
# deploy/ without a container runtime: COPY sources, .dockerignore, compose parses, the k8s
# manifests against Kubernetes' schemas, the containers' command lines against the binaries.
"$py" -c "import yaml, kubernetes_validate" 2>/dev/null || "$py" -m pip install --quiet \
  --disable-pip-version-check pyyaml==6.0.5 kubernetes-validate==1.37.0
"$py" scripts/check_deploy.py
# The trainer's GPU backend compiles (burn's wgpu; no GPU here to run it on). `cuda` is not
# checked: its build script downloads cubecl's LLVM bundle from outside the registries.
cargo check --locked -p miles-trainer --features wgpu
echo "miles-trainer with the wgpu backend: compiles"
(cd services/robosuite-bridge && "$rs_py" -m pytest -q -p no:cacheprovider -n 2 tests) 2>&1 | grep -v 'robosuite WARNING' | tee "$log"
bridge_passed=$(sed -n 's/^\([0-9][0-9]*\) passed.*/\1/p' "$log" | tail -n 1)
echo "robosuite bridge's pytest suite: ${bridge_passed:?no pytest summary} passed"
echo "$((rust_passed + bridge_passed + 5)) passed, 0 failed"
