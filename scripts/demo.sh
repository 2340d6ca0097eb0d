#!/usr/bin/env bash
# `make demo`: oasis-serve (with the Rerun web viewer) and the mock robot together on this machine, on loopback.
#
# Settings (environment):
#   OASIS_DEMO_PORT      oasis-serve's port (default 8000; 0 picks a free one)
#   OASIS_DEMO_EPISODES  mock episodes to run (default 3)
#   OASIS_DEMO_MAX_STEPS control ticks per episode at most (default: the mock's episode length, 15 s)
#   OASIS_DEMO_RERUN     serve (default: the web viewer) or off
#   OASIS_DEMO_RERUN_PORT, OASIS_DEMO_RERUN_WEB_PORT   Rerun's gRPC and web viewer ports (default 9876 and 9090)
#   OASIS_DEMO_CKPT      checkpoint to serve (default: the bundled one, else a random tiny one made once)
#   OASIS_DEMO_DIR       scratch directory for the server log and the random checkpoint (default .demo)
#   OASIS_DEMO_READY_S   seconds to wait for the server to be ready (default 180: torch loads slowly on small CPUs)
#   VENV                 the virtual environment (default .venv; `make demo` builds it)
# Rerun is served by oasis-serve (its gRPC server on loopback); the robot logs into it with --rerun connect.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
PY=$VENV/bin/python
PORT=${OASIS_DEMO_PORT:-8000}
EPISODES=${OASIS_DEMO_EPISODES:-3}
MAX_STEPS=${OASIS_DEMO_MAX_STEPS:-}
RERUN=${OASIS_DEMO_RERUN:-serve}
DEMO_DIR=${OASIS_DEMO_DIR:-.demo}
READY_S=${OASIS_DEMO_READY_S:-180}
RERUN_PORT=${OASIS_DEMO_RERUN_PORT:-9876}
RERUN_WEB_PORT=${OASIS_DEMO_RERUN_WEB_PORT:-9090}
BUNDLED=oasis_server/assets/oasis-tiny-mock.safetensors
STOP_S=20  # oasis-serve finishes its sessions and flushes Rerun on SIGTERM; past this it is killed

if [[ $RERUN != serve && $RERUN != off ]]; then
  echo "demo: OASIS_DEMO_RERUN must be 'serve' or 'off', got '$RERUN'" >&2
  exit 2
fi
if [[ ! -x $VENV/bin/oasis-serve ]]; then
  echo "demo: $VENV/bin/oasis-serve is missing: run 'make demo' (it builds $VENV) or set VENV" >&2
  exit 2
fi
mkdir -p "$DEMO_DIR"
SERVER_LOG=$DEMO_DIR/server.log
export CI=1  # Rerun's documented switch for telemetry off

# Stop what was started (the robot first, so it holds and disconnects while the server still answers) on any
# exit: the end, an error, Ctrl-C or SIGTERM. Each gets SIGTERM, then SIGKILL after STOP_S seconds.
server_pid=
robot_pid=
stop_process() {
  local pid=$1 name=$2 tenths
  [[ -n $pid ]] || return 0
  if kill -0 "$pid" 2>/dev/null; then
    echo "demo: stopping $name (pid $pid)" >&2
    kill -TERM "$pid" 2>/dev/null || true
    for ((tenths = 0; tenths < STOP_S * 10; tenths++)); do
      kill -0 "$pid" 2>/dev/null || break
      sleep 0.1
    done
    if kill -0 "$pid" 2>/dev/null; then
      echo "demo: $name ignored SIGTERM for ${STOP_S} s; killing it" >&2
      kill -KILL "$pid" 2>/dev/null || true
    fi
  fi
  wait "$pid" 2>/dev/null || true
}
cleanup() {
  local status=$?
  trap '' INT TERM  # a second Ctrl-C must not cut the clean-up short and leave the server running
  stop_process "$robot_pid" oasis-robot
  stop_process "$server_pid" oasis-serve
  exit "$status"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

untrained=
if [[ -n ${OASIS_DEMO_CKPT:-} ]]; then
  ckpt=$OASIS_DEMO_CKPT
elif [[ -f $BUNDLED ]]; then
  ckpt=$BUNDLED
else
  ckpt=$DEMO_DIR/tiny.safetensors
  untrained=1
  if [[ ! -f $ckpt ]]; then
    echo "demo: $BUNDLED is not here; writing a random-weight tiny checkpoint to $ckpt (once)" >&2
    "$VENV/bin/oasis-ckpt" init --config configs/model/oasis-tiny.yaml --out "$ckpt"
  fi
fi
if [[ -n $untrained ]]; then
  cat >&2 <<EOF

  NOTE: the policy is UNTRAINED (random weights, $ckpt): the arm wanders and no episode succeeds.
  The demo still shows the whole pipeline: streaming, chunk execution, safety holds and the Rerun view.

EOF
fi

# One torch thread: the tiny model gains nothing from more, and the robot loop needs the other core.
serve_args=(--ckpt "$ckpt" --host 127.0.0.1 --port "$PORT" --rerun "$RERUN" --threads 1)
[[ $RERUN != serve ]] || serve_args+=(--rerun-port "$RERUN_PORT" --rerun-web-port "$RERUN_WEB_PORT")
echo "demo: starting oasis-serve ${serve_args[*]} (log: $SERVER_LOG)" >&2
: >"$SERVER_LOG"  # there before the loop below reads it: the background server opens it only once forked
"$VENV/bin/oasis-serve" "${serve_args[@]}" >>"$SERVER_LOG" 2>&1 </dev/null &
server_pid=$!

server_failed() {
  echo "demo: $1; the end of $SERVER_LOG:" >&2
  tail -n 20 "$SERVER_LOG" >&2
  exit 1
}
is_ready() {
  "$PY" -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=2)' "$1" 2>/dev/null
}

