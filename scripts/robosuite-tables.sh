#!/usr/bin/env bash
# The robosuite tables (docs/results.md#robosuites-panda): per task on the robosuite bridge,
# MILES beside open-loop replay and demo-only BC (`miles run`, single-stage tasks), or the
# Self-Replay job (stack, pick_place_can), EPISODES episodes per method on test block BLOCK
# of robosuite's own scenes (its placement samplers seeded 40000 + 1000 BLOCK, …).
# A test block is spent once: run this after every choice is frozen.
#
#   BLOCK=0 EPISODES=50 bash scripts/robosuite-tables.sh lift door nut_assembly_square stack pick_place_can
#
# ROBOTS=K starts K bridges for the single-stage tasks (`miles run --robots K`): the evaluation's
# episodes run on whichever bridge is free.
#
# The services run from a copy of the binaries (out/robosuite/bin), so the tree can be rebuilt
# meanwhile; each task's runs, logs and tables land in out/robosuite/TASK.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${BLOCK:?set BLOCK, the test block these tables spend (docs/results.md lists the spent ones)}"
export BLOCK EPISODES="${EPISODES:-50}" ROBOTS="${ROBOTS:-1}"
py="$(bash scripts/robosuite-env.sh)"
bash scripts/fetch-models.sh
cargo build --workspace --locked --bins --features miles-orchestrator/rerun   # the test command's build
mkdir -p out/robosuite/bin
cp target/debug/miles target/debug/miles-perception target/debug/miles-trainer \
  target/debug/miles-orchestrator out/robosuite/bin/
export BIN="$PWD/out/robosuite/bin" PY="$py"
first=$((40000 + 1000 * BLOCK))
export SEEDS="[$(seq -s, "$first" $((first + EPISODES - 1)))]"
# robosuite's samplers place the objects and it has no distractors: robosuite's default scene.
export NOMINAL='{"lighting":0,"camera_noise":0,"distractors":0,"shadows":false,"wrench_noise":0,"placement_position_m":0,"placement_yaw_rad":0,"grasp_offset_m":0,"grasp_yaw_rad":0,"distractors_in_view":false}'
for task in "$@"; do
  export TASK="$task" DATA="out/robosuite/$task"
  mkdir -p "$DATA"
  echo "== $task on robosuite: test block $BLOCK, $EPISODES episodes per method ($(git rev-parse --short HEAD), $(date -u +%FT%TZ))"
  case "$task" in
    stack|pick_place_can)
      bash scripts/with-service.sh MILES_ROBOT env -C services/robosuite-bridge "$PY" -m miles_bridge --task "$task" -- \
        bash scripts/with-service.sh MILES_PERCEPTION "$BIN/miles-perception" --models .cache/models -- \
        bash -c 'exec bash scripts/with-service.sh MILES_ADDR "$BIN/miles-orchestrator" \
          --robot "$MILES_ROBOT" --perception "$MILES_PERCEPTION" --data "$DATA" \
          --models .cache/models --trainer "$BIN/miles-trainer" --no-resume -- \
          "$BIN/miles" start self-replay --task "$TASK" --set "evaluation.seeds=$SEEDS" \
            --set "evaluation.variation=$NOMINAL" --set self_replay.distractors=0 --watch'
      cp "$DATA/runs/$task/self-replay/evaluation.md" "$DATA/table.md"
      ;;
    *)
      # A task shipped as a plug-in (services/robosuite-bridge/plugins/TASK.py) is loaded so.
      plugin=(); [ -f "services/robosuite-bridge/plugins/$task.py" ] && plugin=(--task-module "services/robosuite-bridge/plugins/$task.py")
      "$BIN/miles" run --robot-server robosuite --task "$task" "${plugin[@]}" --test-block "$BLOCK" --robots "$ROBOTS" \
        --episodes "$EPISODES" --set 'evaluation.methods=["miles","replay","bc-demo"]' --data "$DATA"
      cp "$DATA/runs/$task/evaluation.md" "$DATA/table.md"
      ;;
  esac
  cat "$DATA/table.md"
done
