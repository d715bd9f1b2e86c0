#!/usr/bin/env bash
# The independent Python client test of picket-service: grpcio stubs generated
# from proto/picket/policy/v1/policy.proto (and the standard health and
# reflection protos beside this script) drive the real binary over loopback.
#
#   tests/python/grpc_client/run.sh [PATH_TO_picket-service]
#
# Default binary: target/release/picket-service (cargo build --release -p service).
# The venv lives in target/py/grpc-client-venv (PICKET_GRPC_VENV overrides) and
# is reused while its pinned requirements are unchanged; generated code goes to
# a temporary directory. The checkpoint served is checkpoints/default
# (PICKET_TEST_CHECKPOINT overrides). Without python3 the test is skipped
# (exit 0, reason printed); every other problem fails it.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
service="${1:-$repo/target/release/picket-service}"
checkpoint="${PICKET_TEST_CHECKPOINT:-$repo/checkpoints/default}"
venv="${PICKET_GRPC_VENV:-$repo/target/py/grpc-client-venv}"
requirements="grpcio==1.86.0 grpcio-tools==1.86.0 protobuf"

if ! command -v python3 >/dev/null 2>&1; then
    echo "grpc_client: skipped: python3 is not installed, so the Python client test cannot run"
    exit 0
fi
if [ ! -x "$service" ]; then
    echo "grpc_client: $service is not an executable picket-service (cargo build --release -p service)" >&2
    exit 1
fi

stamp="$venv/.picket-requirements"
if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$requirements" ]; then
    echo "grpc_client: creating $venv ($requirements)"
    rm -rf "$venv"
    python3 -m venv "$venv"
    # shellcheck disable=SC2086 # the requirement list splits on purpose
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check $requirements
    echo "$requirements" >"$stamp"
fi
py="$venv/bin/python"

work="$(mktemp -d "${TMPDIR:-/tmp}/picket-grpc-client.XXXXXX")"
server_pid=""
cleanup() {
    if [ -n "$server_pid" ] && kill -0 "$server_pid" 2>/dev/null; then
        kill -TERM "$server_pid" 2>/dev/null || true
        wait "$server_pid" 2>/dev/null || true
    fi
    rm -rf "$work"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

gen="$work/gen"
mkdir -p "$gen"
"$py" -m grpc_tools.protoc -I "$repo/proto" -I "$here/protos" \
    --python_out="$gen" --grpc_python_out="$gen" \
    picket/policy/v1/policy.proto grpc_health/v1/health.proto grpc_reflection/v1/reflection.proto

# Start the server on a free loopback port; another process may take the port
# between the probe and the bind, so a failed bind is retried on a new port.
log="$work/server.log"
port=""
for attempt in 1 2 3; do
    port="$("$py" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()')"
    env -u PICKET_CONFIG -u PICKET_LISTEN -u PICKET_CHECKPOINT -u PICKET_METRICS_LISTEN \
        "$service" serve --listen "127.0.0.1:$port" --checkpoint "$checkpoint" >"$log" 2>&1 &
    server_pid=$!
    # Wait for its "serving" line or its exit (readiness is then checked
    # through grpc.health.v1 by the client itself).
    for _ in $(seq 1 1200); do
        if grep -q "serving" "$log" || ! kill -0 "$server_pid" 2>/dev/null; then
            break
        fi
        sleep 0.1
    done
    if kill -0 "$server_pid" 2>/dev/null; then
        break
    fi
    wait "$server_pid" 2>/dev/null || true
    server_pid=""
    if ! grep -q "cannot listen" "$log" || [ "$attempt" = 3 ]; then
        echo "grpc_client: picket-service did not start:" >&2
        cat "$log" >&2
        exit 1
    fi
done

status=0
PICKET_TEST_CHECKPOINT="$checkpoint" PYTHONPATH="$gen" "$py" "$here/test_client.py" --target "127.0.0.1:$port" --server-pid "$server_pid" || status=$?
if [ "$status" != 0 ]; then
    echo "grpc_client: server log:" >&2
    tail -n 50 "$log" >&2
fi
exit "$status"