# The listening line names the port (PORT may be 0); /readyz turns 200 once the model is loaded and warm.
deadline=$((SECONDS + READY_S))
port=
until [[ -n $port ]] && is_ready "http://127.0.0.1:$port/readyz"; do
  kill -0 "$server_pid" 2>/dev/null || server_failed "oasis-serve exited before it was ready"
  ((SECONDS < deadline)) || server_failed "oasis-serve was not ready within ${READY_S} s (OASIS_DEMO_READY_S)"
  if [[ -z $port ]]; then
    port=$(sed -n 's|.*listening on http://127\.0\.0\.1:\([0-9]*\).*|\1|p;T;q' "$SERVER_LOG")
  fi
  sleep 0.5
done
server_url=ws://127.0.0.1:$port
model=$(sed -n 's|.* model \([^ ]*\) (\([0-9]*\) params.*|\1, \2 parameters|p;T;q' "$SERVER_LOG")
echo "demo: oasis-serve is ready at $server_url (model $model)" >&2

robot_args=(run --robot mock --server "$server_url" --episodes "$EPISODES")
[[ -z $MAX_STEPS ]] || robot_args+=(--max-steps "$MAX_STEPS")
if [[ $RERUN == serve ]]; then
  viewer_url=$(sed -n 's|^Rerun viewer: \(http[^ ]*\).*|\1|p;T;q' "$SERVER_LOG")
  [[ -n $viewer_url ]] || server_failed "oasis-serve printed no Rerun viewer URL"
  # The viewer URL carries the gRPC URL the robot logs to: join the server's recording through it.
  grpc_url=$("$PY" -c 'import sys, urllib.parse as p; print(p.parse_qs(p.urlsplit(sys.argv[1]).query)["url"][0])' \
    "$viewer_url")
  robot_args+=(--rerun connect "$grpc_url")
  cat >&2 <<EOF

  ==============================================================================================================
    Rerun web viewer:  $viewer_url
    $(sed -n 's|^ *(\(from another machine.*\))$|\1|p;T;q' "$SERVER_LOG")
  ==============================================================================================================

EOF
fi

echo "demo: oasis-robot ${robot_args[*]}" >&2
# In the background so that a signal to this script is handled at once (bash defers traps until a foreground
# child exits); the robot treats SIGTERM like Ctrl-C: it holds the arm and disconnects.
"$VENV/bin/oasis-robot" "${robot_args[@]}" &
robot_pid=$!
robot_status=0
wait "$robot_pid" || robot_status=$?
robot_pid=
if ((robot_status != 0)); then
  echo "demo: oasis-robot exited with status $robot_status (server log: $SERVER_LOG)" >&2
  exit "$robot_status"
fi
[[ -z $untrained ]] || echo "demo: (that was an untrained policy: see the note at the top)" >&2

# The viewer lives in oasis-serve: keep it up for a person at a terminal to look around the recording.
if [[ $RERUN == serve && -t 0 ]]; then
  read -r -p "demo: episodes done; the viewer stays up at $viewer_url. Press Enter (or Ctrl-C) to stop. " || true
fi
