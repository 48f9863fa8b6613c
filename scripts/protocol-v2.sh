#!/usr/bin/env bash
# Evaluation protocol version 2's reported tables (docs/results.md, docs/evaluation.md): per task,
# the whole MILES pipeline (demonstration, collection, training) and its evaluation on a TEST
# block under the default protocol (home start + B.1, placement ±8 cm / ±30°, grasp ±1.5 mm /
# ±3°, three distractors in view) with every method, then the oracle-start condition on the same
# seeds; for multi-stage tasks, Self-Replay the same way (without and with distractors).
# A test block is spent once: run this after every choice is frozen.
#
#   BLOCK=0 EPISODES=50 bash scripts/protocol-v2.sh usb_insertion key_insert_twist pick_and_place
#
# Single-stage tasks use test block BLOCK (seeds 40000 + 1000 BLOCK, …), Self-Replay's tasks
# block BLOCK + 1.
# The services run from a copy of the binaries (out/v2/bin), so the tree can be rebuilt
# meanwhile; each task's runs, logs and tables land in out/v2/TASK. JOBS names the script of
# jobs run per task against the daemon (default scripts/protocol-v2-jobs.sh; the
# architecture table's is scripts/architecture-jobs.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
: "${BLOCK:?set BLOCK, the test block these tables spend (docs/results.md lists the spent ones)}"
export BLOCK EPISODES="${EPISODES:-50}" JOBS="${JOBS:-scripts/protocol-v2-jobs.sh}"
bash scripts/fetch-models.sh
cargo build --locked -p miles-robot-sim -p miles-perception -p miles-trainer -p miles-orchestrator \
  --features miles-orchestrator/rerun   # the same build as run.sh and the test command
mkdir -p out/v2/bin
cp target/debug/miles target/debug/miles-sim target/debug/miles-perception \
  target/debug/miles-trainer target/debug/miles-orchestrator out/v2/bin/
export BIN="$PWD/out/v2/bin"
for task in "$@"; do
  export TASK="$task" DATA="out/v2/$task"
  mkdir -p "$DATA"
  echo "== $task: test block $BLOCK, $EPISODES episodes per method ($(git rev-parse --short HEAD), $(date -u +%FT%TZ))"
  bash scripts/with-service.sh MILES_SIM "$BIN/miles-sim" -- \
    bash scripts/with-service.sh MILES_PERCEPTION "$BIN/miles-perception" --models .cache/models -- \
    bash -c 'exec bash scripts/with-service.sh MILES_ADDR "$BIN/miles-orchestrator" \
      --robot "$MILES_SIM" --perception "$MILES_PERCEPTION" --data "$DATA" \
      --models .cache/models --trainer "$BIN/miles-trainer" --no-resume -- \
      bash "$JOBS"'
done
