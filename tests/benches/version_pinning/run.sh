#!/usr/bin/env bash
# Versions pinned per episode, under load: the release picket-service
# serving the bundled checkpoint (cpu size, window 8, tuned doctrine) with
# one version kept; `sim-client load` with SWARMS swarms at RATE_HZ for
# DURATION_S; PUSH_AT_S seconds in, LoadWeights of a checkpoint with another
# window (4) and the default doctrine (`trainer init`), which the service
# refused before versions were pinned. Every LIST_EVERY_S seconds: the
# versions in memory with their live episodes (`admin list`), the service's
# RSS and `picket_versions_loaded`. At the end: failed calls, episodes begun
# per version, episodes answered by two versions (sim-client's load report).
# The old version must leave the list once its last episode has ended.
#
# Usage: tests/benches/version_pinning/run.sh   (build first:
#   cargo build --release -p service -p sim-client -p trainer)
set -euo pipefail
root="$(cd "$(dirname "$0")/../../.." && pwd)"
bin="${BIN:-$root/target/release}"
out="${OUT:-/tmp/picket-pinning}"
swarms="${SWARMS:-256}"
rate="${RATE_HZ:-5}"
dur="${DURATION_S:-420}"
push_at="${PUSH_AT_S:-30}"
every="${LIST_EVERY_S:-15}"
port="${PORT:-50071}"
admin_port=$((port + 1))
metrics_port=$((port + 2))
mkdir -p "$out"
rm -rf "$out/half" "$out/timeline.txt"
token="$out/token"
head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$token"
printf 'keep_versions = 1\n' > "$out/service.toml"
"$bin/trainer" init --preset cpu --window 4 --doctrine default --seed 3 \
    --version half-window-default-doctrine --out "$out/half" > /dev/null
"$bin/picket-service" serve --config "$out/service.toml" \
    --checkpoint "$root/checkpoints/default" --listen "127.0.0.1:$port" \
    --admin-listen "127.0.0.1:$admin_port" --admin-token-file "$token" \
    --metrics-listen "127.0.0.1:$metrics_port" > "$out/service.log" 2>&1 &
svc=$!
trap 'kill $svc 2>/dev/null || true' EXIT
until (exec 3<>"/dev/tcp/127.0.0.1/$admin_port") 2>/dev/null; do sleep 0.2; done
admin() { "$bin/picket-service" admin --server "http://127.0.0.1:$admin_port" --admin-token-file "$token" "$@"; }
snapshot() {
    local rss loaded
    rss=$(awk '/VmRSS/ { print $2 }' "/proc/$svc/status")
    loaded=$(curl -s "http://127.0.0.1:$metrics_port/metrics" | awk '/^picket_versions_loaded / { print $2 }')
    echo "t=${1}s rss_kib=$rss picket_versions_loaded=${loaded:-?}"
    admin list | cut -d' ' -f1-4 | sed 's/^/    /'
}
echo "service pid $svc up; load average: $(cut -d' ' -f1-3 /proc/loadavg)"
"$bin/sim-client" load --server "http://127.0.0.1:$port" --swarms "$swarms" \
    --rate-hz "$rate" --duration-s "$dur" --json "$out/load.json" > "$out/load.txt" 2>&1 &
load=$!
SECONDS=0
pushed=0
next=0
while kill -0 "$load" 2>/dev/null; do
    if [ "$pushed" = 0 ] && [ "$SECONDS" -ge "$push_at" ]; then
        snapshot "$SECONDS" | tee -a "$out/timeline.txt"
        echo "t=${SECONDS}s push:" "$(admin load "$out/half")" | tee -a "$out/timeline.txt"
        pushed=1
    fi
    if [ "$SECONDS" -ge "$next" ]; then
        snapshot "$SECONDS" | tee -a "$out/timeline.txt"
        next=$((next + every))
    fi
    sleep 1
done
wait "$load"
snapshot "end" | tee -a "$out/timeline.txt"
kill -TERM "$svc"; wait "$svc" || true
trap - EXIT
grep -c "version unloaded" "$out/service.log" | sed 's/^/service log, "version unloaded" lines: /'
cat "$out/load.txt"
