#!/usr/bin/env bash
# Start a whole LucidZero run on this host: replay, learner, N actors and the evaluator.
#
#   bash launch/local.sh [--actors N] [--reanalysers N] [--preset P] [--run-dir D] [--steps S]
#                        [--set k=v ...]
#
#   --actors N    self-play processes (default 2; this machine has 2 cores)
#   --reanalysers N  `lucidzero reanalyse` processes: fresh search targets for stored rows
#                 with the newest weights (default 0)
#   --preset P    config preset (default inverted-pendulum)
#   --run-dir D   results (default runs/local-<preset>-<time>); an existing run resumes: its
#                 config.json is reused (flags must agree) and the learner loads its checkpoint
#   --steps S     stop by itself once the learner has made S updates in all
#   --set k=v     config override (repeatable), e.g. --set actor.num_envs=4
#   --no-eval     do not start the evaluator
#   --keys DIR    CURVE keys of this host (`lucidzero keys --out KEYS` makes KEYS/server): every
#                 socket speaks CURVE and takes only clients in DIR/allowed/
#   --insecure    bind a non-loopback LUCIDZERO_HOST without keys (no encryption, no auth)
#
# Ports (environment): LUCIDZERO_REPLAY_PORT (5555), LUCIDZERO_LEARNER_PORT (5557; the weights
# announce PUB binds LUCIDZERO_ANNOUNCE_PORT, default learner port + 1). LUCIDZERO_HOST (127.0.0.1)
# is the address the sockets bind and connect on; use 0.0.0.0 or this host's address to take
# remote actors (launch/actor_host.sh), which then needs --keys (or --insecure).
# Logs: <run_dir>/logs/<role>.log. Ctrl-C (or SIGTERM) stops everything in order: actors and
# evaluator, then the learner (it writes a last checkpoint), then the replay.
set -Eeuo pipefail
set -m  # children get their own process groups: a terminal's Ctrl-C reaches only this script

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$ROOT"
say() { echo "[local] $*"; }
die() { echo "[local] ERROR: $*" >&2; exit 2; }

ACTORS=2
REANALYSERS=0
PRESET=inverted-pendulum
RUN_DIR=""
STEPS=0
EVAL=1
SETS=()
SEC_ARGS=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --actors) ACTORS="${2:?--actors needs a number}"; shift 2 ;;
    --preset) PRESET="${2:?--preset needs a name}"; shift 2 ;;
    --run-dir) RUN_DIR="${2:?--run-dir needs a path}"; shift 2 ;;
    --steps) STEPS="${2:?--steps needs a number}"; shift 2 ;;
    --set) SETS+=("${2:?--set needs section.field=value}"); shift 2 ;;
    --no-eval) EVAL=0; shift ;;
    --keys) KEYS="${2:?--keys needs a directory}"; shift 2
            [[ -d "$KEYS" ]] || die "--keys $KEYS is not a directory"
            SEC_ARGS+=(--keys "$(cd "$KEYS" && pwd -P)") ;;
    --insecure) SEC_ARGS+=(--insecure); shift ;;
    --reanalysers) REANALYSERS="${2:?--reanalysers needs a number}"; shift 2 ;;
    -h|--help) sed -n '2,25p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
[[ "$ACTORS" =~ ^[0-9]+$ ]] || die "--actors must be a number, got $ACTORS"
[[ "$REANALYSERS" =~ ^[0-9]+$ ]] || die "--reanalysers must be a number, got $REANALYSERS"
[[ "$STEPS" =~ ^[0-9]+$ ]] || die "--steps must be a number, got $STEPS"

bash "$ROOT/launch/setup.sh"
VPY="$ROOT/.venv/bin/python"
export LP_NUM_THREADS=1 OMP_NUM_THREADS=1 MUJOCO_GL=egl PYTHONUNBUFFERED=1

