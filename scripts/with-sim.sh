#!/usr/bin/env bash
# Usage: scripts/with-sim.sh BINARY COMMAND...
# Starts miles-sim (BINARY) on a free loopback port, runs COMMAND with MILES_SIM_ADDR set, and
# always stops the server afterwards. COMMAND's exit status is returned.
set -euo pipefail
bin="$1"; shift
log="$(mktemp)"
"$bin" --listen 127.0.0.1:0 >"$log" 2>&1 &
pid=$!
trap 'kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; rm -f "$log"' EXIT
for _ in $(seq 1 100); do
  addr="$(sed -n 's/^miles-sim listening on //p' "$log")"
  [ -n "$addr" ] && break
  if ! kill -0 "$pid" 2>/dev/null; then cat "$log" >&2; exit 1; fi
  sleep 0.1
done
[ -n "${addr:-}" ] || { echo "miles-sim did not start" >&2; cat "$log" >&2; exit 1; }
export MILES_SIM_ADDR="$addr"
"$@"
