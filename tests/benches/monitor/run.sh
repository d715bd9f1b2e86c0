#!/usr/bin/env bash
# The safety monitor's engage threshold against checkpoints of different
# strength: `sim-client eval --spawn` (the real service in-process) serving
# each checkpoint of CHECKPOINTS (name=dir pairs) with `[monitor]
# engage_rate` at each of RATES ("off" disables the monitor; "R" is the
# rate trigger alone at engage rate R; "R/T/C" adds the leading trigger
# with threat_radius_m T and cover_radius_m C: "4.5/1000/300" is the
# default), EPISODES
# episodes per opponent against all six opponents, the same seeds (SEED) for
# every cell, run back to back; then table.py prints win rate, HVU damage and
# the share of answers in DEFENSIVE_OVERRIDE side by side.
set -euo pipefail
root="$(cd "$(dirname "$0")/../../.." && pwd)"
bin="$root/target/release"
out="${OUT:-/tmp/picket-monitor}"
episodes="${EPISODES:-50}"
seed="${SEED:-1}"
rates="${RATES:-1.5 3.0 4.5 off}"
checkpoints="${CHECKPOINTS:-default=$root/checkpoints/default}"
mkdir -p "$out"
echo "load average at start: $(cut -d' ' -f1-3 /proc/loadavg)"
for pair in $checkpoints; do
    name="${pair%%=*}"
    ck="${pair#*=}"
    for rate in $rates; do
        label="${rate//\//_}"
        cfg="$out/monitor-$label.toml"
        if [ "$rate" = off ]; then
            printf '[monitor]\nenabled = false\n' > "$cfg"
        elif [[ "$rate" == */*/* ]]; then
            IFS=/ read -r engage threat cover <<< "$rate"
            printf '[monitor]\nengage_rate = %s\nthreat_radius_m = %s\ncover_radius_m = %s\n' \
                "$engage" "$threat" "$cover" > "$cfg"
        else
            printf '[monitor]\nengage_rate = %s\nthreat_radius_m = 0\n' "$rate" > "$cfg"
        fi
        json="$out/eval-$name-$label.json"
        if [ ! -s "$json" ]; then
            "$bin/sim-client" eval --spawn --checkpoint "$ck" --service-config "$cfg" \
                --opponent all --episodes "$episodes" --seed "$seed" --concurrency 16 \
                --no-progress --json "$json.tmp" > "$out/eval-$name-$label.txt"
            mv "$json.tmp" "$json"
        fi
        echo "$name engage_rate $rate done; load average: $(cut -d' ' -f1-3 /proc/loadavg)"
    done
done
python3 "$(dirname "$0")/table.py" "$out" "$checkpoints" "$rates"
