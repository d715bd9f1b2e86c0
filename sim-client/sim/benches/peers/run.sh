#!/usr/bin/env bash
# Simulator speed side by side with its peers, in one invocation:
#   PettingZoo waterworld_v4, 4 pursuers, random actions, parallel API, no render;
#   VMAS navigation, 4 agents x 1024 envs, CPU, 1 torch thread (optional);
#   our `sim` 4v3 (`cargo run --release -p sim --example speed -- 5`).
# Rounds are interleaved (peer, sim, peer, sim, ...) so background load hits
# every case alike; the table quotes medians over the rounds.
#
# usage: sim-client/sim/benches/peers/run.sh [--no-vmas]
# env:   RUNS (rounds, default 3), PEER_SECS (seconds per Python case, default 10),
#        SIM_SECS (seconds per sim case, default 5)
#
# Python environments live under target/py/ (not committed):
#   target/py/peers-venv   pettingzoo[sisl]==1.25.0, pymunk<7, box2d-py built with swig
#   target/py/vmas-site    vmas==1.5.2 (+ gym, pyglet<=1.5.27, six) installed with --target,
#                          used on top of an existing target/py/torch-venv (torch is a 3.5 GB
#                          download, so this script never installs torch; VMAS is skipped
#                          when that venv has none).
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../../../.." && pwd)"
cd "$ROOT"

RUNS="${RUNS:-3}"
PEER_SECS="${PEER_SECS:-10}"
SIM_SECS="${SIM_SECS:-5}"
WANT_VMAS=1
for arg in "$@"; do
  case "$arg" in
    --no-vmas) WANT_VMAS=0 ;;
    *) echo "unknown argument: $arg" >&2; exit 2 ;;
  esac
done

PEERS_VENV="$ROOT/target/py/peers-venv"
TORCH_VENV="$ROOT/target/py/torch-venv"
VMAS_SITE="$ROOT/target/py/vmas-site"

# --- environments ----------------------------------------------------------
if ! "$PEERS_VENV/bin/python" -c "from pettingzoo.sisl import waterworld_v4" 2>/dev/null; then
  echo "== creating $PEERS_VENV" >&2
  python3 -m venv "$PEERS_VENV"
  # box2d-py's setup.py calls `swig` from PATH: put the venv's bin first.
  (
    export PATH="$PEERS_VENV/bin:$PATH"
    pip install -q swig setuptools wheel
    pip install -q --no-build-isolation box2d-py==2.3.8
    pip install -q "pettingzoo[sisl]==1.25.0" "pymunk<7"
  ) >&2
fi

HAVE_VMAS=0
if [[ $WANT_VMAS == 1 ]] && "$TORCH_VENV/bin/python" -c "import torch" 2>/dev/null; then
  if ! PYTHONPATH="$VMAS_SITE" "$TORCH_VENV/bin/python" -c "import vmas" 2>/dev/null; then
    echo "== installing vmas==1.5.2 into $VMAS_SITE (torch venv left untouched)" >&2
    "$TORCH_VENV/bin/pip" install -q --no-deps --target "$VMAS_SITE" \
      vmas==1.5.2 "pyglet<=1.5.27" gym==0.26.2 gym-notices==0.0.8 cloudpickle six >&2
  fi
  HAVE_VMAS=1
elif [[ $WANT_VMAS == 1 ]]; then
  echo "== no torch in $TORCH_VENV: VMAS skipped" >&2
fi

echo "== building the speed example (not timed)" >&2
cargo build --release -q -p sim --example speed >&2

# --- measurements ----------------------------------------------------------
echo "# machine: $(nproc) cores, $(uname -srm)"
echo "# RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-unset} (sim is single-threaded)"
echo "# load before: $(uptime)"

