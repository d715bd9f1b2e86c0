#!/usr/bin/env bash
# One federated round trip on one machine (issue 29): a Flower SuperLink
# (the shore) and BOATS SuperNodes on loopback, each boat with its own
# learner (`trainer edge`) and its own logged episodes, a byte-counting
# relay (relay.py) on each boat's link, the ServerApp run for ROUNDS rounds
# by `flwr run`, and everything shut down at the end.
#
#   trainer/federated/run.sh [WORK]
#
# Settings (environment):
#   BOATS (3), ROUNDS (3), K local updates per round (64), COMPRESSION
#   (topk:0.01: none, int8, topk:F), DOWN (the shore's: int8), MU (FedProx's mu, 0), SPLIT (iid: every
#   boat meets every opponent; non-iid: each boat its own opponent),
#   EPISODES logged per boat (8), RECORD_TICKS (each at most; default whole), PRESET (cpu), INIT (checkpoints/default),
#   EDGE_ARGS (more `trainer edge` arguments, e.g. "--set algorithm.batch=32"),
#   EVAL_EPISODES per opponent each round (4), ROUND_TIMEOUT_S (900),
#   KEEP_ROUNDS (rounds of files each boat's exchange directory keeps, 8),
#   BIN (target/release), PORT_BASE (9300), RELAY (the relay script), KEEP (1: leave the processes
#   up until Enter), FLWR_VENV (a venv with the pinned flwr; default: made
#   by install.sh).
# The run's files: WORK/shore (rounds/round-RRRR: global weights,
# checkpoint, evaluation; rounds.jsonl), WORK/boat-N (episodes, state,
# exchange, logs), WORK/relay (byte counts).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
WORK="${1:-$(mktemp -d /tmp/picket-fed.XXXXXX)}"
BOATS=${BOATS:-3}
ROUNDS=${ROUNDS:-3}
K=${K:-64}
COMPRESSION=${COMPRESSION:-topk:0.01}
DOWN=${DOWN:-int8}
MU=${MU:-0}
SPLIT=${SPLIT:-iid}
EPISODES=${EPISODES:-8}
PRESET=${PRESET:-cpu}
INIT=${INIT:-$repo/checkpoints/default}
EDGE_ARGS=${EDGE_ARGS:-}
EVAL_EPISODES=${EVAL_EPISODES:-4}
ROUND_TIMEOUT_S=${ROUND_TIMEOUT_S:-900}
MIN_TRAIN_NODES=${MIN_TRAIN_NODES:-$(( BOATS < 2 ? 1 : 2 ))}
BIN=${BIN:-$repo/target/release}
PORT_BASE=${PORT_BASE:-9300}
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}
export FLWR_TELEMETRY_ENABLED=0

for b in trainer sim-client; do
    [ -x "$BIN/$b" ] || { echo "missing $BIN/$b: cargo build --release -p trainer -p sim-client" >&2; exit 1; }
done
if [ -n "${FLWR_VENV:-}" ]; then venv="$FLWR_VENV"; else venv="$("$here/install.sh")"; fi
export PATH="$venv/bin:$PATH"
mkdir -p "$WORK"
WORK="$(cd "$WORK" && pwd)"
INIT="$(cd "$INIT" && pwd)"
mkdir -p "$WORK/shore" "$WORK/relay" "$WORK/flwr"
echo "== federated run in $WORK: $BOATS boats, $ROUNDS rounds of K=$K, up $COMPRESSION, down $DOWN, mu=$MU, $SPLIT"

pids=()
# Every process this script started and their descendants (the SuperLink
# and SuperNodes start SuperExec processes in sessions of their own).
descendants() { local c; for c in $(pgrep -P "$1" 2>/dev/null); do descendants "$c"; echo "$c"; done; }
cleanup() {
    touch "$WORK/.stopping"
    local all=()
    for p in "${pids[@]}"; do all+=($(descendants "$p") "$p"); done
    for p in "${all[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
    for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
    sleep 0.5
    for p in "${all[@]}"; do kill -KILL "$p" 2>/dev/null || true; done
}
trap cleanup EXIT
trap 'exit 130' INT TERM
retry() {
    local until=$(( $(date +%s) + $1 )); shift
    until "$@" >/dev/null 2>&1; do
        [ "$(date +%s)" -lt "$until" ] || { echo "gave up waiting for: $*" >&2; return 1; }
        sleep 0.2
    done
}

