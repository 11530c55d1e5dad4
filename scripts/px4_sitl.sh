#!/usr/bin/env bash
# Fly kfrl against a real PX4 SITL (SIH), N times, with ground truth from PX4's own position.
#
#   PX4_DIR=~/PX4-Autopilot scripts/px4_sitl.sh --flights 10 [--out runs/px4_sitl] [--seed 0]
#                                 [--course NAME|FILE] [--model PATH]
#
# --course (default thesis: the bundled v1 course) and --model are what `make demo COURSE=`
# takes: a course needing v2 geometry (slalom, loop) flies policy_v2.onnx unless --model says
# otherwise; the renderer, the daemon's flight.toml and the ground truth all get the course.
#
# PX4_DIR is a PX4 checkout already built with PX4's own `make px4_sitl_sih` (this script never
# builds PX4). Per flight, in a fresh directory under --out:
#   1. PX4 SIH headless (`bin/px4 -d -w <fresh dir>`: fresh parameters), waits for
#      "Ready for takeoff!" (pre-arm checks pass ~5 s after start);
#   2. scripts/px4_ground_truth.py record: owns PX4's GCS port 14550, keeps LOCAL_POSITION_NED
#      with its arrival time on the host monotonic clock, forwards every datagram to the renderer;
#   3. `kfrl-onboard params apply --yes` sets firmware_params/kfrl.params (exit 1 = a rejection);
#   4. `kfrl-sitl --camera-only` renders the gates (seed = --seed + flight number) from that pose;
#   5. `kfrl-onboard` flies (udpin://127.0.0.1:14540, PX4's API link), log in <run>/flight;
#   6. everything is stopped (TERM, wait, KILL) and the ground truth is computed: per gate, pass
#      or miss with the miss distance, and PX4's yaw against the daemon's yaw setpoint.
# Prints a per-flight table and a summary at the end (also written to <out>/table.md).
# Exit 0 when every flight ran (whatever the gates), 1 when a step failed, 2 on bad arguments.
# Everything listens on 127.0.0.1; PX4 itself uses 14540/14550 (remote) and 14580/18570 (local).
set -euo pipefail

usage() {
  sed -n '2,25s/^# \{0,1\}//p' "$0"
  exit 2
}

FLIGHTS=1 OUT=runs/px4_sitl SEED=0 COURSE=thesis MODEL=
while [[ $# -gt 0 ]]; do
  case $1 in
    --flights) FLIGHTS=${2:?--flights needs a number}; shift 2 ;;
    --out) OUT=${2:?--out needs a directory}; shift 2 ;;
    --seed) SEED=${2:?--seed needs a number}; shift 2 ;;
    --course) COURSE=${2:?--course needs a name or a file}; shift 2 ;;
    --model) MODEL=${2:?--model needs a path}; shift 2 ;;
    -h | --help) usage ;;
    *) echo "px4_sitl.sh: unknown argument: $1" >&2; usage ;;
  esac
done
[[ $FLIGHTS =~ ^[1-9][0-9]*$ ]] || { echo "px4_sitl.sh: --flights must be a positive integer" >&2; exit 2; }
[[ $SEED =~ ^[0-9]+$ ]] || { echo "px4_sitl.sh: --seed must be a non-negative integer" >&2; exit 2; }
: "${PX4_DIR:?set PX4_DIR to a PX4 checkout built with: make px4_sitl_sih}"
REPO=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-python3}
GT=("$PY" "$REPO/scripts/px4_ground_truth.py")
# The course file ("" = the bundled thesis course) and the model; checked by the daemon's own
# --check rules, so a bad value or a v1 model on a v2 course stops here (exit 2).
MODEL_ARGS=() COURSE_ARGS=()
[[ -z $MODEL ]] || MODEL_ARGS=(--model "$MODEL")
PICKED=$("${GT[@]}" course --course "$COURSE" "${MODEL_ARGS[@]}") || exit 2
{ read -r COURSE_FILE; read -r MODEL_PATH; } <<<"$PICKED"
[[ -z $COURSE_FILE ]] || COURSE_ARGS=(--course "$COURSE_FILE")
PX4_DIR=$(cd "$PX4_DIR" && pwd)
BUILD=$PX4_DIR/build/px4_sitl_sih
[[ -x $BUILD/bin/px4 && -d $BUILD/etc ]] || {
  echo "px4_sitl.sh: no $BUILD/bin/px4: build it first (cd $PX4_DIR && make px4_sitl_sih)" >&2
  exit 2
}

mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
READY_S=${PX4_READY_S:-60}
FLIGHT_S=${KFRL_FLIGHT_S:-240}

