#!/usr/bin/env bash
# Start N actors on this host for a run whose replay and learner live elsewhere.
#
#   bash launch/actor_host.sh --replay tcp://HOST:PORT --learner tcp://HOST:PORT \
#        --config-json PATH [--actors N] [--first-id K] [--run-dir D] [--keys DIR]
#
#   --config-json PATH  a copy of the learner host's <run_dir>/config.json (required): every role
#                       must run the same config; the replay and the learner refuse a mismatch
#                       in the handshake, naming both hashes
#   --actors N          actor processes (default: the number of cores)
#   --first-id K        id of the first actor (default 100: ids name seeds and metrics folders,
#                       keep them apart from the learner host's actors)
#   --run-dir D         where logs/ and actors/actor-K/ go (default runs/actors-<time>)
#   --keys DIR          this host's CURVE keys: a copy of KEYS/NAME made by `lucidzero keys`
#                       on the learner host (server.key, client.key, client.key_secret); needed
#                       when the learner host runs with --keys
#   --insecure          passed to the actors as is (only for a learner host run --insecure)
#
# The learner host must bind reachable addresses (launch/local.sh with LUCIDZERO_HOST set to its
# address or 0.0.0.0, and --keys KEYS/server); the ports are the replay's (5555) and the
# learner's fetch (5557) and announce (5558) ports.
# Remote actors fetch weights over TCP (announce on PUB at the learner port + 1, fetch on the
# learner port). Ctrl-C or SIGTERM stops them all; each waits briefly for its last acks.
set -Eeuo pipefail
set -m

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$ROOT"
say() { echo "[actor-host] $*"; }
die() { echo "[actor-host] ERROR: $*" >&2; exit 2; }

REPLAY="" LEARNER="" CONFIG_JSON="" RUN_DIR=""
SEC_ARGS=()
ACTORS="$(nproc 2>/dev/null || echo 2)"
FIRST_ID=100
while [[ $# -gt 0 ]]; do
  case "$1" in
    --replay) REPLAY="${2:?}"; shift 2 ;;
    --learner) LEARNER="${2:?}"; shift 2 ;;
    --config-json) CONFIG_JSON="${2:?}"; shift 2 ;;
    --actors) ACTORS="${2:?}"; shift 2 ;;
    --first-id) FIRST_ID="${2:?}"; shift 2 ;;
    --run-dir) RUN_DIR="${2:?}"; shift 2 ;;
    --keys) KEYS="${2:?--keys needs a directory}"; shift 2
            [[ -d "$KEYS" ]] || die "--keys $KEYS is not a directory"
            SEC_ARGS+=(--keys "$(cd "$KEYS" && pwd -P)") ;;
    --insecure) SEC_ARGS+=(--insecure); shift ;;
    -h|--help) sed -n '2,23p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
[[ -n "$REPLAY" && -n "$LEARNER" ]] || die "give --replay tcp://HOST:PORT and --learner tcp://HOST:PORT"
[[ -n "$CONFIG_JSON" ]] || die "give --config-json PATH (a copy of the learner host's config.json)"
[[ -f "$CONFIG_JSON" ]] || die "$CONFIG_JSON does not exist"
[[ "$ACTORS" =~ ^[0-9]+$ && "$ACTORS" -ge 1 ]] || die "--actors must be a positive number"

bash "$ROOT/launch/setup.sh"
VPY="$ROOT/.venv/bin/python"
export LP_NUM_THREADS=1 OMP_NUM_THREADS=1 MUJOCO_GL=egl PYTHONUNBUFFERED=1
RUN_DIR="${RUN_DIR:-runs/actors-$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$RUN_DIR/logs"
RUN_DIR="$(cd "$RUN_DIR" && pwd -P)"
CONFIG_JSON="$(cd "$(dirname "$CONFIG_JSON")" && pwd -P)/$(basename "$CONFIG_JSON")"

PIDS=()
STOPPING=0
shutdown() {
  [[ $STOPPING == 1 ]] && return
  STOPPING=1
  trap '' INT TERM
  say "stopping ${#PIDS[@]} actors"
  local pid t
  for pid in "${PIDS[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for pid in "${PIDS[@]}"; do
    for ((t = 0; t < 300; t++)); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -0 "$pid" 2>/dev/null && kill -KILL "$pid" 2>/dev/null
    wait "$pid" 2>/dev/null && rc=0 || rc=$?
    say "actor pid $pid exited ($rc)"
  done
  PIDS=()
}
trap 'shutdown; exit 130' INT TERM
trap 'shutdown' EXIT

for ((i = 0; i < ACTORS; i++)); do
  k=$((FIRST_ID + i))
  "$VPY" -m launch.cli actor --config-json "$CONFIG_JSON" --replay "$REPLAY" --learner "$LEARNER" \
    --id "$k" --run-dir "$RUN_DIR" "${SEC_ARGS[@]}" >>"$RUN_DIR/logs/actor-$k.log" 2>&1 &
  PIDS+=($!)
  say "started actor $k (pid $!), log $RUN_DIR/logs/actor-$k.log"
done
say "replay $REPLAY, learner $LEARNER, config $CONFIG_JSON; Ctrl-C stops them"

while true; do
  alive=0
  for pid in "${PIDS[@]}"; do kill -0 "$pid" 2>/dev/null && alive=$((alive + 1)); done
  if [[ $alive -lt ${#PIDS[@]} ]]; then
    say "an actor exited; see $RUN_DIR/logs/ (stopping the others)"
    shutdown
    trap - EXIT
    exit 1
  fi
  sleep 2 & wait $! || true
done
