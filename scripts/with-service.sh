#!/usr/bin/env bash
# Usage: scripts/with-service.sh VAR BINARY [ARGS...] -- COMMAND...
# Starts BINARY ARGS --listen 127.0.0.1:0, waits for its "listening on ADDR" line, exports
# VAR=ADDR, runs COMMAND, and always stops the service afterwards. COMMAND's status is returned.
set -euo pipefail
var="$1"; shift
cmd=()
while [ "$#" -gt 0 ] && [ "$1" != "--" ]; do cmd+=("$1"); shift; done
[ "${1:-}" = "--" ] || { echo "usage: $0 VAR BINARY [ARGS...] -- COMMAND..." >&2; exit 2; }
shift
log="$(mktemp)"
"${cmd[@]}" --listen 127.0.0.1:0 >"$log" 2>&1 &
pid=$!
trap 'kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; rm -f "$log"' EXIT
addr=""
for _ in $(seq 1 600); do
  addr="$(sed -n 's/^.* listening on //p' "$log" | head -n 1)"
  [ -n "$addr" ] && break
  if ! kill -0 "$pid" 2>/dev/null; then cat "$log" >&2; exit 1; fi
  sleep 0.1
done
[ -n "$addr" ] || { echo "${cmd[0]} did not start" >&2; cat "$log" >&2; exit 1; }
export "$var=$addr"
"$@"
