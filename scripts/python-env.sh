#!/usr/bin/env bash
# Creates .cache/venv with the Python client's pinned packages (from PyPI) and generates the
# miles.v1 stubs from proto/ into examples/python/miles/v1/. Idempotent; prints the venv's python.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.cache/venv"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv" >&2
fi
if ! "$venv/bin/python" -c "import grpc, grpc_tools, grpc_health, onnx, onnxruntime" 2>/dev/null; then
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$root/examples/python/requirements.txt" >&2
fi
out="$root/examples/python"
mkdir -p "$out/miles/v1"
touch "$out/miles/__init__.py" "$out/miles/v1/__init__.py"
"$venv/bin/python" -m grpc_tools.protoc -I "$root/proto" \
  --python_out="$out" --grpc_python_out="$out" \
  "$root"/proto/miles/v1/*.proto >&2
echo "$venv/bin/python"
