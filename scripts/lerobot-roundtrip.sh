#!/usr/bin/env bash
# The LeRobot round trip with the `lerobot` package itself (too heavy for the test command, which
# runs the torch-free `lerobot_check.py check`): LeRobotDataset loads a dataset miles recorded
# from real simulator demos (every frame, action, state, wrench, task and episode boundary equal
# to miles' own reading); LeRobot's `aggregate_datasets` merges two miles datasets into one that
# both read equal; LeRobot's writer records a dataset that miles reads back equal and that
# `miles-trainer train` trains a policy on. Needs the workspace's binaries built.
#
# lerobot 0.4.4 is the newest release for Python 3.11 (0.5+ need 3.12); it is installed without
# its dependency pins into the PyTorch peer's venv (scripts/torch-env.sh: torch 2.15, above
# lerobot's `torch<2.11` pin; torchvision 0.29.2, the newest on PyPI), with the packages its
# dataset code imports.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
py="$(bash scripts/torch-env.sh)"
if ! "$py" -c "import lerobot.datasets.lerobot_dataset" 2>/dev/null; then
  "$py" -m pip install --quiet --disable-pip-version-check --no-deps lerobot==0.4.4 torchvision==0.29.2
  "$py" -m pip install --quiet --disable-pip-version-check "datasets>=4,<5" \
    "huggingface-hub[hf-transfer]>=0.34.2,<0.36" pandas pyarrow pillow "packaging>=24.2,<26" \
    "av>=15,<16" jsonlines draccus==0.10.0 einops deepdiff termcolor "accelerate>=1.10,<2"
fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
export HF_HUB_OFFLINE=1 HF_DATASETS_CACHE="$work/cache" HF_LEROBOT_HOME="$work/home"
quiet() { grep -v 'examples/s\|^Map\|torchcodec\|Copy data\|Creating parquet\|Validate all\|^$' || true; }

# miles → LeRobot
target/debug/miles-sim demo --task plug_in_socket --seed 4 --episodes 3 --dataset "$work/miles" > /dev/null
target/debug/miles-trainer inspect --dataset "$work/miles" --frames > "$work/miles.json"
"$py" scripts/lerobot_check.py lerobot "$work/miles" "$work/miles.json" 2>&1 | quiet

# LeRobot's aggregation of two miles datasets: miles reads the result, LeRobot loads it.
target/debug/miles-sim demo --task usb_insertion --seed 5 --episodes 1 --dataset "$work/miles2" > /dev/null
"$py" scripts/lerobot_check.py aggregate "$work/merged" "$work/miles,$work/miles2" 2>&1 | quiet
target/debug/miles-trainer inspect --dataset "$work/merged" --frames > "$work/merged.json"
"$py" scripts/lerobot_check.py lerobot "$work/merged" "$work/merged.json" 2>&1 | quiet

# LeRobot → miles
"$py" scripts/lerobot_check.py write "$work/lerobot" "$work/written.json" 2>&1 | quiet
target/debug/miles-trainer inspect --dataset "$work/lerobot" --frames > "$work/read.json"
"$py" scripts/lerobot_check.py compare "$work/written.json" "$work/read.json"
target/debug/miles-trainer train --dataset "$work/lerobot" --models "$work/models" --name elsewhere \
  --epochs 2 > "$work/train.json" 2> "$work/train.log"
test -s "$work/models/policies/elsewhere/1/policy.onnx"
echo "miles-trainer trained a policy on the dataset LeRobot wrote (version $(ls "$work/models/policies/elsewhere"))"
