#!/usr/bin/env bash
# Table 3's latency column: every trained variant's checkpoint under
# RESULTS (default trainer/results/tables) served by the real service over
# loopback gRPC (`sim-client load --spawn`), one swarm paced at 5 Hz, the
# variants taken in turn ROUNDS times (default 3) so the machine's noise
# falls on all of them alike. Writes RESULTS/VARIANT/latency.json (the
# median over rounds of each round's p50 and p99, and every round) and
# prints a table; `trainer tables --train-only` then puts it in Table 3.
#
#   tests/benches/tables/run.sh [RESULTS]
#
# DURATION_S (default 40) seconds per round and variant; VARIANTS (default
# every one with a checkpoint) a space-separated list to measure, side by
# side, e.g. VARIANTS="adv-transac mappo".
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)"
results="${1:-$repo/trainer/results/tables}"
rounds="${ROUNDS:-3}"
duration="${DURATION_S:-40}"
cargo build --release -q -p sim-client --manifest-path "$repo/Cargo.toml"
client="$repo/target/release/sim-client"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
variants=()
for ck in "$results"/*/checkpoint; do
    v="$(basename "$(dirname "$ck")")"
    if [ -n "${VARIANTS:-}" ] && [[ " $VARIANTS " != *" $v "* ]]; then
        continue
    fi
    [ -f "$ck/manifest.json" ] && variants+=("$v")
done
[ ${#variants[@]} -gt 0 ] || { echo "no checkpoints under $results/*/checkpoint" >&2; exit 1; }
echo "machine: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores; load average $(cut -d' ' -f1-3 /proc/loadavg)"
for round in $(seq 1 "$rounds"); do
    for v in "${variants[@]}"; do
        "$client" load --spawn --checkpoint "$results/$v/checkpoint" --swarms 1 --rate-hz 5 \
            --duration-s "$duration" --seed "$round" --json "$work/$v-$round.json" > /dev/null
    done
done
echo "| variant | calls | Act p50 ms | Act p99 ms | server compute p50 ms | modes |"
echo "|---|---|---|---|---|---|"
for v in "${variants[@]}"; do
    jq -s --arg machine "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" \
        --arg date "$(date -u +%F)" --argjson duration "$duration" '
        def median: sort | if length % 2 == 1 then .[(length - 1) / 2] else (.[length / 2 - 1] + .[length / 2]) / 2 end;
        {
          what: "one swarm at 5 Hz, sim-client load --spawn, end-to-end over loopback gRPC (corrected for coordinated omission)",
          machine: $machine, date: $date, duration_s_per_round: $duration,
          p50_ms: (map(.latency.p50_ms) | median),
          p99_ms: (map(.latency.p99_ms) | median),
          server_compute_p50_ms: (map(.server_compute.p50_ms) | median),
          calls: (map(.answered) | add),
          modes: (map(.modes | to_entries) | add | group_by(.key) | map({key: .[0].key, value: (map(.value) | add)}) | from_entries),
          rounds: map({p50_ms: .latency.p50_ms, p99_ms: .latency.p99_ms, server_compute_p50_ms: .server_compute.p50_ms})
        }' "$work/$v"-*.json > "$results/$v/latency.json"
    jq -r --arg v "$v" '"| \($v) | \(.calls) | \(.p50_ms) | \(.p99_ms) | \(.server_compute_p50_ms) | \(.modes) |"' "$results/$v/latency.json"
done
