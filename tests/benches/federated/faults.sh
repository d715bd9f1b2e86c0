#!/usr/bin/env bash
# The faults the federated test does not cover (issue 29), on a real run of
# 3 boats and 4 small rounds:
#   - round 2: boat 3's link is cut at its relay (its SuperNode and learner
#     stay up) and restored once round 2 is over: the round completes with
#     the other two when its timeout ends, boat 3's reply, sent when the
#     link is back, is never applied, and boat 3 takes part in round 3;
#   - round 4: the SuperLink itself is killed (SIGKILL) and started again by
#     its supervisor on the same database; the run is started again and
#     resumes after round 3, round 4 applied once.
#
#   tests/benches/federated/faults.sh [WORK]     -> WORK/faults.md
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
WORK="${1:-$repo/target/bench-federated-faults}"
BIN=${BIN:-$repo/target/release}
rm -rf "$WORK" && mkdir -p "$WORK"
WORK="$(cd "$WORK" && pwd)"
venv="$("$repo/trainer/federated/install.sh")"
w="$WORK/run"
mkdir -p "$w"
round() { cat "$w/shore/current-round" 2>/dev/null || echo 0; }
wait_round() { until [ "$(round)" -ge "$1" ]; do sleep 0.2; done; }
FLWR_VENV="$venv" BIN="$BIN" BOATS=3 ROUNDS=4 K=16 EPISODES=1 RECORD_TICKS=200 EVAL_EPISODES=0 \
    ROUND_TIMEOUT_S=30 PORT_BASE=9450 EDGE_ARGS="--set algorithm.batch=32" \
    bash "$repo/trainer/federated/run.sh" "$w" >"$w.out" 2>&1 &
run=$!
wait_round 2
kill -USR1 "$(cat "$w/boat-3/relay.pid")"
echo "$(date -u +%T) round 2: boat 3's link cut" | tee "$WORK/events.txt"
wait_round 3
kill -USR2 "$(cat "$w/boat-3/relay.pid")"
echo "$(date -u +%T) round 3 began: boat 3's link restored" | tee -a "$WORK/events.txt"
wait_round 4
sleep 1
kill -KILL "$(cat "$w/shore/superlink.pid")"
echo "$(date -u +%T) round 4: the SuperLink killed" | tee -a "$WORK/events.txt"
wait "$run"
"$venv/bin/python" - "$w" <<'PY' | tee "$WORK/faults.md"
import json, sys
from pathlib import Path
w = Path(sys.argv[1])
recs = [json.loads(l) for l in (w / "shore" / "rounds.jsonl").read_text().splitlines()]
print("| round | asked | accepted | refused | applied | seconds |")
print("|---|---|---|---|---|---|")
for r in recs:
    acc = ", ".join(sorted(a["boat"] for a in r["accepted"]))
    ref = "; ".join(x["reason"][:60] for x in r["refused"]) or "-"
    print(f"| {r['round']} | {r['asked']} | {acc} | {ref} | {r['applied']} | {r['seconds']:.1f} |")
b3 = sorted(p.name for p in (w / "boat-3" / "exchange").glob("reply-*.json"))
print(f"\nboat 3's learner answered rounds: {b3}")
print("rounds in rounds.jsonl:", [r["round"] for r in recs])
print("resumed:", "resuming after round 3" in (w / "shore" / "run.log").read_text())
PY
