#!/usr/bin/env bash
# Creates .cache/libtorch-venv with the PyTorch whose library burn's LibTorch backend links
# (tch 0.22 expects PyTorch 2.9.0; from PyPI), for `miles-trainer --features tch`. Idempotent.
# Prints the environment the build and the trainer need, for `eval`:
#
#   eval "$(bash scripts/libtorch-env.sh)"
#   cargo build -p miles-trainer --features tch
#   BURN_DEVICE=tch target/debug/miles-trainer bench --compare
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.cache/libtorch-venv"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv" >&2
fi
if ! "$venv/bin/python" -c 'import torch, sys; sys.exit(torch.__version__.split("+")[0] != "2.9.0")' 2>/dev/null; then
  "$venv/bin/pip" install --quiet --disable-pip-version-check torch==2.9.0 >&2
fi
lib="$("$venv/bin/python" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')"
echo "export VIRTUAL_ENV='$venv' PATH='$venv/bin':\"\$PATH\" LIBTORCH_USE_PYTORCH=1"
echo "export LD_LIBRARY_PATH='$lib'\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
