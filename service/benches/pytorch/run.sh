#!/usr/bin/env bash
# Picket side by side with PyTorch (a benchmark, not a CI test):
#
#   service/benches/pytorch/run.sh [--reps N]
#
# 1. builds and runs the golden example (`policy/examples/golden.rs`) with 1
#    and then 2 candle threads: paper-size checkpoints for both temporal
#    modes (made once under target/golden/t1/checkpoints, deterministic), a
#    4v3 episode, Picket's inputs, outputs and in-process timings;
# 2. right after, in the same script, actor.py rebuilds the actor in PyTorch
#    from the same safetensors, fails if its actions differ from Picket's by
#    more than 1e-4, and times the same full-window forward with 1 and 2
#    torch threads, printing the table and the ratios.
#
# The venv lives in target/py/torch-venv (PICKET_TORCH_VENV overrides): PyPI's
# torch is the ~3.5 GB CUDA build, which runs on CPU; the first run spends
# minutes installing it. Outputs go to target/golden (PICKET_GOLDEN_DIR).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
reps=300
if [ "${1:-}" = "--reps" ]; then
    reps="$2"
fi
venv="${PICKET_TORCH_VENV:-$repo/target/py/torch-venv}"
out="${PICKET_GOLDEN_DIR:-$repo/target/golden}"
requirements="torch==2.15.0 numpy safetensors"

stamp="$venv/.picket-requirements"
if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$requirements" ]; then
    echo "pytorch bench: installing $requirements into $venv (several minutes the first time)"
    python3 -m venv "$venv"
    # shellcheck disable=SC2086 # the requirement list splits on purpose
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check $requirements
    echo "$requirements" >"$stamp"
fi

(cd "$repo" && cargo build --release --quiet -p policy --example golden)
golden="${CARGO_TARGET_DIR:-$repo/target}/release/examples/golden"

echo "== machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //')"
load() { echo "   (load average $(cut -d' ' -f1-3 /proc/loadavg): other work on the 2 cores skews these figures)"; }
echo "== Picket (candle), 1 thread"; load
RAYON_NUM_THREADS=1 "$golden" --out-dir "$out/t1" --reps "$reps"
echo "== Picket (candle), 2 threads"; load
RAYON_NUM_THREADS=2 "$golden" --out-dir "$out/t2" --reps "$reps" \
    --checkpoint "$out/t1/checkpoints/full_window" --checkpoint "$out/t1/checkpoints/streaming"
echo "== PyTorch"; load
"$venv/bin/python" "$here/actor.py" --reps "$reps" \
    --golden "$out/t1/golden-full_window.json" "$out/t1/golden-streaming.json" \
    --picket-2t "$out/t2/golden-full_window.json"
