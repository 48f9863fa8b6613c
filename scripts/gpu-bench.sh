#!/usr/bin/env bash
# The GPU check (issue 23), for a machine with an accelerator: builds the trainer with a GPU
# backend, prints the device, runs the trainer bench (frames/s per network) on the GPU and on
# the CPU in the same run, and, given a dataset, one short training on the GPU.
#
#   bash scripts/gpu-bench.sh                        # FEATURE=cuda (default) or wgpu
#   DATASET=out/v2/usb_insertion/runs/usb_insertion/dataset bash scripts/gpu-bench.sh
#
# STEPS (default 20) bench steps per network; EPOCHS (default 3) of 50 steps for the training.
set -euo pipefail
cd "$(dirname "$0")/.."
feature="${FEATURE:-cuda}"
steps="${STEPS:-20}"
command -v nvidia-smi >/dev/null &&
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
cargo build --release --locked -p miles-trainer --features "$feature"
trainer=target/release/miles-trainer
for device in "$feature" flex; do
  for arch in compact miles-resnet18; do
    echo "== bench $arch on $device ($steps steps)"
    BURN_DEVICE="$device" "$trainer" bench --architecture "$arch" --steps "$steps"
  done
done
if [ -n "${DATASET:-}" ]; then
  out="$(mktemp -d)"
  for arch in compact miles-resnet18; do
    echo "== training $arch on $feature: ${EPOCHS:-3} epochs of 50 steps on $DATASET"
    time env BURN_DEVICE="$feature" "$trainer" train --dataset "$DATASET" \
      --models "$out/models" --name "gpu-check-$arch" --architecture "$arch" \
      --epochs "${EPOCHS:-3}" --steps-per-epoch 50
  done
  rm -rf "$out"
fi
