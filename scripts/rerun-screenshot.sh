#!/usr/bin/env bash
# Saves a PNG screenshot of the official Rerun viewer (0.36.3) showing a recording, for the README.
# Runs the viewer's own `--headless` mode (offscreen egui_kittest harness, no X display needed),
# rendered in software by Mesa's lavapipe Vulkan driver (WGPU_BACKEND=vulkan; the GL backend fails
# with llvmpipe). rerun-check.sh validates the file (and installs rerun-sdk); the apt packages are
# installed here if missing. Unless the file has its own blueprint, a one-line blueprint makes the
# time cursor follow the end of the recording. Two ways to take the picture:
#  - default: wait until the viewer has read the file and gone idle, then ask it for a screenshot
#    over gRPC (rerun.experimental.ViewerClient). Always shows all data; the top bar keeps the
#    "Software rasterizer"/"Docker" warnings and window buttons.
#  - STYLED=1: `--screenshot-to`, which re-styles the UI like the web viewer at 2x density, but fires
#    10 frames after start-up, so a big recording is caught half-loaded (238 MB test file: 40%).
# WINDOW=1600x1000 sets the size in logical points; the PNG is WINDOW pixels either way.
set -euo pipefail
[ $# -eq 2 ] || { echo "usage: $0 RRD_FILE OUT_PNG" >&2; exit 2; }
rrd="$(realpath "$1")" png="$2" window="${WINDOW:-1600x1000}"
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.cache/rerun-venv"
info="$("$root/scripts/rerun-check.sh" "$rrd")"
missing=""
for p in libvulkan1 mesa-vulkan-drivers; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing >/dev/null
fi
tmp="$(mktemp -d)" tpid=""
trap '[ -z "$tpid" ] || kill "$tpid" 2>/dev/null || true; rm -rf "$tmp"' EXIT
trap 'exit 130' INT TERM
mkdir -m 700 "$tmp/xdg"
fail() { cat "$tmp/log" >&2; echo "rerun-screenshot: no screenshot taken" >&2; exit 1; }
args=("$rrd")
if grep -q '^blueprint: no$' <<<"$info"; then
  RUST_LOG=error "$venv/bin/python" -c 'import sys, rerun.blueprint as rrb
rrb.Blueprint(rrb.TimePanel(play_state="following")).save(sys.argv[1], sys.argv[2])' \
    "$(sed -n 's/^application_id: //p' <<<"$info")" "$tmp/follow.rbl"
  args+=("$tmp/follow.rbl")
fi
port="$("$venv/bin/python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
[ "${STYLED:-0}" = 1 ] && args+=(--screenshot-to "$tmp/shot.png")
# RUST_LOG=error keeps log toasts out of the picture; its gRPC server listens on localhost only.
XDG_RUNTIME_DIR="$tmp/xdg" WGPU_BACKEND=vulkan RUST_LOG=error timeout -k 5 300 \
  "$(echo "$venv"/lib/python3*/site-packages/rerun_sdk/rerun_cli/rerun)" --headless --bind 127.0.0.1 \
  --port "$port" --window-size "$window" "${args[@]}" >"$tmp/log" 2>&1 &
tpid=$!
if [ "${STYLED:-0}" = 1 ]; then
  wait "$tpid" || true
else # loaded = the file is closed and the viewer used <10% of a core for 2 s in a row
  sleep 1; vpid="$(pgrep -P "$tpid")" || fail
  idle=0 last=0
  for _ in $(seq 240); do
    sleep 0.5; t="$(awk '{print $14 + $15}' "/proc/$vpid/stat" 2>/dev/null)" || fail
    if [ $((t - last)) -le 5 ] && ! ls -l "/proc/$vpid/fd" | grep -qF -- "-> $rrd"; then idle=$((idle + 1)); else idle=0; fi
    last=$t; [ "$idle" -lt 4 ] || break
  done
  "$venv/bin/python" -c 'import sys; from rerun.experimental import ViewerClient
ViewerClient(sys.argv[1]).save_screenshot(sys.argv[2])' "rerun+http://127.0.0.1:$port/proxy" "$tmp/shot.png" || fail
  for _ in $(seq 60); do [ -s "$tmp/shot.png" ] && break; sleep 0.5; done
  sleep 0.5; kill "$tpid"; wait "$tpid" || true
fi
tpid=""
[ -s "$tmp/shot.png" ] || fail
mkdir -p "$(dirname "$png")"
"$venv/bin/python" -c 'import sys; from PIL import Image
im = Image.open(sys.argv[1]).convert("RGB"); size = tuple(map(int, sys.argv[3].split("x")))
(im if im.size == size else im.resize(size, Image.LANCZOS)).save(sys.argv[2]); print(sys.argv[2], *size)' \
  "$tmp/shot.png" "$png" "$window"
