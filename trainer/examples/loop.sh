#!/usr/bin/env bash
# The whole learning loop on one machine (issue 5, item 3):
#   1. a policy service serves an untrained checkpoint of the trainer's
#      architecture, with its admin API behind a bearer token;
#   2. `sim-client eval` measures it (the "before" version and metrics);
#   3. `sim-client record` writes episodes of the scripted escort to MCAP;
#   4. `trainer serve` starts with an empty episode directory, the file is
#      uploaded over its API (`trainer upload`), the trainer learns from it
#      (cloning pretraining, then one actor-critic cycle on the logged
#      data), evaluates, writes a checkpoint and pushes it into the service;
#   5. `sim-client eval` again: the version the service answers with has
#      changed, and the metrics are the new weights'. The trainer's
#      checkpoint has another doctrine than the untrained one (versions are
#      pinned per episode, so that needs no restart); the script fails when
#      the push did not land or the new episodes are not on the new version.
#
# Usage: trainer/examples/loop.sh [WORKDIR]
# Settings (environment): RECORD_EPISODES (16), EVAL_EPISODES per opponent
# (8), OPPONENTS (straight-charge,pack), PRETRAIN (300), UPDATES (100),
# BIN (target/release), PORT_BASE (50150). Build the binaries first:
#   cargo build --release -p trainer -p service -p sim-client
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/../.." && pwd)
BIN=${BIN:-$ROOT/target/release}
WORK=${1:-$(mktemp -d /tmp/picket-loop.XXXXXX)}
RECORD_EPISODES=${RECORD_EPISODES:-16}
EVAL_EPISODES=${EVAL_EPISODES:-8}
OPPONENTS=${OPPONENTS:-straight-charge,pack}
PRETRAIN=${PRETRAIN:-300}
UPDATES=${UPDATES:-100}
PORT_BASE=${PORT_BASE:-50150}
POLICY=127.0.0.1:$PORT_BASE
ADMIN=127.0.0.1:$((PORT_BASE + 1))
TRAINER=127.0.0.1:$((PORT_BASE + 2))
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}

for b in trainer picket-service sim-client; do
  [ -x "$BIN/$b" ] || { echo "missing $BIN/$b: cargo build --release -p trainer -p service -p sim-client" >&2; exit 1; }
done
mkdir -p "$WORK"
echo "== work directory $WORK"

pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
}
trap cleanup EXIT

# Retries "$@" (quietly) until it succeeds, for at most $1 seconds.
retry() {
  local until=$(( $(date +%s) + $1 )); shift
  until "$@" >/dev/null 2>&1; do
    [ "$(date +%s)" -lt "$until" ] || { echo "gave up waiting for: $*" >&2; return 1; }
    sleep 0.2
  done
}

echo "== 1. policy service on $POLICY (admin $ADMIN) serving an untrained cpu checkpoint"
head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$WORK/admin.token"
chmod 600 "$WORK/admin.token"
"$BIN/trainer" init --preset cpu --seed 7 --version loop-initial --out "$WORK/initial"
"$BIN/picket-service" serve --listen "$POLICY" --checkpoint "$WORK/initial" \
  --admin-listen "$ADMIN" --admin-token-file "$WORK/admin.token" \
  --metrics-listen 127.0.0.1:$((PORT_BASE + 3)) > "$WORK/service.log" 2>&1 &
pids+=($!)
retry 60 "$BIN/picket-service" admin --server "http://$ADMIN" --admin-token-file "$WORK/admin.token" list
"$BIN/picket-service" admin --server "http://$ADMIN" --admin-token-file "$WORK/admin.token" list

echo "== 2. sim-client eval before ($EVAL_EPISODES episodes x $OPPONENTS)"
"$BIN/sim-client" eval --server "http://$POLICY" --episodes "$EVAL_EPISODES" \
  --opponent "$OPPONENTS" --no-progress --json "$WORK/eval-before.json"

echo "== 3. sim-client record: $RECORD_EPISODES scripted episodes"
mkdir -p "$WORK/recorded"
"$BIN/sim-client" record --out "$WORK/recorded/scripted.mcap" --episodes "$RECORD_EPISODES" \
  --opponent all --controller scripted --seed 11 --no-progress
