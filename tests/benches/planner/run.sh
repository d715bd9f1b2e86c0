#!/usr/bin/env bash
# The planner on board, served (issue 28): a checkpoint through the real
# policy service (`sim-client eval --spawn`, the safety monitor on as
# shipped), alone and following the planner on board (`--planner
# DOCTRINE`: it decides beside the service and every `Act` carries its
# tasking), beside the default, tuned and charted doctrines in-process,
# all on the same episodes; then compare.py pairs them episode by episode
# (win rates with Wilson intervals, McNemar's exact test, obstacle contacts,
# the monitor's share of ticks). Each eval's JSON is kept under OUT and
# skipped when present, so a stopped run resumes.
#
#   tests/benches/planner/run.sh CHECKPOINT DOCTRINE [OUT] [EPISODES] [SCENARIO]
#
# DOCTRINE is the one the checkpoint imitates (its manifest's
# tactics.doctrine): tuned or tuned-charted. EPISODES per opponent
# (default 100), SCENARIO default 4v3, OPPONENT (env) default all, SEED
# (env) default 2026, CONCURRENCY (env, the planner's episodes at once)
# default 2, FIRST (env) default 0: each opponent's first episode index, so
# a second OUT extends an earlier one on the same seeds (compare.py takes
# both directories), e.g. EPISODES 300 then FIRST=300 with EPISODES 700
# for the first 1,000 per opponent. MODELS (env) says which planner on
# board runs: `library` (the default, as `--planner` ships: the raid's
# model identified over the rule tactics and the bundled learned
# attackers' plans; served-planner-library.json), `rules` (the rule
# tactics alone, `--planner-rule-models`, the planner on board until
# 2026-12-25; served-planner.json) or `both`; on an OUT that already
# holds the other arms only the missing one runs.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../../.."
ck=$1
doctrine=$2
# The default OUT is named for the run: .../cpu-chart-s1/checkpoint ->
# cpu-chart-s1, checkpoints/default -> default.
name=$(basename "$ck")
[ "$name" = checkpoint ] && name=$(basename "$(dirname "$ck")")
out=${3:-trainer/results/planner/served/$name}
episodes=${4:-100}
scenario=${5:-4v3}
seed=${SEED:-2026}
opponent=${OPPONENT:-all}
mkdir -p "$out"
cargo build --release -q -p sim-client --bin sim-client
bin=${SIM_CLIENT:-target/release/sim-client}
common=(--scenario "$scenario" --seed "$seed" --episodes "$episodes" --first-episode "${FIRST:-0}"
    --opponent "$opponent" --no-progress)
run() {
    local name=$1; shift
    if [ -f "$out/$name.json" ]; then
        echo "== $name: kept ($out/$name.json)" >&2
        return
    fi
    echo "== $name" >&2
    "$bin" eval "${common[@]}" --json "$out/$name.json.part" "$@" > "$out/$name.md"
    mv "$out/$name.json.part" "$out/$name.json"
}
run default --controller scripted
run tuned --controller scripted-tuned
run charted --controller scripted-tuned-chart
run served --spawn --checkpoint "$ck"
models=${MODELS:-library}
case $models in
    library | rules | both) ;;
    *) echo "MODELS must be library, rules or both, not $models" >&2; exit 2 ;;
esac
if [ "$models" != library ]; then
    run served-planner --spawn --checkpoint "$ck" --planner "$doctrine" \
        --planner-rule-models --concurrency "${CONCURRENCY:-2}"
fi
if [ "$models" != rules ]; then
    run served-planner-library --spawn --checkpoint "$ck" --planner "$doctrine" \
        --concurrency "${CONCURRENCY:-2}"
fi
python3 tests/benches/planner/compare.py "$out" | tee "$out/compare.md"
