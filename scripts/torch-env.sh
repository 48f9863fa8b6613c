#!/usr/bin/env bash
# Creates .cache/torch-venv with the benchmarks' peers (benches/reference/requirements.txt:
# PyTorch and ONNX Runtime's Python API, from PyPI). Idempotent; prints the venv's python.
# Used by `miles-trainer bench --compare` and `miles-perception bench --compare`.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.cache/torch-venv"
req="$root/benches/reference/requirements.txt"
stamp="$venv/.requirements"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv" >&2
fi
if [ "$(cat "$stamp" 2>/dev/null)" != "$(sha256sum < "$req")" ]; then
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$req" >&2
  sha256sum < "$req" > "$stamp"
fi
echo "$venv/bin/python"
