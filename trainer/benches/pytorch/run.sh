#!/usr/bin/env bash
# The critic update step, candle (trainer/benches/critic_step.rs) beside
# PyTorch (critic.py here), one thread each, alternating, N rounds:
#
#   trainer/benches/pytorch/run.sh [--rounds N] [--reps R] [--only a|b|b-relu]
#
# Each round runs the candle bench and then the PyTorch script (R steps per
# row after warm-up, half as many for the batch-256 rows); the table gives
# per row the median over rounds of each side's per-round median and the
# candle/PyTorch ratio. CANDLE_BENCH=path runs an already built bench binary
# (for example an older build, to compare versions). The venv is the one
# service/benches/pytorch/run.sh makes (target/py/torch-venv,
# PICKET_TORCH_VENV overrides), installed the same way if missing.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
rounds=5
reps=6
only=()
while [ $# -gt 0 ]; do
    case "$1" in
        --rounds) rounds="$2"; shift 2 ;;
        --reps) reps="$2"; shift 2 ;;
        --only) only=(--only "$2"); shift 2 ;;
        *) echo "unknown argument $1" >&2; exit 2 ;;
    esac
done
venv="${PICKET_TORCH_VENV:-$repo/target/py/torch-venv}"
requirements="torch==2.15.0 numpy safetensors"
stamp="$venv/.picket-requirements"
if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$requirements" ]; then
    echo "critic bench: installing $requirements into $venv (several minutes the first time)"
    python3 -m venv "$venv"
    # shellcheck disable=SC2086 # the requirement list splits on purpose
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check $requirements
    echo "$requirements" >"$stamp"
fi

bench="${CANDLE_BENCH:-}"
if [ -z "$bench" ]; then
    bench="$(cd "$repo" && cargo bench -p trainer --bench critic_step --no-run --message-format=json 2>/dev/null |
        sed -n 's/.*"executable":"\([^"]*critic_step[^"]*\)".*/\1/p' | tail -1)"
fi
[ -x "$bench" ] || { echo "critic bench binary not found" >&2; exit 1; }

echo "== machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //')"
echo "== candle: $bench"
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
for round in $(seq "$rounds"); do
    echo "-- round $round/$rounds, load average $(cut -d' ' -f1-3 /proc/loadavg)"
    RAYON_NUM_THREADS=1 "$bench" --reps "$reps" "${only[@]}" | tee -a "$log" | grep '^| candle'
    OMP_NUM_THREADS=1 "$venv/bin/python" "$here/critic.py" --reps "$reps" --threads 1 "${only[@]}" |
        tee -a "$log" | grep '^| pytorch'
done
grep -m3 '^([ab])' "$log" || true
echo "== medians over $rounds rounds of each round's median, 1 thread each (load average now $(cut -d' ' -f1-3 /proc/loadavg))"
awk -F'|' '
    /^\| (candle|pytorch) \|/ {
        side = $2; gsub(/ /, "", side); step = $3; gsub(/^ +| +$/, "", step)
        n[side, step]++; v[side, step, n[side, step]] = $5 + 0
        if (!(step in seen)) { seen[step] = 1; order[++steps] = step }
    }
    function median(side, step,   k, i, j, t, a) {
        k = n[side, step]
        for (i = 1; i <= k; i++) a[i] = v[side, step, i]
        for (i = 1; i <= k; i++) for (j = i + 1; j <= k; j++) if (a[j] < a[i]) { t = a[i]; a[i] = a[j]; a[j] = t }
        return (k % 2) ? a[(k + 1) / 2] : (a[k / 2] + a[k / 2 + 1]) / 2
    }
    END {
        print "| step | candle ms | PyTorch ms | candle / PyTorch |"
        print "|---|---|---|---|"
        for (s = 1; s <= steps; s++) {
            c = median("candle", order[s]); p = median("pytorch", order[s])
            printf "| %s | %.1f | %.1f | %.2f |\n", order[s], c, p, c / p
        }
    }' "$log"