WW_E=(); WW_A=(); VM_E=(); VM_A=(); S1_E=(); S1_A=(); SV_E=(); SV_A=()
result() { awk '/^RESULT/ {print $2, $3}'; }
for r in $(seq 1 "$RUNS"); do
  echo "## round $r/$RUNS (load: $(cut -d' ' -f1-3 /proc/loadavg))"
  out="$("$PEERS_VENV/bin/python" "$HERE/waterworld.py" "$PEER_SECS" 4)"
  echo "$out" | grep -v '^RESULT'
  read -r e a < <(echo "$out" | result); WW_E+=("$e"); WW_A+=("$a")

  out="$(cargo run --release -q -p sim --example speed -- "$SIM_SECS" 2>/dev/null)"
  echo "$out" | grep '^| single env\|^| VecEnv'
  # | case | env-steps/s | agent-steps/s |
  read -r e a < <(echo "$out" | awk -F'|' '/^\| single env/ {gsub(/ /,""); print $3, $4}')
  S1_E+=("$e"); S1_A+=("$a")
  read -r e a < <(echo "$out" | awk -F'|' '/^\| VecEnv/ {gsub(/ /,""); print $3, $4}')
  SV_E+=("$e"); SV_A+=("$a")

  if [[ $HAVE_VMAS == 1 ]]; then
    out="$(PYTHONPATH="$VMAS_SITE" "$TORCH_VENV/bin/python" "$HERE/vmas_nav.py" "$PEER_SECS" 1024 4 2>/dev/null)"
    echo "$out" | grep -v '^RESULT'
    read -r e a < <(echo "$out" | result); VM_E+=("$e"); VM_A+=("$a")
  fi
done
echo "# load after: $(uptime)"

median() { printf '%s\n' "$@" | sort -g | awk '{v[NR]=$1} END {if (NR%2) print v[(NR+1)/2]; else print (v[NR/2]+v[NR/2+1])/2}'; }
ratio() { awk -v a="$1" -v b="$2" 'BEGIN {r = a / b; printf (r < 20 ? "%.1fx" : "%.0fx"), r}'; }
num() { awk -v a="$1" 'BEGIN {printf "%.0f", a}'; }

ww_e=$(median "${WW_E[@]}"); ww_a=$(median "${WW_A[@]}")
s1_e=$(median "${S1_E[@]}"); s1_a=$(median "${S1_A[@]}")
sv_e=$(median "${SV_E[@]}"); sv_a=$(median "${SV_A[@]}")

echo
echo "### medians of $RUNS rounds (1 core each; ${PEER_SECS} s per Python case, ${SIM_SECS} s per sim case)"
echo "| simulator | env-steps/s | agent-steps/s |"
echo "|---|---|---|"
echo "| PettingZoo waterworld_v4, 4 pursuers, 1 env | $(num "$ww_e") | $(num "$ww_a") |"
if [[ $HAVE_VMAS == 1 ]]; then
  vm_e=$(median "${VM_E[@]}"); vm_a=$(median "${VM_A[@]}")
  echo "| VMAS 1.5.2 navigation, 4 agents, x1024 envs, 1 torch thread | $(num "$vm_e") | $(num "$vm_a") |"
fi
echo "| sim 4v3, single env (4 escorts) | $(num "$s1_e") | $(num "$s1_a") |"
echo "| sim 4v3, VecEnv x1024 (4 escorts) | $(num "$sv_e") | $(num "$sv_a") |"
echo
echo "| ratio | env-steps/s | agent-steps/s |"
echo "|---|---|---|"
echo "| sim single env / waterworld | $(ratio "$s1_e" "$ww_e") | $(ratio "$s1_a" "$ww_a") |"
echo "| sim x1024 / waterworld | $(ratio "$sv_e" "$ww_e") | $(ratio "$sv_a" "$ww_a") |"
if [[ $HAVE_VMAS == 1 ]]; then
  echo "| sim x1024 / VMAS x1024 | $(ratio "$sv_e" "$vm_e") | $(ratio "$sv_a" "$vm_a") |"
  echo "| sim single env / VMAS x1024 | $(ratio "$s1_e" "$vm_e") | $(ratio "$s1_a" "$vm_a") |"
fi
