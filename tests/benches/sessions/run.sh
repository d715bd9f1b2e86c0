#!/usr/bin/env bash
# Memory of live sessions: the release picket-service serving CHECKPOINT,
# `sim-client load` with SWARMS swarms at RATE_HZ for DURATION_S (keep
# SWARMS x RATE_HZ under what the service answers with the model: a tick
# answered by the fallback is not recorded, so its session does not grow),
# Every SAMPLE_S seconds, and once more 3 s before the load ends (every
# swarm's session live; a session's buffers do not shrink when it falls
# idle, and the load ends its episodes when it stops), it prints the live
# sessions (`picket_sessions_live`), the service's RSS, and RSS less the RSS
# before the first call, per session.
#
# CONFIG names a service configuration file (`cache_precision = "f16"`, say).
#
#   tests/benches/sessions/run.sh CHECKPOINT [SWARMS [RATE_HZ [DURATION_S]]]
set -euo pipefail
root="$(cd "$(dirname "$0")/../../.." && pwd)"
bin="${BIN:-$root/target/release}"
checkpoint="$1"
swarms="${2:-10000}"
rate="${3:-0.2}"
dur="${4:-500}"
sample="${SAMPLE_S:-30}"
port=$(( 40000 + RANDOM % 10000 ))
mport=$(( port + 10000 ))
work="$(mktemp -d)"
config=()
if [ -n "${CONFIG:-}" ]; then config=(--config "$CONFIG"); fi
env -u PICKET_CONFIG "$bin/picket-service" serve "${config[@]}" --checkpoint "$checkpoint" \
    --listen "127.0.0.1:$port" --metrics-listen "127.0.0.1:$mport" \
    --max-sessions "$(( swarms + 16 ))" --idle-timeout-s "$(( dur + 600 ))" > "$work/service.log" 2>&1 &
svc=$!
trap 'kill $svc 2>/dev/null || true; rm -rf "$work"' EXIT
until (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; do sleep 0.2; done
sleep 1
rss_kib() { awk '/^VmRSS/ {print $2}' "/proc/$svc/status"; }
live() { curl -s "http://127.0.0.1:$mport/metrics" | awk '/^picket_sessions_live / {print $2}'; }
base=$(rss_kib)
echo "checkpoint $checkpoint; config ${CONFIG:-none}; $swarms swarms at $rate Hz for $dur s; $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg)"
echo "RSS before the first call: $(( base / 1024 )) MiB"
echo "| t s | live sessions | RSS MiB | (RSS - before) per session KiB |"
echo "|---|---|---|---|"
row() {
    local t=$1 n r
    n=$(live); n=${n:-0}; r=$(rss_kib)
    if [ "${n%.*}" -gt 0 ]; then per=$(( (r - base) / ${n%.*} )); else per=-; fi
    echo "| $t | ${n%.*} | $(( r / 1024 )) | $per |"
}
"$bin/sim-client" load --server "http://127.0.0.1:$port" --swarms "$swarms" --rate-hz "$rate" \
    --duration-s "$dur" --json "$work/load.json" > "$work/load.txt" 2>&1 &
load=$!
t=0
while [ $(( t + sample )) -lt $(( dur - 3 )) ]; do
    sleep "$sample"; t=$(( t + sample ))
    row "$t"
done
sleep $(( dur - 3 - t ))
row "$(( dur - 3 ))"
wait "$load" || true
grep -E 'answers|modes|errors|misses|p50|model' "$work/load.txt" | head -12
