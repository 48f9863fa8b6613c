#!/usr/bin/env bash
# Issue 21's "the paper's network once": MILES with the paper's ResNet-18 policy beside the
# default compact one, on one collection of one task, each evaluated on the same test block
# under the default protocol. Run through scripts/protocol-v2.sh:
#
#   JOBS=scripts/architecture-jobs.sh BLOCK=4 EPISODES=50 bash scripts/protocol-v2.sh usb_insertion
#
# miles-resnet18 trains at ~28 frames/s on the 2-core machine (docs/benchmarks.md), so 1500
# steps would take ~2 h: it gets STEPS (default 600) steps, and compact is trained and evaluated
# at that budget too, beside its default 1500. Each training registers a new version of
# <task>-miles; `miles eval` deploys the newest.
set -euo pipefail
miles() { "$BIN/miles" "$@"; }
steps="${STEPS:-600}"
run="$DATA/runs/$TASK"
eval_table() { # name: evaluate the newest <task>-miles, keep its table
  miles eval --task "$TASK" --methods miles --test-block "$BLOCK" --episodes "$EPISODES"
  cp "$run/evaluation.md" "$DATA/$1.md"
  cp "$run/evaluation.json" "$DATA/$1.json"
}
train_arch() { # architecture steps
  miles train --task "$TASK" --set 'evaluation.methods=["miles"]' \
    --set "train_args=[\"--epochs\",\"30\",\"--steps-per-epoch\",\"$(($2 / 30))\",\"--architecture\",\"$1\"]"
}
miles start pipeline --task "$TASK" --set 'evaluation.methods=["miles"]' --set "evaluation.seeds=$(
  seq -s, $((40000 + 1000 * BLOCK)) $((40000 + 1000 * BLOCK + EPISODES - 1)) | sed 's/.*/[&]/')" --watch
cp "$run/evaluation.md" "$DATA/compact-1500.md"
cp "$run/evaluation.json" "$DATA/compact-1500.json"
train_arch miles-resnet18 "$steps"
eval_table "miles-resnet18-$steps"
train_arch compact "$steps"
eval_table "compact-$steps"
head -n 40 "$DATA"/*.md
