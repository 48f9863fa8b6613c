#!/usr/bin/env bash
# Creates .cache/robosuite-venv with the robosuite bridge's pinned packages (PyPI; MuJoCo renders
# headless through EGL, from the system's Mesa — installed with apt where missing) and generates
# the miles.v1 stubs into services/robosuite-bridge/miles/v1/. Idempotent; prints the venv's python.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bridge="$root/services/robosuite-bridge"
venv="$root/.cache/robosuite-venv"
if ! ldconfig -p | grep -q 'libEGL.so.1'; then
  echo "installing Mesa's EGL (libegl1, libgl1) for headless MuJoCo rendering" >&2
  if [ "$(id -u)" = 0 ]; then sudo=""; else sudo="sudo"; fi
  $sudo apt-get update -qq >&2 && $sudo apt-get install -y -qq libegl1 libgl1 libgles2 >&2
fi
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv" >&2
fi
if ! cmp -s "$bridge/requirements.txt" "$venv/.requirements" 2>/dev/null; then
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$bridge/requirements.txt" >&2
  cp "$bridge/requirements.txt" "$venv/.requirements"
fi
mkdir -p "$bridge/miles/v1"
touch "$bridge/miles/__init__.py" "$bridge/miles/v1/__init__.py"
"$venv/bin/python" -m grpc_tools.protoc -I "$root/proto" \
  --python_out="$bridge" --grpc_python_out="$bridge" \
  "$root"/proto/miles/v1/*.proto >&2
echo "$venv/bin/python"