HOST="${LUCIDZERO_HOST:-127.0.0.1}"
CONNECT_HOST="$HOST"; [[ "$HOST" == "0.0.0.0" ]] && CONNECT_HOST=127.0.0.1
REPLAY_PORT="${LUCIDZERO_REPLAY_PORT:-5555}"
LEARNER_PORT="${LUCIDZERO_LEARNER_PORT:-5557}"
ANNOUNCE_PORT="${LUCIDZERO_ANNOUNCE_PORT:-$((LEARNER_PORT + 1))}"
RUN_DIR="${RUN_DIR:-runs/local-$PRESET-$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$RUN_DIR/logs"
RUN_DIR="$(cd "$RUN_DIR" && pwd -P)"
SHM="lucidzero-$$-weights"

# Refuse an unsecured non-loopback bind (or missing key files) before any role starts.
"$VPY" - "$HOST" "$REPLAY_PORT" "$LEARNER_PORT" "$ANNOUNCE_PORT" "${SEC_ARGS[@]}" <<'EOF' || exit 2
import argparse, sys
from shared.security import SecurityConfig, SecurityError, add_security_arguments
p = argparse.ArgumentParser()
p.add_argument("host"); p.add_argument("ports", nargs=3)
add_security_arguments(p)
args = p.parse_args()
sec = SecurityConfig.from_args(args)
try:
    for port in args.ports:
        sec.check_bind(f"tcp://{args.host}:{port}")
    sec.check_client()
except SecurityError as e:
    sys.exit(f"[local] ERROR: {e}")
print(f"[local] sockets on {args.host}: {sec.describe()}")
EOF

# The resolved config, written once: every role reads it, so all run the same config and hash.
"$VPY" - "$RUN_DIR" "$PRESET" "${SETS[@]}" <<'EOF' || die "config refused (see above)"
import json, sys
from pathlib import Path
from shared.config import config_from_dict, load_config
run_dir, preset, sets = Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
cfg = load_config(preset, None, sets)
path = run_dir / "config.json"
if path.exists():
    stored = config_from_dict(json.loads(path.read_text())["config"])
    if stored.config_hash() != cfg.config_hash():
        sys.exit(f"{path} holds config {stored.config_hash()} but --preset/--set give "
                 f"{cfg.config_hash()}: use the same flags or another --run-dir")
    print(f"[local] resuming the run in {run_dir} (config {cfg.config_hash()})")
else:
    cfg.write(run_dir)
    print(f"[local] config {cfg.config_hash()} ({preset}) written to {path}")
EOF
CFG="$RUN_DIR/config.json"
REPLAY="tcp://$CONNECT_HOST:$REPLAY_PORT"
LEARNER="tcp://$CONNECT_HOST:$LEARNER_PORT"

declare -A PIDS=()
start() {  # start NAME ARGS...: one role in the background, its log in logs/NAME.log
  local name="$1"; shift
  "$VPY" -m launch.cli "$@" >>"$RUN_DIR/logs/$name.log" 2>&1 &
  PIDS[$name]=$!
  say "started $name (pid ${PIDS[$name]})"
}

stop_roles() {  # stop_roles TIMEOUT NAME...: SIGTERM, wait up to TIMEOUT s, then SIGKILL
  local timeout="$1"; shift
  local name pid t
  for name in "$@"; do
    pid="${PIDS[$name]:-}"
    [[ -n "$pid" ]] && kill -TERM "$pid" 2>/dev/null || true
  done
  for name in "$@"; do
    pid="${PIDS[$name]:-}"
    [[ -z "$pid" ]] && continue
    for ((t = 0; t < timeout * 10; t++)); do
      kill -0 "$pid" 2>/dev/null || break
      sleep 0.1
    done
    if kill -0 "$pid" 2>/dev/null; then
      say "$name did not stop in ${timeout} s: killing it"
      kill -KILL "$pid" 2>/dev/null || true
    fi
    wait "$pid" 2>/dev/null && rc=0 || rc=$?
    say "$name exited ($rc)"
    unset "PIDS[$name]"
  done
}

