#!/usr/bin/env bash
# Rebuilds vendor/burn-tch: burn-tch as published (from cargo's registry cache), without its
# example binaries, with vendor/burn-tch.patch applied. Run after changing the patch or moving
# to another burn release (then bump VERSION and check the patch still applies).
set -euo pipefail
VERSION="${VERSION:-0.22.1}"
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
cargo fetch --locked >/dev/null 2>&1 || true
src="$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/burn-tch-"$VERSION" 2>/dev/null | head -1)"
[ -n "$src" ] || { echo "burn-tch $VERSION is not in cargo's registry cache (cargo fetch)" >&2; exit 1; }
rm -rf vendor/burn-tch
cp -r "$src" vendor/burn-tch
cd vendor/burn-tch
rm -rf Cargo.lock .cargo-ok .cargo_vcs_info.json src/bin
# The published manifest lists the example binaries just removed.
python3 - <<'PY'
import re
s = open("Cargo.toml").read()
s = re.sub(r'\[\[bin\]\]\nname = "[a-z]+"\npath = "src/bin/[a-z]+\.rs"\n\n', "", s)
open("Cargo.toml", "w").write(s)
PY
patch -p1 --quiet < ../burn-tch.patch
echo "vendor/burn-tch: burn-tch $VERSION + vendor/burn-tch.patch"
