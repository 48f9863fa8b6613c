#!/usr/bin/env bash
# The GPU check (issue 23): burn's GPU backend (wgpu: Vulkan on NVIDIA) checked against the CPU
# backend (the gradients of one training step agree: services/trainer/tests/gpu_backend.rs),
# then the trainer bench (frames/s per network) on the GPU and on the CPU, PyTorch's peer on
# CUDA beside it where torch sees a GPU, and, given a dataset, one short training on the GPU.
#
#   bash scripts/gpu-bench.sh            # a machine with a GPU and Rust: build, then check
#   bash scripts/gpu-bench.sh prepare    # here, without a GPU: build into .gpu/ what `device` runs
#   bash scripts/gpu-bench.sh device     # on the lent device machine (no cargo, no network),
#                                        # from the carried .gpu/: run(command, carry=[".gpu"])
#   DATASET=out/v2/usb_insertion/runs/usb_insertion/dataset bash scripts/gpu-bench.sh
#
# STEPS (default 20) bench steps per network; EPOCHS (default 3) of 50 steps for the training.
# `cuda` (burn's CUDA runtime) is not built: its build script downloads cubecl's LLVM bundle
# from outside the package registries. Without a GPU, `prepare` also runs the agreement test on
# Mesa's software Vulkan (llvmpipe) when it is installed (apt-get install mesa-vulkan-drivers).
set -euo pipefail
cd "$(dirname "$0")/.."
mode="${1:-local}"
steps="${STEPS:-20}"
gpu=.gpu # ignored (.gitignore); carried to the device machine by name

# The trainer with the wgpu backend and the agreement test's binary, into $1 (one build:
# cargo builds the package's binary for its integration tests, with the same features).
build() {
  local test_bin
  test_bin="$(cargo test --locked -p miles-trainer --features wgpu --test gpu_backend --no-run 2>&1 |
    sed -n 's/.*Executable tests\/gpu_backend.rs (\(.*\))/\1/p')"
  mkdir -p "$1"
  cp target/debug/miles-trainer "$1/miles-trainer"
  cp "$test_bin" "$1/gpu_backend"
}

# The check itself, with the binaries in $1.
check() {
  local bin="$1"
  command -v nvidia-smi >/dev/null &&
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  echo "== one training step on the GPU against flex (services/trainer/tests/gpu_backend.rs)"
  # A disagreement is reported and the benches still run: their figures say how fast, not
  # whether right. The script's exit status is the test's.
  local agreement=0
  "$bin/gpu_backend" --test-threads 1 || agreement=$?
  for device in wgpu flex; do
    for arch in compact miles-resnet18; do
      echo "== bench $arch on $device ($steps steps)"
      # (On llvmpipe the process can crash on its way out, after its figures: go on.)
      BURN_DEVICE="$device" "$bin/miles-trainer" bench --architecture "$arch" --steps "$steps" ||
        echo "(the bench exited with status $?)"
    done
  done
  if python3 -c "import torch, sys; sys.exit(not torch.cuda.is_available())" 2>/dev/null; then
    echo "== PyTorch on CUDA, the same networks and step (benches/reference/torch_bench.py)"
    python3 benches/reference/torch_bench.py --device cuda --steps "$steps"
  fi
  if [ -n "${DATASET:-}" ]; then
    local out
    out="$(mktemp -d)"
    for arch in compact miles-resnet18; do
      echo "== training $arch on wgpu: ${EPOCHS:-3} epochs of 50 steps on $DATASET"
      time env BURN_DEVICE=wgpu "$bin/miles-trainer" train --dataset "$DATASET" \
        --models "$out/models" --name "gpu-check-$arch" --architecture "$arch" \
        --epochs "${EPOCHS:-3}" --steps-per-epoch 50
    done
    rm -rf "$out"
  fi
  [ "$agreement" = 0 ] || echo "the GPU's training step did NOT agree with flex (above)" >&2
  return "$agreement"
}

case "$mode" in
  local)
    build "$gpu/bin"
    check "$gpu/bin"
    ;;
  prepare)
    build "$gpu/bin"
    # The carried tree is limited to 64 MiB: no symbols, and packed (~35 MB from ~160).
    strip -s "$gpu/bin/miles-trainer" "$gpu/bin/gpu_backend"
    if [ -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ]; then
      echo "== the agreement test on llvmpipe (Mesa's software Vulkan)"
      XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}" "$gpu/bin/gpu_backend" --test-threads 1 ||
        echo "(it did not agree on llvmpipe: docs/benchmarks.md)"
    fi
    XZ_OPT="-6 -T2" tar -C "$gpu" -cJf "$gpu/bin.tar.xz" bin
    rm -rf "$gpu/bin"
    # The Vulkan and EGL loaders the device machine's image lacks (device/README.md).
    rm -rf "$gpu/debs" /tmp/gpu-bench-apt && mkdir -p "$gpu/debs" /tmp/gpu-bench-apt/partial
    apt_o=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/gpu-bench-apt)
    apt-get "${apt_o[@]}" update -qq
    (cd "$gpu/debs" && apt-get "${apt_o[@]}" download -qq libvulkan1 libegl1 libglvnd0)
    du -sh "$gpu"
    echo "ready: run(command=\"bash scripts/gpu-bench.sh device\", carry=[\".gpu\"])"
    ;;
  device)
    for f in "$gpu"/debs/*.deb; do dpkg -x "$f" /; done
    ldconfig
    icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
    if [ -e "$icd" ]; then export VK_DRIVER_FILES="$icd"; fi
    # Python's tarfile: the image may lack xz.
    python3 -c "import tarfile, sys; tarfile.open(sys.argv[1]).extractall(sys.argv[2])" \
      "$gpu/bin.tar.xz" /tmp/gpu-bench
    check /tmp/gpu-bench/bin
    ;;
  *)
    echo "usage: gpu-bench.sh [prepare|device]" >&2
    exit 2
    ;;
esac
