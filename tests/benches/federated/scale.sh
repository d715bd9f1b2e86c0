#!/usr/bin/env bash
# Many boats on this machine (issue 29): BOATS SuperNodes (8), each with its
# learner and relay, ROUNDS small rounds (K updates of a 32-transition
# batch); rounds must complete with every boat. Reports each round's
# seconds and the shore's memory: the peak, sampled every second, of the
# summed resident memory of the SuperLink, its SuperExec and the ServerApp.
#
#   tests/benches/federated/scale.sh [WORK]     -> WORK/scale.md
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
WORK="${1:-$repo/target/bench-federated-scale}"
BOATS=${BOATS:-8}
ROUNDS=${ROUNDS:-3}
K=${K:-16}
BIN=${BIN:-$repo/target/release}
rm -rf "$WORK" && mkdir -p "$WORK"
WORK="$(cd "$WORK" && pwd)"
venv="$("$repo/trainer/federated/install.sh")"

# This run's SuperLink and its descendants (SuperExec, the ServerApp).
descendants() { local c; for c in $(pgrep -P "$1" 2>/dev/null); do echo "$c"; descendants "$c"; done; }
shore_rss() {
    local kb=0 p root
    root="$(cat "$WORK/run/shore/superlink.pid" 2>/dev/null || true)"
    [ -n "$root" ] || { echo 0; return; }
    for p in "$root" $(descendants "$root"); do
        v=$(awk '/VmRSS/ {print $2}' "/proc/$p/status" 2>/dev/null || true)
        kb=$(( kb + ${v:-0} ))
    done
    echo "$kb"
}
( peak=0; while true; do r=$(shore_rss); [ "$r" -gt "$peak" ] && peak=$r && echo "$peak" >"$WORK/peak-kb"; sleep 1; done ) &
sampler=$!
trap 'kill $sampler 2>/dev/null || true' EXIT
FLWR_VENV="$venv" BIN="$BIN" BOATS="$BOATS" ROUNDS="$ROUNDS" K="$K" EPISODES=1 RECORD_TICKS=200 EVAL_EPISODES=0 \
    MIN_TRAIN_NODES="${MIN_TRAIN_NODES:-$BOATS}" PORT_BASE=9500 EDGE_ARGS="--set algorithm.batch=32" \
    bash "$repo/trainer/federated/run.sh" "$WORK/run" >"$WORK/run.out" 2>&1
"$venv/bin/python" - "$WORK" "$(cat "$WORK/peak-kb")" <<'PY' | tee "$WORK/scale.md"
import json, sys
from pathlib import Path
work, peak_kb = Path(sys.argv[1]), int(sys.argv[2])
recs = [json.loads(l) for l in (work / "run" / "shore" / "rounds.jsonl").read_text().splitlines()]
print(f"| round | boats asked | accepted | seconds |")
print("|---|---|---|---|")
for r in recs:
    print(f"| {r['round']} | {r['asked']} | {len(r['accepted'])} | {r['seconds']:.1f} |")
print(f"\nshore peak resident memory (SuperLink + SuperExec + ServerApp): {peak_kb / 1024:.0f} MiB")
PY
