#!/usr/bin/env bash
# The robot pool's speed-up (docs/benchmarks.md#robot-pool): one small MILES run (demo,
# collection, training) on TASK, then the same evaluation — EPISODES validation seeds × the
# methods miles and replay — by a daemon over 1 and then 2 simulators, each in its own process.
#
#   bash scripts/pool-bench.sh            # usb_insertion, 20 seeds × 2 methods = 40 episodes
#
# Prints each evaluation's wall time (its report's wall_s) and the success table, which must
# be the same on 1 and 2 robots (an episode depends on its seed, not on the robot).
set -euo pipefail
cd "$(dirname "$0")/.."
export TASK="${TASK:-usb_insertion}" EPISODES="${EPISODES:-20}"
export DATA="${DATA:-out/pool-bench}"
bash scripts/fetch-models.sh
cargo build --locked --workspace --bins --features miles-orchestrator/rerun  # the test command's build
export BIN="$PWD/target/debug"
rm -rf "$DATA"
echo "== training a small MILES policy on $TASK ($(git rev-parse --short HEAD))"
"$BIN/miles" run --task "$TASK" --episodes 1 --trajectories "${Z:-3}" --epochs "${EPOCHS:-6}" \
  --data "$DATA" --set 'evaluation.methods=["replay"]' >"$DATA.run.log" 2>&1
export SEEDS="[$(seq -s, 11000 $((11000 + EPISODES - 1)))]"
eval_on() {  # the evaluation against the daemon at MILES_ADDR, its wall time and table
  "$BIN/miles" eval --task "$TASK" --methods miles,replay --set "evaluation.seeds=$SEEDS" >/dev/null
  python3 - "$DATA/runs/$TASK/evaluation.json" "$1" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
n = sum(m["episodes"] for m in r["methods"])
print(f"robots {r['robots']}: {n} episodes in {r['wall_s']:.1f} s ({r['wall_s'] / n:.2f} s per episode)")
for m in r["methods"]:
    print(f"  {m['method']}: {m['successes']}/{m['episodes']}, mean episode wall {m['mean_wall_s']:.2f} s")
PY
  cp "$DATA/runs/$TASK/evaluation.md" "$DATA/evaluation-$1-robots.md"
}
export -f eval_on
daemon() {  # daemon ROBOT... : the orchestrator over these robots, then eval_on
  local args=()
  for r in "$@"; do args+=(--robot "$r"); done
  bash scripts/with-service.sh MILES_ADDR "$BIN/miles-orchestrator" "${args[@]}" \
    --perception "$MILES_PERCEPTION" --data "$DATA" --models .cache/models \
    --trainer "$BIN/miles-trainer" --no-resume -- bash -c "eval_on $#"
}
export -f daemon
bash scripts/with-service.sh MILES_PERCEPTION "$BIN/miles-perception" --models .cache/models -- \
  bash scripts/with-service.sh SIM0 "$BIN/miles-sim" -- \
  bash -c 'daemon "$SIM0"'
bash scripts/with-service.sh MILES_PERCEPTION "$BIN/miles-perception" --models .cache/models -- \
  bash scripts/with-service.sh SIM0 "$BIN/miles-sim" -- \
  bash scripts/with-service.sh SIM1 "$BIN/miles-sim" -- \
  bash -c 'daemon "$SIM0" "$SIM1"'
diff <(sed 1d "$DATA/evaluation-1-robots.md" | cut -d'|' -f2-4) \
     <(sed 1d "$DATA/evaluation-2-robots.md" | cut -d'|' -f2-4) \
  && echo "the same successes on 1 and 2 robots"