"$BIN/trainer" ingest "$WORK/recorded"

echo "== 4. trainer serve on $TRAINER, pushing to $ADMIN"
"$BIN/trainer" serve --preset cpu --out "$WORK/trainer" --episodes-dir "$WORK/episodes" \
  --listen "$TRAINER" --rollouts logged-only --cycles 1 --updates-per-cycle "$UPDATES" \
  --warmup-episodes 0 --pretrain-updates "$PRETRAIN" --eval-episodes 2 --poll-ms 500 \
  --push "http://$ADMIN" --push-token-file "$WORK/admin.token" 2> "$WORK/trainer.log" &
trainer_pid=$!
pids+=("$trainer_pid")
retry 60 "$BIN/trainer" status --server "http://$TRAINER"
"$BIN/trainer" status --server "http://$TRAINER"
"$BIN/trainer" upload --server "http://$TRAINER" "$WORK/recorded/scripted.mcap"
ls -la "$WORK/episodes"
"$BIN/trainer" status --server "http://$TRAINER"
echo "(waiting for the trainer's cycle: pretraining, learning, evaluation, push)"
wait "$trainer_pid"
echo "trainer log (learning, checkpoint and push lines):"
grep -E "resum|fresh|stored|new logged|evaluation|pushed|push refused|cycle done|cycles done" "$WORK/trainer.log" \
  | sed -E 's/\x1b\[[0-9;]*m//g'
ls "$WORK/trainer/checkpoints"

echo "== 5. the service now serves the pushed version"
"$BIN/picket-service" admin --server "http://$ADMIN" --admin-token-file "$WORK/admin.token" list \
  | tee "$WORK/versions.txt"
pushed=$(sed -E 's/\x1b\[[0-9;]*m//g' "$WORK/trainer.log" | grep "pushed checkpoint" \
  | sed -nE 's/.* version="?([^" ]+)"?.*/\1/p' | tail -1)
served=$(awk '$1 == "*" { print $2 }' "$WORK/versions.txt")
if [ -z "$pushed" ] || [ "$served" = loop-initial ] || [ "$served" != "$pushed" ]; then
  echo "FAILED: the service serves '$served' and the trainer pushed '${pushed:-nothing}':" \
    "the new weights did not reach the service (see $WORK/trainer.log)" >&2
  exit 1
fi
"$BIN/sim-client" eval --server "http://$POLICY" --episodes "$EVAL_EPISODES" \
  --opponent "$OPPONENTS" --no-progress --json "$WORK/eval-after.json"
if grep -q '"loop-initial"' "$WORK/eval-after.json" || ! grep -q "\"$served\"" "$WORK/eval-after.json"; then
  echo "FAILED: the episodes after the push were not all answered by $served ($WORK/eval-after.json)" >&2
  exit 1
fi
echo "the service answers new episodes with $served (was loop-initial)"

echo "== before -> after"
python3 - "$WORK/eval-before.json" "$WORK/eval-after.json" <<'PY' || echo "(python3 not available: compare $WORK/eval-*.json)"
import json, sys
def load(p):
    return json.load(open(p))
b, a = load(sys.argv[1]), load(sys.argv[2])
def versions(r): return ", ".join(f"{k} ({v} answers)" for k, v in r.get("model_versions", {}).items())
print("model versions before:", versions(b))
print("model versions after: ", versions(a))
def rows(r):
    return {row["opponent"]: row["metrics"] for row in r["rows"]} | {"pooled": r["pooled"]}
rb, ra = rows(b), rows(a)
for name, m in rb.items():
    n = ra[name]
    print(f"{name:>16}: win rate {m['win_rate']['value']:.3f} -> {n['win_rate']['value']:.3f}, "
          f"HVU damage {m['avg_hvu_damage']['value']:.1f} -> {n['avg_hvu_damage']['value']:.1f}, "
          f"attackers neutralized {m['opponent_destruction_rate']['value']:.3f} -> {n['opponent_destruction_rate']['value']:.3f}")
PY
