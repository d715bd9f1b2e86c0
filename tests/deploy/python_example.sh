#!/usr/bin/env bash
# The test of examples/python: stubs generated from
# proto/picket/policy/v1/policy.proto with grpcio-tools, the real
# picket-service on a kernel-chosen loopback port serving checkpoints/default,
# and examples/python/episode.py run against it (one episode of Act calls,
# then EndEpisode). Any error fails the test.
#
#   tests/deploy/python_example.sh [PATH_TO_picket-service]
#
# Default binary: target/debug/picket-service. The venv lives in
# target/py/python-example-venv (PICKET_EXAMPLE_VENV overrides). Without
# python3 the test is skipped (exit 0, reason printed).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
service="${1:-$repo/target/debug/picket-service}"
venv="${PICKET_EXAMPLE_VENV:-$repo/target/py/python-example-venv}"

# shellcheck source=tests/deploy/lib.sh
source "$here/lib.sh"
preflight "python example" "$service"

ensure_venv "$venv" "$(tr '\n' ' ' <"$repo/examples/python/requirements.txt" | sed 's/ *$//')"
py="$venv/bin/python"

setup_work python-example

mkdir -p "$work/gen"
"$py" -m grpc_tools.protoc -I "$repo/proto" --python_out="$work/gen" --grpc_python_out="$work/gen" \
    picket/policy/v1/policy.proto
start_service "$work/server.log" "$service" --checkpoint "$repo/checkpoints/default"
echo "python example: picket-service on 127.0.0.1:$server_port"

status=0
# A generous deadline: CI machines are shared; the server budget stays 150 ms.
PYTHONPATH="$work/gen" "$py" "$repo/examples/python/episode.py" \
    --target "127.0.0.1:$server_port" --deadline-ms 2000 || status=$?
rc=0
stop_service || rc=$?
if [ "$status" != 0 ] || [ "$rc" != 0 ]; then
    echo "python example: FAIL (client exit $status, service exit $rc); server log:" >&2
    tail -n 50 "$work/server.log" >&2
    exit 1
fi
echo "python example: passed"
