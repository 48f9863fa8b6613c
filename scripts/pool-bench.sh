#!/usr/bin/env bash
# The robot pool's speed-up (docs/benchmarks.md#robot-pool): one small MILES run (demo,
# collection, training) on TASK, then the same evaluation — EPISODES validation seeds × the
# methods miles and replay — by a daemon over 1 and then 2 simulators, each in its own process,
# and one collection (Z = COLLECT_Z, default 10) around the run's demonstration by each
# (NO_COLLECT=1 skips it).
#
#   bash scripts/pool-bench.sh            # usb_insertion, 20 seeds × 2 methods = 40 episodes
#   REUSE=1 ROUNDS=3 bash scripts/pool-bench.sh     # the same policy, 1 and 2 robots 3 times
#   REUSE=1 THREADS=1 bash scripts/pool-bench.sh    # one core per service
#
# THREADS sets each simulator's rayon threads and the perception service's ONNX Runtime
# threads (default: theirs, all cores); REUSE=1 evaluates the policy an earlier run trained.
# Prints each evaluation's wall time (its report's wall_s) and the success table, which must
# be the same on 1 and 2 robots (an episode depends on its seed, not on the robot), and each
# collection's wall and robot time, R and what it kept (these differ: on 2 robots each segment
# of the demonstration starts in a freshly reset scene).
set -euo pipefail
cd "$(dirname "$0")/.."
export TASK="${TASK:-usb_insertion}" EPISODES="${EPISODES:-20}"
export DATA="${DATA:-out/pool-bench}"
bash scripts/fetch-models.sh
cargo build --locked --workspace --bins --features miles-orchestrator/rerun  # the test command's build
export BIN="$PWD/target/debug"
if [ -z "${REUSE:-}" ] || [ ! -d "$DATA/runs/$TASK" ]; then
  rm -rf "$DATA"; mkdir -p "$(dirname "$DATA")"
  echo "== training a small MILES policy on $TASK ($(git rev-parse --short HEAD))"
  "$BIN/miles" run --task "$TASK" --episodes 1 --trajectories "${Z:-3}" --epochs "${EPOCHS:-6}" \
    --data "$DATA" --set 'evaluation.methods=["replay"]' >"$DATA.run.log" 2>&1
fi
perception_threads=()
if [ -n "${THREADS:-}" ]; then
  export RAYON_NUM_THREADS="$THREADS"
  perception_threads=(--threads "$THREADS")
