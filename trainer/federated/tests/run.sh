#!/usr/bin/env bash
# The federated test (tests/run.sh calls it): the shore's codec unit tests,
# then a real Flower SuperLink with 3 SuperNodes, each boat its own
# `trainer edge` and a byte-counting relay, a tiny round (4 updates of a
# 32-transition batch) for 4 rounds, with faults:
#   - round 2: boat 3's SuperNode is killed (SIGKILL); the round completes
#     with the other two (min-train-nodes 2) when its timeout (45 s, room
#     for a loaded machine) ends, and the
#     SuperNode, started again by its supervisor, takes part in round 3;
#   - round 4: the ServerApp is killed; the run is started again and
#     resumes after round 3, round 4 applied once.
# check.py then checks each round's global weights against the boats' own
# update files (the example-weighted mean, decoded), the broadcast against
# its encoding, and the relays' byte counts against what was sent.
#
#   trainer/federated/tests/run.sh [BIN]     (default target/debug)
#
# Skips, saying why, only when python3 is absent.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
fed="$(cd "$here/.." && pwd)"
repo="$(cd "$fed/../.." && pwd)"
BIN="${1:-$repo/target/debug}"
BIN="$(cd "$BIN" && pwd)"
if ! command -v python3 >/dev/null 2>&1; then
    echo "federated: skipped: python3 is not installed, so Flower cannot run"
    exit 0
fi
venv="$("$fed/install.sh")"
(cd "$fed" && "$venv/bin/python" -m unittest tests/test_codec.py tests/test_client.py)

work="$(mktemp -d "${TMPDIR:-/tmp}/picket-fed-test.XXXXXX")"
run_pid=""
cleanup() {
    if [ -n "$run_pid" ] && kill -0 "$run_pid" 2>/dev/null; then
        kill -TERM "$run_pid" 2>/dev/null || true
        wait "$run_pid" 2>/dev/null || true
    fi
    if [ "${KEEP_WORK:-0}" = 1 ]; then echo "federated: files kept in $work"; else rm -rf "$work"; fi
}
trap cleanup EXIT

# Waits (at most $1 s) until the shore is in round $2 or later.
wait_round() {
    local until=$(( $(date +%s) + $1 ))
    until [ "$(cat "$work/shore/current-round" 2>/dev/null || echo 0)" -ge "$2" ]; do
        kill -0 "$run_pid" 2>/dev/null || { echo "federated: the run ended before round $2" >&2; cat "$work/run.out" >&2; exit 1; }
        [ "$(date +%s)" -lt "$until" ] || { echo "federated: round $2 did not start in $1 s" >&2; cat "$work/run.out" >&2; exit 1; }
        sleep 0.2
    done
}

FLWR_VENV="$venv" BIN="$BIN" BOATS=3 ROUNDS=4 K=4 EPISODES=1 RECORD_TICKS=120 EVAL_EPISODES=0 \
    COMPRESSION=topk:0.05 DOWN=int8 ROUND_TIMEOUT_S=45 PORT_BASE=${PORT_BASE:-9340} \
    EDGE_ARGS="--set algorithm.batch=32 --set data.pretrain_updates=6" \
    bash "$fed/run.sh" "$work" >"$work/run.out" 2>&1 &
run_pid=$!

wait_round 600 2
kill -KILL "$(cat "$work/boat-3/supernode.pid")"
echo "federated: round 2: killed boat 3's SuperNode"
wait_round 300 4
# This run's ServerApp: a descendant of its SuperLink (through SuperExec).
descendants() { local c; for c in $(pgrep -P "$1" 2>/dev/null); do echo "$c"; descendants "$c"; done; }
serverapp=""
for _ in $(seq 1 50); do
    for p in $(descendants "$(cat "$work/shore/superlink.pid")"); do
        if tr '\0' ' ' <"/proc/$p/cmdline" 2>/dev/null | grep -q flwr-serverapp; then serverapp=$p; break; fi
    done
    [ -n "$serverapp" ] && break
    sleep 0.1
done
[ -n "$serverapp" ] || { echo "federated: no ServerApp process to kill" >&2; exit 1; }
kill -KILL "$serverapp"
echo "federated: round 4: killed the ServerApp (pid $serverapp)"
rc=0
wait "$run_pid" || rc=$?
run_pid=""
cat "$work/run.out"
[ "$rc" = 0 ] || { echo "federated: run.sh failed ($rc)" >&2; exit 1; }
"$venv/bin/python" "$here/check.py" "$work"
echo "federated: all checks passed"
