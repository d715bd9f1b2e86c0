#!/usr/bin/env bash
# Bytes on the wire per boat per round (issue 29), measured by the relays:
# 2 boats, 3 rounds of a small round (K local updates of a 32-transition
# batch; the bytes do not depend on the batch), for each encoding of the
# boats' updates (UP) and of the shore's change (DOWN). Round 1 sends every
# boat the whole weights; rounds 2 and 3 the change. Beside it, the bytes
# `trainer upload` (picket.trainer.v1 UploadEpisodes) sends for 10 logged
# episodes, through the same relay.
#
#   tests/benches/federated/bytes.sh [WORK]     -> WORK/bytes.json, WORK/bytes.md
# Settings: UPS ("none int8 topk:0.1 topk:0.01"), DOWNS ("none int8
# topk:0.01"), K (16), BIN (target/release).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
WORK="${1:-$repo/target/bench-federated-bytes}"
UPS=${UPS:-none int8 topk:0.1 topk:0.01}
DOWNS=${DOWNS:-none int8 topk:0.01}
K=${K:-16}
BIN=${BIN:-$repo/target/release}
mkdir -p "$WORK"
WORK="$(cd "$WORK" && pwd)"
venv="$("$repo/trainer/federated/install.sh")"

# UploadEpisodes of 10 episodes through a relay to a real trainer serve.
up="$WORK/upload"
if [ ! -f "$up/relay.json" ]; then
    rm -rf "$up" && mkdir -p "$up"
    "$BIN/sim-client" record --controller scripted-tuned --out "$up/ep10.mcap" --episodes 10 --opponent all \
        --seed 99 --no-progress >/dev/null
    "$BIN/trainer" serve --out "$up/out" --episodes-dir "$up/eps" --listen 127.0.0.1:9891 --rollouts logged-only \
        --warmup-episodes 0 --pretrain-updates 0 --dagger-rounds 0 --eval-episodes 0 >"$up/serve.log" 2>&1 &
    serve=$!
    "$venv/bin/python" "$repo/trainer/federated/relay.py" --boat upload --listen 127.0.0.1:9892 \
        --target 127.0.0.1:9891 --stats "$up/relay.json" >"$up/relay.log" 2>&1 &
    relay=$!
    for p in 9891 9892; do
        for _ in $(seq 1 100); do bash -c "exec 3<>/dev/tcp/127.0.0.1/$p" 2>/dev/null && break; sleep 0.1; done
    done
    "$BIN/trainer" upload --server http://127.0.0.1:9892 "$up/ep10.mcap" | tee "$up/upload.txt"
    sleep 0.5
    kill "$relay" "$serve"; wait "$relay" "$serve" 2>/dev/null || true
fi

port=9900
for u in $UPS; do
    for d in $DOWNS; do
        w="$WORK/up-${u/:/-}-down-${d/:/-}"
        [ -f "$w/shore/rounds.jsonl" ] && [ "$(grep -c . "$w/shore/rounds.jsonl")" = 3 ] && continue
        rm -rf "$w"
        FLWR_VENV="$venv" BIN="$BIN" BOATS=2 ROUNDS=3 K="$K" EPISODES=1 RECORD_TICKS=200 EVAL_EPISODES=0 \
            COMPRESSION="$u" DOWN="$d" PORT_BASE="$port" EDGE_ARGS="--set algorithm.batch=32" \
            bash "$repo/trainer/federated/run.sh" "$w" >"$w.out" 2>&1
        port=$(( port + 50 ))
        echo "up $u, down $d: done"
    done
done

"$venv/bin/python" - "$WORK" <<'PY'
import json, sys
from pathlib import Path
work = Path(sys.argv[1])
up = json.loads((work / "upload" / "relay.json").read_text())
text = (work / "upload" / "upload.txt").read_text()
transitions = int(text.split(" transitions")[0].split()[-1])
per_transition = (up["up"] + up["down"]) / transitions
rows = []
for d in sorted(work.glob("up-*-down-*")):
    if not d.is_dir():
        continue
    recs = [json.loads(l) for l in (d / "shore" / "rounds.jsonl").read_text().splitlines()]
    def per_boat(r):
        w = r["wire_bytes"].values()
        return sum(x["up"] for x in w) / len(w), sum(x["down"] for x in w) / len(w)
    first, later = per_boat(recs[0]), [per_boat(r) for r in recs[1:]]
    steady = (sum(x[0] for x in later) / len(later), sum(x[1] for x in later) / len(later))
    rows.append({"up": recs[0]["compression"], "down": recs[0]["down_compression"],
                 "first_round": {"up": first[0], "down": first[1]},
                 "later_rounds": {"up": steady[0], "down": steady[1]},
                 "update_payload": recs[1]["accepted"][0]["payload_bytes"],
                 "change_payload": recs[1]["sent"][0]["payload_bytes"],
                 "transitions_equivalent": (steady[0] + steady[1]) / per_transition})
out = {"upload": {"episodes": 10, "transitions": transitions, "up": up["up"], "down": up["down"],
                  "bytes_per_transition": per_transition}, "rounds": rows}
(work / "bytes.json").write_text(json.dumps(out, indent=2))
lines = [f"UploadEpisodes of 10 episodes ({transitions} transitions): {up['up']:,} B up, {up['down']:,} B down, "
         f"{per_transition:,.0f} B per transition.", "",
         "| up | down | round 1 up + down (KB) | later rounds up + down (KB) | update payload (B) | change payload (B) | a later round = UploadEpisodes of |",
         "|---|---|---|---|---|---|---|"]
for r in rows:
    f, l = r["first_round"], r["later_rounds"]
    lines.append(f"| {r['up']} | {r['down']} | {f['up']/1e3:,.1f} + {f['down']/1e3:,.1f} | {l['up']/1e3:,.1f} + {l['down']/1e3:,.1f} "
                 f"| {r['update_payload']:,} | {r['change_payload']:,} | {r['transitions_equivalent']:,.0f} transitions |")
(work / "bytes.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
