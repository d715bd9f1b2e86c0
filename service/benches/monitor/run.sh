#!/usr/bin/env bash
# The safety monitor on and off in the simulator: `sim-client eval --spawn`
# (the real service in-process) against the pack and decoy-and-flank
# tactics, EPISODES episodes each, the same seeds for both settings, run
# back to back; then table.py prints HVU damage, win rate and the share of
# answers in DEFENSIVE_OVERRIDE (time in override) side by side.
set -euo pipefail
root="$(cd "$(dirname "$0")/../../.." && pwd)"
bin="$root/target/release"
out="${OUT:-/tmp/picket-monitor}"
episodes="${EPISODES:-500}"
ck="${CHECKPOINT:-$root/checkpoints/default}"
mkdir -p "$out"
printf '[monitor]\nenabled = true\n' > "$out/monitor-on.toml"
printf '[monitor]\nenabled = false\n' > "$out/monitor-off.toml"
echo "load average at start: $(cut -d' ' -f1-3 /proc/loadavg)"
for opp in pack decoy-flank; do
    for m in on off; do
        "$bin/sim-client" eval --spawn --checkpoint "$ck" --service-config "$out/monitor-$m.toml" \
            --opponent "$opp" --episodes "$episodes" --seed 1 --no-progress \
            --json "$out/eval-$opp-$m.json" > "$out/eval-$opp-$m.txt"
        echo "$opp monitor $m done; load average: $(cut -d' ' -f1-3 /proc/loadavg)"
    done
done
python3 "$(dirname "$0")/table.py" "$out"