STOPPING=0
shutdown() {
  [[ $STOPPING == 1 ]] && return
  STOPPING=1
  trap '' INT TERM
  say "stopping: actors and evaluator, then the learner (last checkpoint), then the replay"
  local others=()
  for name in "${!PIDS[@]}"; do
    [[ "$name" == actor-* || "$name" == evaluator || "$name" == reanalyse-* ]] \
      && others+=("$name")
  done
  [[ ${#others[@]} -gt 0 ]] && stop_roles 30 "${others[@]}"
  [[ -n "${PIDS[learner]:-}" ]] && stop_roles 120 learner
  [[ -n "${PIDS[replay]:-}" ]] && stop_roles 30 replay
  local left  # any role process of this run still there (there should be none)
  left="$(pgrep -P $$ -f "launch.cli" || true)"
  [[ -n "$left" ]] && say "WARNING: processes still running: $left" || say "all stopped"
}
trap 'shutdown; exit 130' INT TERM
trap 'shutdown' EXIT

start replay replay --run-dir "$RUN_DIR" --bind "tcp://$HOST:$REPLAY_PORT" "${SEC_ARGS[@]}"
LEARNER_ARGS=(learner --config-json "$CFG" --replay "$REPLAY" --run-dir "$RUN_DIR"
              --bind "tcp://$HOST:$LEARNER_PORT" --announce-bind "tcp://$HOST:$ANNOUNCE_PORT"
              --weights-shm "$SHM" "${SEC_ARGS[@]}")
[[ "$STEPS" -gt 0 ]] && LEARNER_ARGS+=(--steps "$STEPS")
start learner "${LEARNER_ARGS[@]}"
for ((k = 0; k < ACTORS; k++)); do
  start "actor-$k" actor --config-json "$CFG" --replay "$REPLAY" --learner "$LEARNER" \
    --weights-shm "$SHM" --id "$k" --run-dir "$RUN_DIR" "${SEC_ARGS[@]}"
done
for ((k = 0; k < REANALYSERS; k++)); do
  start "reanalyse-$k" reanalyse --config-json "$CFG" --replay "$REPLAY" --weights-shm "$SHM" \
    --id "$k" --run-dir "$RUN_DIR" "${SEC_ARGS[@]}"
done
[[ $EVAL == 1 ]] && start evaluator evaluator --config-json "$CFG" --weights-shm "$SHM" \
  --run-dir "$RUN_DIR" "${SEC_ARGS[@]}"

say "run directory: $RUN_DIR"
say "logs:    $RUN_DIR/logs/{replay,learner,actor-K,evaluator,reanalyse-K}.log"
say "metrics: $RUN_DIR/metrics.csv (learner), eval.csv, replay_stats.csv, actors/actor-K/metrics.csv"
say "stop with Ctrl-C (the learner writes a last checkpoint)"

status_line() {
  "$VPY" -S - "$RUN_DIR" <<'EOF' 2>/dev/null || true
import csv, json, sys
from pathlib import Path
d = Path(sys.argv[1])
try:
    s = json.loads((d / "status.json").read_text())
except (OSError, ValueError):
    s = {}
ev = "-"
try:
    rows = list(csv.DictReader(open(d / "eval.csv")))
    if rows:
        ev = f"{float(rows[-1]['return_mean']):.1f} (v{rows[-1]['weights_version']})"
except (OSError, ValueError, KeyError):
    pass
print(f"[local] {s.get('phase', 'starting')}: learner step {s.get('learner_step', 0)}, "
      f"weights v{s.get('weights_version', 0)}, env steps {s.get('env_steps', 0):.0f}, "
      f"replay {s.get('replay/transitions', 0):.0f} transitions, "
      f"{s.get('perf/updates_per_s', 0):.1f} upd/s, latest eval return {ev}")
EOF
}

RC=0
last=$SECONDS
while true; do
  for name in "${!PIDS[@]}"; do
    if ! kill -0 "${PIDS[$name]}" 2>/dev/null; then
      wait "${PIDS[$name]}" && rc=0 || rc=$?
      unset "PIDS[$name]"
      if [[ "$name" == learner && $rc == 0 ]]; then
        say "the learner finished (exit 0)"
      else
        say "$name exited ($rc); see $RUN_DIR/logs/$name.log"; RC=1
        tail -n 5 "$RUN_DIR/logs/$name.log" | sed 's/^/    /'
      fi
      break 2
    fi
  done
  if (( SECONDS - last >= 10 )); then
    status_line
    last=$SECONDS
  fi
  sleep 1 & wait $! || true
done
status_line
shutdown
trap - EXIT
exit $RC
