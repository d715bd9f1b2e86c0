#!/usr/bin/env bash
# One swarm paced at 5 Hz (then flat out), measured by the independent
# Python grpcio client (tests/python/grpc_client/paced.py; after the `Act`
# rows, `Check` rows: the same pacing with grpc.health.v1 Health/Check, the
# floor this client and the transport put under every call), against each
# picket-service binary given, in turn, ROUNDS times alternating, all on
# the same checkpoint:
#
#   service/benches/paced/run.sh CHECKPOINT LABEL=BINARY[,ARG...] [LABEL=BINARY[,ARG...] ...]
#
# where each ARG after the binary is passed to its `serve` (for example
# `bf16=target/release/picket-service,--weight-precision,bf16`), except
# `client:FLAG`, which goes to the client instead (for example
# `attention=target/release/picket-service,client:--attention`: every `Act`
# asks for the policy's attention; `tasked=...,client:--tasking`: every
# `Act` carries a fleet planner's tasking).
# TICKS (default 500) calls per phase. The venv is the client test's
# (target/py/grpc-client-venv, made by tests/python/grpc_client/run.sh).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
client="$repo/tests/python/grpc_client"
checkpoint="$1"
shift
venv="${PICKET_GRPC_VENV:-$repo/target/py/grpc-client-venv}"
py="$venv/bin/python"
[ -x "$py" ] || { echo "no venv at $venv: run tests/python/grpc_client/run.sh first" >&2; exit 1; }
work="$(mktemp -d)"
trap 'kill "${pid:-}" 2>/dev/null || true; rm -rf "$work"' EXIT
"$py" -m grpc_tools.protoc -I "$repo/proto" -I "$client/protos" \
    --python_out="$work" --grpc_python_out="$work" \
    picket/policy/v1/policy.proto grpc_health/v1/health.proto grpc_reflection/v1/reflection.proto
echo "load average: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "| binary | phase | calls | p50 ms | p90 ms | p99 ms | p99.9 ms | max ms | server_compute p50 ms | modes |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for _round in $(seq 1 "${ROUNDS:-2}"); do
    for pair in "$@"; do
        label="${pair%%=*}"
        IFS=, read -r -a argv <<< "${pair#*=}"
        bin="${argv[0]}"
        serve_args=() client_args=()
        for arg in "${argv[@]:1}"; do
            case "$arg" in
                client:*) client_args+=("${arg#client:}") ;;
                *) serve_args+=("$arg") ;;
            esac
        done
        port=$(( 40000 + RANDOM % 20000 ))
        env -u PICKET_CONFIG "$bin" serve --listen "127.0.0.1:$port" --checkpoint "$checkpoint" ${serve_args[@]+"${serve_args[@]}"} \
            > "$work/service.log" 2>&1 &
        pid=$!
        PICKET_TEST_CHECKPOINT="$checkpoint" PYTHONPATH="$work:$client" "$py" "$client/paced.py" \
            --target "127.0.0.1:$port" --label "$label" --ticks "${TICKS:-500}" ${client_args[@]+"${client_args[@]}"}
        kill -TERM "$pid"; wait "$pid" || true
    done
done
echo "load average: $(cut -d' ' -f1-3 /proc/loadavg)"
