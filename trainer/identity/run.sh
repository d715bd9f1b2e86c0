#!/usr/bin/env bash
# Behaviour identity of the trainer's presets (issue 32): every preset
# trained for a few seconds, shrunk the same way each time, and what the run
# wrote fingerprinted, so that two builds of the trainer (before and after a
# change that must not change what it learns) are compared by one `diff`.
#
#   trainer/identity/run.sh OUT [PRESET ...]    # default: every preset
#   diff before/fingerprint.txt after/fingerprint.txt
#
# The fingerprint of a run holds, per checkpoint, the SHA-256 of its policy
# weights (`weights.safetensors`) and of its trainer state's tensors
# (`trainer.safetensors`), then the SHA-256 of `updates.csv`, `ppo.csv`
# (PPO rounds) and `episodes.csv` with their wall-clock column cut, and of
# `eval.jsonl` with `elapsed_s` dropped. Nothing else in a run depends on
# the clock (no time limit is set; `schedule.train_s` budgets are far away).
# Nothing depends on chance either, with one exception: dropout, which
# candle draws from its CPU generator (it cannot be seeded), so the `paper`
# preset, the only one with dropout, runs here with it off.
# TRAINER names the binary (default: a release build of this checkout).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
out="${1:?usage: trainer/identity/run.sh OUT [PRESET ...]}"
shift
presets=("$@")
[ ${#presets[@]} -gt 0 ] || presets=(cpu cpu-rl mappo gnn-ac maddpg qmix dagger paper)
if [ -z "${TRAINER:-}" ]; then
  (cd "$root" && cargo build --release -q -p trainer)
  TRAINER="$root/target/release/trainer"
fi
mkdir -p "$out"
out="$(cd "$out" && pwd)"

# Shrunk alike: 2 teacher episodes, 2 envs, batches of 4 segments of 8
# ticks, 1 evaluation episode per opponent, no wall-clock limit.
common=(--set data.warmup_episodes=2 --set data.envs=2 --set algorithm.batch=32
  --set algorithm.segment=8 --set schedule.eval_episodes=1 --set schedule.time_limit_s=0)
# Per preset: enough updates to pass through each of its phases.
shrink() {
  case "$1" in
    # cloning, two DAgger rounds, then 30 actor-critic updates
    cpu) echo --set data.pretrain_updates=30 --set data.dagger_rounds=2 --set data.dagger_episodes=2 \
      --set data.dagger_updates=20 --updates 100 --eval-every 1000 ;;
    # cloning, two DAgger rounds, then 30 updates of the method's own cloning
    dagger) echo --set data.pretrain_updates=30 --set data.dagger_rounds=2 --set data.dagger_episodes=2 \
      --set data.dagger_updates=20 --updates 100 --eval-every 1000 ;;
    # 100 critic-only updates, then 200 actor-critic updates
    cpu-rl | gnn-ac | maddpg) echo --set algorithm.critic_warmup_updates=100 --updates 300 --eval-every 150 ;;
    # PPO rounds of 2 episodes until 3,000 env steps
    mappo) echo --set ppo.episodes_per_round=2 --set ppo.epochs=1 --set ppo.minibatch_segments=8 \
      --set schedule.env_steps=3000 --eval-every 1000000 ;;
    # value-based updates, targets copied every 50
    qmix) echo --set qmix.target_every=50 --updates 300 --eval-every 150 ;;
    # the paper's sizes: cloning, then 4 actor-critic updates; dropout off,
    # which candle draws from its CPU generator, which cannot be seeded
    paper) echo --set data.pretrain_updates=6 --updates 10 --eval-every 1000 \
      --set model.actor.dropout=0 --set model.opponent.dropout=0 --set critic.temporal.dropout=0 ;;
    *) echo "no shrunk form of preset $1" >&2; return 1 ;;
  esac
}

fingerprint() {
  local run="$1"
  for ck in "$run"/checkpoints/step-*; do
    for f in weights.safetensors trainer.safetensors; do
      echo "$(basename "$ck")/$f $(sha256sum < "$ck/$f" | cut -d' ' -f1)"
    done
  done
  # updates.csv and episodes.csv: the third column is seconds of wall clock
  # (updates) or an env-step count (episodes, kept).
  echo "updates.csv $(cut -d, -f1,2,4- "$run/updates.csv" | sha256sum | cut -d' ' -f1)"
  if [ -f "$run/ppo.csv" ]; then
    echo "ppo.csv $(cut -d, -f1,2,4-11 "$run/ppo.csv" | sha256sum | cut -d' ' -f1)"
  fi
  echo "episodes.csv $(sha256sum < "$run/episodes.csv" | cut -d' ' -f1)"
  echo "eval.jsonl $(python3 -c '
import json, sys
for line in open(sys.argv[1]):
    d = json.loads(line); d.pop("elapsed_s", None); print(json.dumps(d, sort_keys=True))
' "$run/eval.jsonl" | sha256sum | cut -d' ' -f1)"
}

: > "$out/fingerprint.txt"
for p in "${presets[@]}"; do
  rm -rf "${out:?}/$p"
  t0=$(date +%s)
  # shellcheck disable=SC2046
  "$TRAINER" train --preset "$p" --seed 11 --out "$out/$p" --quiet "${common[@]}" $(shrink "$p") \
    > "$out/$p.log" 2>&1 || { echo "$p: trainer failed, see $out/$p.log" >&2; exit 1; }
  { echo "# $p"; fingerprint "$out/$p"; } >> "$out/fingerprint.txt"
  echo "$p: $(( $(date +%s) - t0 )) s" >&2
done
echo "fingerprints in $out/fingerprint.txt" >&2
