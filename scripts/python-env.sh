#!/usr/bin/env bash
# Creates .cache/venv with the examples' and tools' pinned packages (from PyPI) and installs the
# Python client package (clients/python: its miles.v1 stubs generated from proto/ at build).
# Reinstalls the client when proto/ or the package changed. Idempotent; prints the venv's python.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.cache/venv"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv" >&2
fi
if ! "$venv/bin/python" -c "import grpc, grpc_tools, grpc_health, onnx, onnxruntime, datasets, pyarrow, pandas, PIL, moto.server" 2>/dev/null; then
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$root/examples/python/requirements.txt" >&2
fi
stamp="$venv/.miles-client"
want="$(cd "$root" && cat proto/miles/v1/*.proto clients/python/pyproject.toml clients/python/setup.py \
  clients/python/src/miles/*.py | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  "$venv/bin/pip" install --quiet --disable-pip-version-check --force-reinstall --no-deps "$root/clients/python" >&2
  echo "$want" > "$stamp"
fi
echo "$venv/bin/python"
