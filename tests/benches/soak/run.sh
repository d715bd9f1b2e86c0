#!/usr/bin/env bash
# Soak: the release picket-service for SOAK_S seconds while short
# `sim-client load` runs come and go: swarms join, end episodes
# (EndEpisode), and vanish without EndEpisode (half the runs are killed
# with SIGKILL part-way). Samples RSS and live sessions every 10 s into
# soak.csv; at the end waits out the idle timeout and reports both again.
set -euo pipefail
root="$(cd "$(dirname "$0")/../../.." && pwd)"
bin="$root/target/release"
out="${OUT:-/tmp/picket-soak}"
soak="${SOAK_S:-600}"
idle="${IDLE_S:-20}"
ck="${CHECKPOINT:-$root/checkpoints/default}"
port="${PORT:-50071}"
metrics="${METRICS_PORT:-9481}"
mkdir -p "$out"
cat > "$out/soak.toml" <<TOML
idle_timeout_s = $idle
TOML
"$bin/picket-service" serve --config "$out/soak.toml" --checkpoint "$ck" \
    --listen "127.0.0.1:$port" --metrics-listen "127.0.0.1:$metrics" > "$out/service.log" 2>&1 &
svc=$!
trap 'kill $svc 2>/dev/null || true' EXIT
until (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; do sleep 0.2; done
live() { curl -s "http://127.0.0.1:$metrics/metrics" | awk '/^picket_sessions_live /{print $2}'; }
rss() { awk '/VmRSS/{print $2}' "/proc/$svc/status"; }
echo "t_s,rss_kib,sessions_live,loaders" > "$out/soak.csv"
start=$(date +%s)
rss_start=""
pids=()
runs=0; killed=0
RANDOM=7
while [ $(( $(date +%s) - start )) -lt "$soak" ]; do
    # Keep up to three loaders going.
    alive=()
    for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null && alive+=("$p"); done
    pids=("${alive[@]}")
    if [ "${#pids[@]}" -lt 3 ]; then
        swarms=$(( RANDOM % 48 + 16 )); d=$(( RANDOM % 40 + 20 ))
        "$bin/sim-client" load --server "http://127.0.0.1:$port" --swarms "$swarms" \
            --rate-hz 5 --duration-s "$d" --seed "$RANDOM" >> "$out/loaders.log" 2>&1 &
        p=$!; pids+=("$p"); runs=$((runs + 1))
        if [ $(( RANDOM % 2 )) -eq 0 ]; then
            ( sleep $(( RANDOM % (d - 5) + 3 )); kill -KILL "$p" 2>/dev/null && echo killed >> "$out/kills.log" ) &
        fi
    fi
    sleep 10
    t=$(( $(date +%s) - start ))
    r=$(rss); [ -z "$rss_start" ] && [ "$t" -ge 30 ] && rss_start=$r
    echo "$t,$r,$(live),${#pids[@]}" >> "$out/soak.csv"
done
for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
sleep $(( idle + idle / 4 + 5 ))
killed=$(wc -l < "$out/kills.log" 2>/dev/null || echo 0)
echo "soak ${soak}s: $runs loader runs, $killed killed without EndEpisode"
echo "RSS: $rss_start KiB at 30 s, $(rss) KiB at the end (after the idle timeout)"
echo "live sessions at the end: $(live)"
echo "peak live sessions: $(cut -d, -f3 "$out/soak.csv" | sort -g | tail -1)"
kill -TERM "$svc"; wait "$svc" || true
trap - EXIT
