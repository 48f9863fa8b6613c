#!/usr/bin/env bash
# Reads a Rerun recording (.rrd) back with Rerun's own CLI (rerun-sdk 0.36.3, installed into
# .cache/rerun-venv if missing): `rerun rrd verify` decodes every chunk, `rerun rrd print` lists them.
# Prints "application_id: ID", "blueprint: yes|no" (whether the file carries its own blueprint) and
# one "entity: /path" line per recorded entity. Exits non-zero when the file can't be decoded or
# holds no entity; only warns when the RRD footer is missing (writer not closed cleanly).
# Also used by rerun-screenshot.sh, which needs the application id.
set -euo pipefail
[ $# -eq 1 ] || { echo "usage: $0 RRD_FILE" >&2; exit 2; }
rrd="$1"
[ -f "$rrd" ] || { echo "rerun-check: no such file: $rrd" >&2; exit 1; }
venv="$(cd "$(dirname "$0")/.." && pwd)/.cache/rerun-venv"
if ! "$venv/bin/rerun" --version 2>/dev/null | grep -q '^rerun-cli 0\.36\.3 '; then
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv" >&2
  "$venv/bin/pip" install --quiet --disable-pip-version-check rerun-sdk==0.36.3 >&2
fi
rerun="$(echo "$venv"/lib/python3*/site-packages/rerun_sdk/rerun_cli/rerun)" # binary, not pip's wrapper
"$rerun" rrd verify --check-footers false "$rrd" >&2 || { echo "rerun-check: cannot decode $rrd" >&2; exit 1; }
"$rerun" rrd verify "$rrd" >/dev/null 2>&1 || echo "rerun-check: warning: $rrd has no valid RRD footer" >&2
# `rrd print` shows a StoreInfo (Debug: `StoreId(` / `Recording,` or `Blueprint,` / `"APP_ID",`) per
# store and one line per chunk: `Chunk(ID) with N rows (SIZE) - /entity/path - data columns: [...]`;
# the blueprint's chunks (the layout) are those whose columns are blueprint components.
printed="$("$rerun" rrd print "$rrd" 2>/dev/null)"
parsed="$(awk '
  /StoreId\($/ { getline kind; getline app; gsub(/[ ,]/, "", kind); sub(/^ *"/, "", app); sub(/",$/, "", app)
                 if (kind == "Recording" && !seen++) print "application_id: " app; if (kind == "Blueprint") bp = 1; next }
  /^Chunk\(/ && !/Blueprint:|ViewContents:/ {
    sub(/^Chunk\([^)]*\) with [0-9]+ rows \([^)]*\) - /, ""); sub(/ - data columns: .*/, "")
    if ($0 !~ /^\/__/) print "entity: " $0 }
  END { print "blueprint: " (bp ? "yes" : "no") }' <<<"$printed")"
app="$(sed -n 's/^application_id: //p' <<<"$parsed" | head -n1)"
entities="$(grep '^entity: ' <<<"$parsed" | sort -u || true)"
[ -n "$app" ] && [ -n "$entities" ] || { echo "rerun-check: no recorded entities in $rrd" >&2; exit 1; }
echo "application_id: $app"
grep '^blueprint: ' <<<"$parsed"
echo "$entities"
