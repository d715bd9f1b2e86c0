#!/usr/bin/env bash
# The Python check of `sim-client record`'s MCAP files: records two files (the
# scripted escort; the learned policy through an in-process service) and reads
# them with the independent Python mcap reader and protobuf decoding.
#
# Usage: tests/python/mcap/run.sh [PATH/TO/sim-client]
#   Without an argument (or $SIM_CLIENT) it builds the debug binary with cargo.
#   The venv lives in $PICKET_MCAP_VENV (default target/py/mcap-venv) and is reused.
# Without python3 (or its venv module) it says why and exits 0.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
cd "$root"

if ! command -v python3 >/dev/null 2>&1; then
    echo "mcap python check: skipped, python3 is not installed"
    exit 0
fi
if ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then
    echo "mcap python check: skipped, python3 has no venv/ensurepip module (Debian: apt-get install python3-venv)"
    exit 0
fi

bin="${1:-${SIM_CLIENT:-}}"
if [ -z "$bin" ]; then
    echo "mcap python check: building sim-client (debug)"
    cargo build -q -p sim-client
    bin="${CARGO_TARGET_DIR:-$root/target}/debug/sim-client"
fi
[ -x "$bin" ] || { echo "mcap python check: no sim-client binary at $bin"; exit 1; }

venv="${PICKET_MCAP_VENV:-$root/target/py/mcap-venv}"
if ! "$venv/bin/python" -c 'import mcap, mcap_protobuf, google.protobuf' >/dev/null 2>&1; then
    echo "mcap python check: creating $venv"
    rm -rf "$venv"
    mkdir -p "$(dirname "$venv")"
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --disable-pip-version-check mcap==1.6.0 mcap-protobuf-support==0.6.0 protobuf
fi

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

"$bin" record --out "$tmp/scripted.mcap" --controller scripted --episodes 2 \
    --opponent straight-charge,pack --max-ticks 150 --no-progress
"$venv/bin/python" "$here/check_mcap.py" "$tmp/scripted.mcap" --episodes 2 --controller scripted

"$bin" record --out "$tmp/policy.mcap" --spawn --checkpoint "$root/checkpoints/default" \
    --episodes 1 --opponent adaptive --max-ticks 40 --no-progress
"$venv/bin/python" "$here/check_mcap.py" "$tmp/policy.mcap" --episodes 1 --controller policy

echo "mcap python check: passed"
