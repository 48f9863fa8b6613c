#!/usr/bin/env bash
# The jobs of scripts/protocol-v2.sh for one task, against the daemon at MILES_ADDR.
set -euo pipefail
miles() { "$BIN/miles" "$@"; }
# Self-Replay's tables spend the block after MILES' (their own scenes).
case "$TASK" in pick_and_place|stack_blocks) block=$((BLOCK + 1)) ;; *) block=$BLOCK ;; esac
first=$((40000 + 1000 * block))
seeds="[$(seq -s, "$first" $((first + EPISODES - 1)))]"
run="$DATA/runs/$TASK"
case "$TASK" in
  pick_and_place|stack_blocks)
    miles start self-replay --task "$TASK" --set "evaluation.seeds=$seeds" --watch
    cp "$run/self-replay/evaluation.md" "$DATA/anywhere.md"
    cp "$run/self-replay/evaluation.json" "$DATA/anywhere.json"
    miles eval --task "$TASK" --methods self-replay --set "evaluation.seeds=$seeds" \
      --set 'evaluation.start.mode="oracle-start"' --set self_replay.distractors=0
    cp "$run/self-replay/evaluation.md" "$DATA/oracle-start.md"
    cp "$run/self-replay/evaluation.json" "$DATA/oracle-start.json"
    ;;
  *)
    miles start pipeline --task "$TASK" --set "evaluation.seeds=$seeds" \
      --set 'evaluation.methods=["miles","miles-paper","replay","replay+align+search","bc-demo","bc-demo+align+search"]' \
      --watch
    cp "$run/evaluation.md" "$DATA/anywhere.md"
    cp "$run/evaluation.json" "$DATA/anywhere.json"
    cp "$run/evaluation.png" "$DATA/anywhere.png"
    miles eval --task "$TASK" --methods miles,replay --set "evaluation.seeds=$seeds" \
      --set 'evaluation.start.mode="oracle-start"'
    cp "$run/evaluation.md" "$DATA/oracle-start.md"
    cp "$run/evaluation.json" "$DATA/oracle-start.json"
    ;;
esac
cat "$DATA/anywhere.md" "$DATA/oracle-start.md"
