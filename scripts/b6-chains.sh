#!/usr/bin/env bash
# MILES B.6's table (docs/results.md): per task, both stage pipelines, the chain (miles-chain,
# replay-chain) and Self-Replay on the same test block, each against scripts/sim-daemon.sh's
# services on DATA=out/b6/<task>. A test block is spent once: run this after every choice is
# frozen (docs/evaluation.md).
#
#   BLOCK=3 bash scripts/b6-chains.sh pick_and_place bread_in_toaster
#
# BIN: the binaries' directory (default: a copy of target/debug in out/b6/bin, so the tree can be
# rebuilt meanwhile).
set -euo pipefail
cd "$(dirname "$0")/.."
: "${BLOCK:?set BLOCK, the test block these tables spend (docs/results.md lists the spent ones)}"
if [ -z "${BIN:-}" ]; then
  mkdir -p out/b6/bin
  cp target/debug/{miles,miles-sim,miles-perception,miles-trainer,miles-orchestrator} out/b6/bin/
  BIN=$PWD/out/b6/bin
fi
export BIN
first=$((40000 + 1000 * BLOCK))
seeds="[$(seq -s, "$first" $((first + ${EPISODES:-50} - 1)))]"
for task in "$@"; do
  DATA=out/b6/$task; mkdir -p "$DATA"
  d() { bash scripts/sim-daemon.sh "$DATA" -- "$@"; }
  for s in 0 1; do
    [ -e "$DATA/runs/${task}_s$s/training.json" ] && continue
    echo "== $(date -u +%FT%TZ) ${task}_s$s pipeline"
    d start pipeline --task "${task}_s$s" --set 'evaluation.methods=["miles","replay"]' \
      --set 'evaluation.seeds=[11000,11001]' --watch
  done
  echo "== $(date -u +%FT%TZ) $task chain, block $BLOCK"
  d start evaluate --task "$task" --run chain --set 'evaluation.methods=["miles-chain","replay-chain"]' \
    --set "evaluation.seeds=$seeds" --watch
  echo "== $(date -u +%FT%TZ) $task self-replay, block $BLOCK"
  d start self-replay --task "$task" --set "evaluation.seeds=$seeds" --watch
done
