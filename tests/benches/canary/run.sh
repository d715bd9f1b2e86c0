#!/usr/bin/env bash
# The canary under load: the release picket-service serving the bundled
# checkpoint; `sim-client load` with SWARMS swarms at RATE_HZ for DURATION_S
# (every episode ended with its outcome); PUSH_AT_S seconds in, LoadWeights
# of CASE's checkpoint as a canary at SHARE with the service's default
# guards (monitor engagement, fallback, HVU damage, episodes lost) and
# MIN_EPISODES per arm. `admin canary` every POLL_S seconds until it is
# decided. At the end: the decision, its evidence and time, and the load
# report (failed calls, answers and modes per version, swarms per version).
#
# CASE=worse: an untrained checkpoint (`trainer init`), which must be rolled
# back; CASE=equal: the bundled weights under a new version, which must be
# promoted.
#
# Usage: CASE=worse|equal tests/benches/canary/run.sh   (build first:
#   cargo build --release -p service -p sim-client -p trainer)
set -euo pipefail
root="$(cd "$(dirname "$0")/../../.." && pwd)"
bin="${BIN:-$root/target/release}"
case="${CASE:-worse}"
out="${OUT:-/tmp/picket-canary-$case}"
swarms="${SWARMS:-256}"
rate="${RATE_HZ:-5}"
dur="${DURATION_S:-600}"
push_at="${PUSH_AT_S:-20}"
share="${SHARE:-0.1}"
min_episodes="${MIN_EPISODES:-20}"
poll="${POLL_S:-15}"
port="${PORT:-50081}"
admin_port=$((port + 1))
mkdir -p "$out"
rm -rf "$out/candidate" "$out/timeline.txt"
token="$out/token"
head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$token"
case "$case" in
    worse)
        "$bin/trainer" init --preset cpu --seed 3 --version untrained --out "$out/candidate" > /dev/null ;;
    equal)
        mkdir -p "$out/candidate"
        cp "$root/checkpoints/default/weights.safetensors" "$out/candidate/"
        sed -E 's/"version": "[^"]*"/"version": "same-weights"/' \
            "$root/checkpoints/default/manifest.json" > "$out/candidate/manifest.json" ;;
    *) echo "CASE must be worse or equal" >&2; exit 2 ;;
esac
"$bin/picket-service" serve --checkpoint "$root/checkpoints/default" \
    --listen "127.0.0.1:$port" --admin-listen "127.0.0.1:$admin_port" \
    --admin-token-file "$token" > "$out/service.log" 2>&1 &
svc=$!
trap 'kill $svc 2>/dev/null || true' EXIT
until (exec 3<>"/dev/tcp/127.0.0.1/$admin_port") 2>/dev/null; do sleep 0.2; done
admin() { "$bin/picket-service" admin --server "http://127.0.0.1:$admin_port" --admin-token-file "$token" "$@"; }
echo "service pid $svc up; case $case; load average: $(cut -d' ' -f1-3 /proc/loadavg)"
"$bin/sim-client" load --server "http://127.0.0.1:$port" --swarms "$swarms" \
    --rate-hz "$rate" --duration-s "$dur" --json "$out/load.json" > "$out/load.txt" 2>&1 &
load=$!
SECONDS=0
pushed=0
next=0
while kill -0 "$load" 2>/dev/null; do
    if [ "$pushed" = 0 ] && [ "$SECONDS" -ge "$push_at" ]; then
        echo "t=${SECONDS}s" "$(admin load "$out/candidate" --canary-share "$share" --min-episodes "$min_episodes")" \
            | tee -a "$out/timeline.txt"
        pushed=1
        next=$((SECONDS + poll))
    fi
    if [ "$pushed" = 1 ] && [ "$SECONDS" -ge "$next" ]; then
        status=$(admin canary)
        echo "t=${SECONDS}s $status" | tee -a "$out/timeline.txt"
        next=$((next + poll))
        case "$status" in *RUNNING*) ;; *) pushed=2 ;; esac
    fi
    sleep 1
done
wait "$load"
kill -TERM "$svc"; wait "$svc" || true
trap - EXIT
grep -a "kind=canary\|canary " "$out/service.log" | sed -E 's/\x1b\[[0-9;]*m//g' | tail -3
cat "$out/load.txt"
