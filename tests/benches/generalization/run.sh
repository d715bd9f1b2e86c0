#!/usr/bin/env bash
# The generalization benchmark (issue 30): a checkpoint (the bundled policy
# by default), the tuned doctrine and the default doctrine on each
# validation layout (sim-client/scenarios/validation/, never trained on),
# 1,000 episodes each against the layout's own opponent (the benchmark's
# six weighed equally), beside the 4v3 benchmark against the same six
# (--opponent all, 167 episodes each: 1,002). One markdown table and JSON
# per layout under OUT (default trainer/results/generalization/CHECKPOINT).
#
#   tests/benches/generalization/run.sh [CHECKPOINT] [OUT] [EPISODES]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../../.."
ck=${1:-checkpoints/default}
out=${2:-trainer/results/generalization/$(basename "$ck")}
episodes=${3:-1000}
seed=${SEED:-2026}
mkdir -p "$out"
cargo build --release -q -p trainer --bin trainer
trainer=target/release/trainer
controllers=policy,scripted-tuned,scripted
run() {
    local name=$1; shift
    echo "== $name" >&2
    "$trainer" eval --checkpoint "$ck" --controllers "$controllers" --seed "$seed" \
        --json "$out/$name.json" "$@" | tee "$out/$name.md"
}
run 4v3 --scenario 4v3 --opponent all --episodes $(( (episodes + 5) / 6 ))
for f in sim-client/scenarios/validation/*.toml; do
    run "$(basename "$f" .toml)" --scenario "$f" --opponent scenario --episodes "$episodes"
done
echo "wrote $out" >&2
