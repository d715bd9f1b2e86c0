#!/usr/bin/env bash
# Hot reload under load: the release picket-service serving a paper-size
# checkpoint; `sim-client load` with SWARMS swarms at RATE_HZ for DURATION_S;
# RELOADS LoadWeights calls (paper-size checkpoints, one new version each)
# spread over the run; then analyze.py lines the per-call samples up with
# the reload windows. Checkpoints: $CKPTS/paper-00 (served at start) to
# $CKPTS/paper-NN, made with `trainer init --preset paper` (see BENCHMARKS.md).
set -euo pipefail
root="$(cd "$(dirname "$0")/../../.." && pwd)"
bin="${BIN:-$root/target/release}"
out="${OUT:-/tmp/picket-reload}"
ckpts="${CKPTS:-/tmp/paper-ckpts}"
swarms="${SWARMS:-256}"
rate="${RATE_HZ:-5}"
dur="${DURATION_S:-300}"
reloads="${RELOADS:-20}"
port="${PORT:-50061}"
admin_port="${ADMIN_PORT:-50062}"
mkdir -p "$out"
rm -f "$out"/reloads.txt "$out"/samples.csv
token="$out/token"
head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$token"
"$bin/picket-service" serve --checkpoint "$ckpts/paper-00" \
    --listen "127.0.0.1:$port" --admin-listen "127.0.0.1:$admin_port" \
    --admin-token-file "$token" > "$out/service.log" 2>&1 &
svc=$!
trap 'kill $svc 2>/dev/null || true' EXIT
until (exec 3<>"/dev/tcp/127.0.0.1/$admin_port") 2>/dev/null; do sleep 0.2; done
echo "service pid $svc up; load average: $(cut -d' ' -f1-3 /proc/loadavg)"
SIM_CLIENT_LOAD_SAMPLES="$out/samples.csv" "$bin/sim-client" load \
    --server "http://127.0.0.1:$port" --swarms "$swarms" --rate-hz "$rate" \
    --duration-s "$dur" --json "$out/load.json" > "$out/load.txt" 2>&1 &
load=$!
# Reloads start after 20 s and end 20 s before the run does.
gap=$(( (dur - 40) / reloads ))
sleep 20
for i in $(seq 1 "$reloads"); do
    dir="$ckpts/paper-$(printf %02d "$i")"
    "$bin/picket-service" admin --server "http://127.0.0.1:$admin_port" \
        --admin-token-file "$token" load "$dir" | tee -a "$out/reloads.txt"
    sleep "$gap"
done
wait "$load"
echo "load average at the end: $(cut -d' ' -f1-3 /proc/loadavg)"
kill -TERM "$svc"; wait "$svc" || true
trap - EXIT
cat "$out/load.txt"
python3 "$(dirname "$0")/analyze.py" "$out"
