#!/usr/bin/env bash
# One robosuite bridge serving TASK, miles-perception and a daemon on DATA, all on loopback;
# then `miles ARGS…` against them, and everything stopped afterwards.
#
#   bash scripts/robosuite-daemon.sh stack out/rs/stack -- start self-replay --task stack --watch
#   bash scripts/robosuite-daemon.sh stack out/rs/stack -- eval --task stack --methods self-replay --test-block 5
#
# BIN (default target/debug) holds the binaries; TASK_MODULE=FILE loads a bridge plug-in.
# robosuite's scenes have no distractors: `start` and `eval` get robosuite's default scene
# (evaluation.variation all zero, self_replay.distractors 0), as `miles run --robot-server
# robosuite` does; a later --set of the same path overrides it.
set -euo pipefail
cd "$(dirname "$0")/.."
[ "$#" -ge 3 ] && [ "$3" = "--" ] || { echo "usage: $0 TASK DATA -- MILES_ARGS..." >&2; exit 2; }
py="$(bash scripts/robosuite-env.sh)"
export BIN="${BIN:-$PWD/target/debug}" PY="$py" TASK="$1" DATA="$2"
shift 3
nominal='{"lighting":0,"camera_noise":0,"distractors":0,"shadows":false,"wrench_noise":0,"placement_position_m":0,"placement_yaw_rad":0,"grasp_offset_m":0,"grasp_yaw_rad":0,"distractors_in_view":false}'
args=("$@")
case "${1:-}" in
  start|eval) args=("$1" --set "evaluation.variation=$nominal" --set self_replay.distractors=0 "${@:2}") ;;
esac
module=(); [ -n "${TASK_MODULE:-}" ] && module=(--task-module "$(realpath "$TASK_MODULE")")
mkdir -p "$DATA"
bash scripts/with-service.sh MILES_ROBOT env -C services/robosuite-bridge "$PY" -m miles_bridge --task "$TASK" "${module[@]}" -- \
  bash scripts/with-service.sh MILES_PERCEPTION "$BIN/miles-perception" --models .cache/models -- \
  bash -c 'exec bash scripts/with-service.sh MILES_ADDR "$BIN/miles-orchestrator" \
    --robot "$MILES_ROBOT" --perception "$MILES_PERCEPTION" --data "$DATA" \
    --models .cache/models --trainer "$BIN/miles-trainer" --no-resume -- "$BIN/miles" "$@"' _ "${args[@]}"