opponents=(straight-charge pack evasive-charge decoy-flank circle-patrol adaptive)
for i in $(seq 1 "$BOATS"); do
    boat="$WORK/boat-$i"
    mkdir -p "$boat/episodes" "$boat/exchange"
    if [ -z "$(ls "$boat/episodes" 2>/dev/null)" ]; then
        if [ "$SPLIT" = non-iid ]; then opp=${opponents[$(( (i - 1) % ${#opponents[@]} ))]}; else opp=all; fi
        "$BIN/sim-client" record --out "$boat/episodes/log-0001.mcap" --episodes "$EPISODES" \
            ${RECORD_TICKS:+--max-ticks "$RECORD_TICKS"} \
            --opponent "$opp" --seed $(( 7000 + 100 * i )) --no-progress >"$boat/record.log" 2>&1
        echo "boat $i: $EPISODES episodes against $opp ($(stat -c %s "$boat/episodes/log-0001.mcap") bytes)"
    fi
    # shellcheck disable=SC2086 # EDGE_ARGS splits on purpose
    "$BIN/trainer" edge --state "$boat/state" --init "$INIT" --preset "$PRESET" \
        --episodes "$boat/episodes" --socket "$boat/edge.sock" --seed "$i" $EDGE_ARGS \
        >>"$boat/edge.log" 2>&1 &
    pids+=($!)
done

# The SuperLink and each SuperNode run under a supervisor that starts them
# again when they die, as systemd's Restart=always does on shore and on a
# boat (deploy/); each one's pid is in its .pid file.
supervise() {
    local pidfile="$1" log="$2"; shift 2
    while true; do
        "$@" >>"$log" 2>&1 &
        echo $! >"$pidfile"
        wait $! || true
        [ -e "$WORK/.stopping" ] && return 0
        echo "$(date -u +%FT%TZ) restarting: $*" >>"$log"
        sleep 1
    done
}
rm -f "$WORK/.stopping"
supervise "$WORK/shore/superlink.pid" "$WORK/shore/superlink.log" \
    flower-superlink --insecure --disable-runtime-dependency-installation \
    --database "$WORK/shore/superlink.db" --port "$PORT_BASE" &
pids+=($!)
retry 60 bash -c "exec 3<>/dev/tcp/127.0.0.1/$PORT_BASE"
for i in $(seq 1 "$BOATS"); do
    boat="$WORK/boat-$i"
    python "${RELAY:-$here/relay.py}" --boat "b$i" --listen "127.0.0.1:$(( PORT_BASE + 10 + i ))" \
        --target "127.0.0.1:$PORT_BASE" --stats "$WORK/relay/b$i.json" >>"$boat/relay.log" 2>&1 &
    pids+=($!)
    echo "$!" >"$boat/relay.pid"
done
for i in $(seq 1 "$BOATS"); do retry 60 test -S "$WORK/boat-$i/edge.sock"; done
for i in $(seq 1 "$BOATS"); do
    boat="$WORK/boat-$i"
    retry 30 bash -c "exec 3<>/dev/tcp/127.0.0.1/$(( PORT_BASE + 10 + i ))"
    supervise "$boat/supernode.pid" "$boat/supernode.log" \
        flower-supernode --insecure --superlink "127.0.0.1:$(( PORT_BASE + 10 + i ))" \
        --port $(( PORT_BASE + 30 + i )) \
        --node-config "boat=\"b$i\" socket=\"$boat/edge.sock\" exchange=\"$boat/exchange\" keep-rounds=${KEEP_ROUNDS:-8}" &
    pids+=($!)
done

export FLWR_HOME="$WORK/flwr"
cat >"$FLWR_HOME/config.toml" <<TOML
[superlink]
default = "shore"

[superlink.shore]
address = "127.0.0.1:$PORT_BASE"
insecure = true
TOML
run_config="work-dir=\"$WORK/shore\" init=\"$INIT\" trainer=\"$BIN/trainer\" picket-service=\"$BIN/picket-service\"
num-rounds=$ROUNDS local-updates=$K compression=\"$COMPRESSION\" down-compression=\"$DOWN\" proximal-mu=$MU boats=$BOATS
min-train-nodes=$MIN_TRAIN_NODES eval-episodes=$EVAL_EPISODES round-timeout-s=$ROUND_TIMEOUT_S
relay-dir=\"$WORK/relay\" ${PUSH_ADMIN:+push-admin=\"$PUSH_ADMIN\"}"
# A run that ended before its last round (its ServerApp or the SuperLink
# died) is started again, and resumes after the newest round on disk.
last_round="$WORK/shore/rounds/round-$(printf %04d "$ROUNDS")/round.json"
for attempt in 1 2 3 4 5; do
    echo "== flwr run, attempt $attempt ($(flwr --version 2>/dev/null | head -1))"
    flwr run "$here" shore --stream --run-config "$(echo $run_config)" 2>&1 | tee -a "$WORK/shore/run.log" \
        | grep --line-buffered -E "picket-fed:|ERROR|Traceback" || true
    [ -f "$last_round" ] && break
    sleep 2
    retry 60 bash -c "exec 3<>/dev/tcp/127.0.0.1/$PORT_BASE"
done
done_rounds=$(grep -c . "$WORK/shore/rounds.jsonl" 2>/dev/null || echo 0)
echo "== $done_rounds rounds in $WORK/shore/rounds.jsonl"
if [ "${KEEP:-0}" = 1 ]; then read -r -p "processes up; Enter to stop them " _; fi
[ -f "$last_round" ] || { echo "the run did not reach round $ROUNDS" >&2; exit 1; }