PIDS=()
stop_pid() { # TERM, wait up to 10 s, then KILL; only our own children
  local pid=$1
  kill -0 "$pid" 2>/dev/null || { wait "$pid" 2>/dev/null || true; return 0; }
  kill -TERM "$pid" 2>/dev/null || true
  for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
  kill -KILL "$pid" 2>/dev/null || true
  wait "$pid" 2>/dev/null || true
}
stop_all() {
  local i
  for ((i = ${#PIDS[@]} - 1; i >= 0; i--)); do stop_pid "${PIDS[i]}"; done
  PIDS=()
}
trap stop_all EXIT
trap 'exit 130' INT TERM

wait_for() { # wait_for SECONDS FILE PATTERN PID: PATTERN in FILE, while PID lives
  local deadline=$((SECONDS + $1))
  while ((SECONDS < deadline)); do
    grep -q -- "$3" "$2" 2>/dev/null && return 0
    kill -0 "$4" 2>/dev/null || return 1
    sleep 0.2
  done
  return 1
}

free_port() { "$PY" -c 'import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

fly_once() { # fly_once N: one flight in $OUT/flight_NN; sets DAEMON_EXIT
  local n=$1 seed=$((SEED + $1)) run
  run=$OUT/$(printf 'flight_%02d' "$n")
  rm -rf "$run"
  mkdir -p "$run/px4"
  "${GT[@]}" ports-free 14540 14550 14580 18570 || return 1
  local fwd cam
  fwd=$(free_port) cam=$(free_port)
  "${GT[@]}" config --out "$run/flight.toml" --camera-port "$cam" --log-dir "$run/flight" \
    ${COURSE_FILE:+--course-file "$COURSE_FILE"} --model "$MODEL_PATH" || return 1

  "${GT[@]}" record --port 14550 --forward "127.0.0.1:$fwd" --out "$run/trajectory.csv" \
    >"$run/record.log" 2>&1 &
  PIDS+=($!)
  (cd "$run/px4" && PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim \
    exec "$BUILD/bin/px4" -d -w "$run/px4" "$BUILD/etc") >"$run/px4.log" 2>&1 &
  local px4=$!
  PIDS+=($px4)
  wait_for "$READY_S" "$run/px4.log" "Ready for takeoff" "$px4" || {
    echo "flight $n: PX4 not ready within ${READY_S}s (see $run/px4.log)" >&2
    return 1
  }

  (cd "$REPO" && "$PY" -m onboard.cli params apply --config "$run/flight.toml" --yes) \
    >"$run/params.log" 2>&1 || {
    echo "flight $n: params apply failed (see $run/params.log)" >&2
    return 1
  }

  (cd "$REPO" && exec "$PY" -m sitl.cli --camera-only --listen "udpin:127.0.0.1:$fwd" \
    --camera frames --camera-port "$cam" --seed "$seed" "${COURSE_ARGS[@]}" --ready-file "$run/camera_ready.json") \
    >"$run/camera.log" 2>&1 &
  local camera=$!
  PIDS+=($camera)
  wait_for 20 "$run/camera_ready.json" "t0_monotonic_s" "$camera" || {
    echo "flight $n: the renderer did not start (see $run/camera.log)" >&2
    return 1
  }

  # In the background and waited for: a TERM/INT to this script runs its trap at once (bash
  # defers traps while a foreground child runs), and stop_all TERMs the daemon (-> Hold).
  (cd "$REPO" && exec timeout -s INT -k 10 "$FLIGHT_S" \
    "$PY" -m onboard.cli --config "$run/flight.toml" --log-dir "$run/flight") \
    >"$run/daemon.log" 2>&1 &
  local daemon=$!
  PIDS+=($daemon)
  DAEMON_EXIT=0
  wait "$daemon" || DAEMON_EXIT=$?
  sleep 1 # the last LOCAL_POSITION_NED samples past the last gate
  stop_all
  "${GT[@]}" analyse --trajectory "$run/trajectory.csv" --camera-ready "$run/camera_ready.json" \
    --seed "$seed" "${COURSE_ARGS[@]}" --daemon-exit "$DAEMON_EXIT" --flight-log "$run/flight" \
    --out "$run/ground_truth.json"
}

echo "course ${COURSE_FILE:-thesis (bundled default)}, model $MODEL_PATH"
RESULTS=()
for ((n = 1; n <= FLIGHTS; n++)); do
  printf 'flight %d/%d (seed %d): ' "$n" "$FLIGHTS" "$((SEED + n))"
  fly_once "$n" || { stop_all; exit 1; }
  echo "  daemon exit $DAEMON_EXIT: $(tail -n 1 "$OUT/$(printf 'flight_%02d' "$n")/daemon.log")"
  RESULTS+=("$OUT/$(printf 'flight_%02d' "$n")/ground_truth.json")
done
"${GT[@]}" table "${RESULTS[@]}" | tee "$OUT/table.md"
