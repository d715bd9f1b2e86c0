#!/usr/bin/env bash
# Federated against centralized training (issue 29, BENCHMARKS "Federated
# training on Flower"): the same logged episodes, the same recipe, the same
# total updates, from the same untrained checkpoint.
#
#   federated:   BOATS boats, each with its own EPISODES episodes of the
#                tuned doctrine (SPLIT iid: every opponent; non-iid: each
#                boat one opponent class), ROUNDS rounds of K local updates,
#                updates up COMPRESSION, the shore's change down DOWN;
#   centralized: one learner holding every boat's episodes, ROUNDS rounds
#                of CENTRAL_K updates (K: as many updates of the global
#                weights as the federated run takes; BOATS x K: as many
#                gradient steps as all its boats together), nothing
#                compressed (one boat's round trip through the same code:
#                its global weights after a round are exactly its own, so
#                this is centralized training on the pooled logs).
#
# Each arm's last round is reported with `trainer eval` on REPORT_EPISODES
# per opponent on seeds 2026 (the rounds' own evaluations use 4242), and the
# tuned doctrine, the teacher, on the same episodes.
#
#   tests/benches/federated/run.sh [WORK]
# Settings: BOATS (3), EPISODES (100), ROUNDS (8), K (100), CENTRAL_K (K),
# SPLIT (iid), COMPRESSION (int8), DOWN (int8), MU (0), REPORT_EPISODES
# (1000), ROUND_EVAL_EPISODES (20 per opponent, seeds 4242), INIT_FROM, ARMS ("centralized federated"; an arm already run is kept), NAME
# (the federated arm's directory, federated), BIN (target/release),
# FED_PORT (9600) and CENTRAL_PORT (9700), the arms' first ports (two
# benches at once need their own).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
WORK="${1:-$repo/target/bench-federated}"
BOATS=${BOATS:-3}
EPISODES=${EPISODES:-100}
ROUNDS=${ROUNDS:-8}
K=${K:-100}
SPLIT=${SPLIT:-iid}
COMPRESSION=${COMPRESSION:-int8}
DOWN=${DOWN:-int8}
MU=${MU:-0}
REPORT_EPISODES=${REPORT_EPISODES:-1000}
ARMS=${ARMS:-centralized federated}
CENTRAL_K=${CENTRAL_K:-$K}
NAME=${NAME:-federated}
BIN=${BIN:-$repo/target/release}
FED_PORT=${FED_PORT:-9600}
CENTRAL_PORT=${CENTRAL_PORT:-9700}
mkdir -p "$WORK"
WORK="$(cd "$WORK" && pwd)"
# The recipe: cpu's, cloning the logged tuned doctrine for the whole budget.
EDGE_ARGS="--set data.pretrain_updates=1000000"

# Both arms start from INIT_FROM (default: an untrained checkpoint of the
# cpu architecture with the tuned doctrine, made here).
if [ -n "${INIT_FROM:-}" ]; then
    INIT="$(cd "$INIT_FROM" && pwd)"
else
    INIT="$WORK/init"
    [ -d "$INIT" ] || "$BIN/trainer" init --preset cpu --doctrine tuned --seed 7 --version fed-init --out "$INIT"
fi
opponents=(straight-charge pack evasive-charge decoy-flank circle-patrol adaptive)
for i in $(seq 1 "$BOATS"); do
    d="$WORK/logs/boat-$i"
    [ -f "$d/log-0001.mcap" ] && continue
    mkdir -p "$d"
    if [ "$SPLIT" = non-iid ]; then opp=${opponents[$(( (i - 1) % ${#opponents[@]} ))]}; else opp=all; fi
    "$BIN/sim-client" record --controller scripted-tuned --out "$d/log-0001.mcap" --episodes "$EPISODES" \
        --opponent "$opp" --seed $(( 7000 + 1000 * i )) --no-progress >/dev/null
    echo "boat $i: $EPISODES episodes against $opp, $(stat -c %s "$d/log-0001.mcap") bytes"
done

arm() {
    local name="$1" boats="$2" k="$3" up="$4" down="$5" port="$6"
    local w="$WORK/$name"
    [ -f "$w/report-4v3-seed2026.json" ] && { echo "== $name: done already"; return 0; }
    rm -rf "$w" && mkdir -p "$w"
    for i in $(seq 1 "$boats"); do
        mkdir -p "$w/boat-$i/episodes"
        if [ "$boats" = 1 ]; then
            for j in $(seq 1 "$BOATS"); do ln -sf "$WORK/logs/boat-$j/log-0001.mcap" "$w/boat-1/episodes/log-$j.mcap"; done
        else
            ln -sf "$WORK/logs/boat-$i/log-0001.mcap" "$w/boat-$i/episodes/log-0001.mcap"
        fi
    done
    BIN="$BIN" BOATS="$boats" ROUNDS="$ROUNDS" K="$k" COMPRESSION="$up" DOWN="$down" MU="$MU" \
        MIN_TRAIN_NODES="$boats" EVAL_EPISODES="${ROUND_EVAL_EPISODES:-20}" PORT_BASE="$port" EDGE_ARGS="$EDGE_ARGS" INIT="$INIT" \
        bash "$repo/trainer/federated/run.sh" "$w" >"$w/run.out" 2>&1
    local last="$w/shore/rounds/round-$(printf %04d "$ROUNDS")/checkpoint"
    "$BIN/trainer" eval --checkpoint "$last" --episodes "$REPORT_EPISODES" --seed 2026 \
        --controllers policy --scenario 4v3 --json "$w/report-4v3-seed2026.json" \
        >"$w/report-4v3-seed2026.md"
    echo "== $name: $(grep -c . "$w/shore/rounds.jsonl") rounds; report in $w/report-4v3-seed2026.md"
}
if [ ! -f "$WORK/teacher-4v3-seed2026.json" ]; then
    "$BIN/trainer" eval --checkpoint "$INIT" --episodes "$REPORT_EPISODES" --seed 2026 \
        --controllers scripted-tuned --scenario 4v3 --json "$WORK/teacher-4v3-seed2026.json" \
        >"$WORK/teacher-4v3-seed2026.md"
fi
for a in $ARMS; do
    case "$a" in
        federated) arm "$NAME" "$BOATS" "$K" "$COMPRESSION" "$DOWN" "$FED_PORT" ;;
        centralized) arm "centralized-k$CENTRAL_K" 1 "$CENTRAL_K" none none "$CENTRAL_PORT" ;;
        *) echo "unknown arm $a" >&2; exit 1 ;;
    esac
done