fi
echo "== evaluations ($(git rev-parse --short HEAD)): threads per service ${THREADS:-default}"
export SEEDS="[$(seq -s, 11000 $((11000 + EPISODES - 1)))]"
eval_on() {  # the evaluation against the daemon at MILES_ADDR, its wall time and table
  local before after cpu0 cpu1
  cpu() {  # CPU time so far of each service process: NAME CLOCK-TICKS per line
    for n in miles-sim miles-perception miles-orchestrator; do
      pgrep -f "/$n --" | while read -r p; do
        echo "$n $(awk '{print $14 + $15}' "/proc/$p/stat")"
      done
    done
  }
  before="$(head -n1 /proc/stat)"; cpu0="$(cpu)"
  "$BIN/miles" eval --task "$TASK" --methods miles,replay --set "evaluation.seeds=$SEEDS" >/dev/null
  after="$(head -n1 /proc/stat)"; cpu1="$(cpu)"
  python3 - "$DATA/runs/$TASK/evaluation.json" "$before" "$after" "$cpu0" "$cpu1" <<'PY'
import collections, json, os, sys
r = json.load(open(sys.argv[1]))
# CPU seconds per service over the evaluation, summed over its processes.
spent = collections.Counter()
for sign, text in ((-1, sys.argv[4]), (1, sys.argv[5])):
    for line in text.splitlines():
        name, ticks = line.split()
        spent[name] += sign * int(ticks) / os.sysconf("SC_CLK_TCK")
# The machine's CPU time over the evaluation (/proc/stat): how busy its cores were.
t0, t1 = ([int(x) for x in a.split()[1:]] for a in sys.argv[2:4])
d = [b - a for a, b in zip(t0, t1)]
busy = 1 - (d[3] + d[4]) / sum(d)
n = sum(m["episodes"] for m in r["methods"])
print(f"robots {r['robots']}: {n} episodes in {r['wall_s']:.1f} s ({r['wall_s'] / n:.2f} s per episode), "
      f"CPU busy {busy * 100:.0f}% of {os.cpu_count()} cores")
print("  CPU s per episode: " + ", ".join(f"{k} {v / n:.2f}" for k, v in sorted(spent.items())))
for m in r["methods"]:
    print(f"  {m['method']}: {m['successes']}/{m['episodes']}, mean episode wall {m['mean_wall_s']:.2f} s")
PY
  cp "$DATA/runs/$TASK/evaluation.md" "$DATA/evaluation-$1-robots.md"
  [ -n "${NO_COLLECT:-}" ] || collect_on "$1"
}
export -f eval_on
collect_on() {  # one MILES collection (Z = ${COLLECT_Z:-10}) around the run's demo: wall time, R
  # In a run of its own (a copy of the demonstration), so that the evaluated run keeps its R.
  local run="$TASK-pool" dir="$DATA/runs/$TASK-pool"
  rm -rf "$dir"; mkdir -p "$dir"
  cp -r "$DATA/runs/$TASK"/demo* "$dir/"
  "$BIN/miles" start collect --watch --task "$TASK" --run "$run" \
    --set "collection.trajectories_per_waypoint=${COLLECT_Z:-10}" >/dev/null 2>&1
  python3 - "$dir" "$1" <<'PY'
import json, sys
c = json.load(open(sys.argv[1] + "/collection.json"))
p = json.load(open(sys.argv[1] + "/collection-progress.json"))
o = c["outcome"]
segs = p.get("segments", [])
ran = sum(1 for s in segs if s["next_waypoint"] > s["start"] or s["done"])
print(f"robots {sys.argv[2]}: collection {c['wall_s']:.1f} s wall, {c['robot_s']:.0f} s robot time, "
      f"R = {o['r']}/{c['waypoints']}{' (disturbed)' if o['disturbed'] else ''} "
      f"(ground truth: {c['ground_truth_disturbance'] or 'intact'}), kept {o['kept']} up to R, "
      f"unreachable {o['unreachable']}" + (f", {ran} of {len(segs)} segments run" if segs else ""))
print(f"  kept per wall s {o['kept'] / c['wall_s']:.1f}, robot s per wall s {c['robot_s'] / c['wall_s']:.1f}")
PY
}
export -f collect_on
daemon() {  # daemon ROBOT... : the orchestrator over these robots, then eval_on
  local args=()
  for r in "$@"; do args+=(--robot "$r"); done
  bash scripts/with-service.sh MILES_ADDR "${DAEMON:-$BIN/miles-orchestrator}" "${args[@]}" \
    --perception "$MILES_PERCEPTION" --data "$DATA" --models .cache/models \
    --trainer "$BIN/miles-trainer" --no-resume -- bash -c "eval_on $#"
}
export -f daemon
for round in $(seq 1 "${ROUNDS:-1}"); do  # alternated, so that a busy spell hits both
  echo "-- round $round"
  bash scripts/with-service.sh MILES_PERCEPTION "$BIN/miles-perception" --models .cache/models "${perception_threads[@]}" -- \
    bash scripts/with-service.sh SIM0 "$BIN/miles-sim" -- \
    bash -c 'daemon "$SIM0"'
  bash scripts/with-service.sh MILES_PERCEPTION "$BIN/miles-perception" --models .cache/models "${perception_threads[@]}" -- \
    bash scripts/with-service.sh SIM0 "$BIN/miles-sim" -- \
    bash scripts/with-service.sh SIM1 "$BIN/miles-sim" -- \
    bash -c 'daemon "$SIM0" "$SIM1"'
done
diff <(sed 1d "$DATA/evaluation-1-robots.md" | cut -d'|' -f2-4) \
     <(sed 1d "$DATA/evaluation-2-robots.md" | cut -d'|' -f2-4) \
  && echo "the same successes on 1 and 2 robots"
