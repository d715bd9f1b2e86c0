# shellcheck shell=bash
# Shell helpers shared by tests/deploy/run.sh and tests/deploy/python_example.sh
# (sourced, not run): a venv pinned to a requirement list, and the real
# picket-service started on a kernel-chosen loopback port.

# ensure_venv VENV "REQ REQ ...": (re)creates VENV unless it was made for
# exactly these requirements.
ensure_venv() {
    local venv="$1" requirements="$2" stamp="$1/.picket-requirements"
    if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$requirements" ]; then
        echo "creating $venv ($requirements)"
        rm -rf "$venv"
        mkdir -p "$(dirname "$venv")"
        python3 -m venv "$venv"
        # shellcheck disable=SC2086 # the requirement list splits on purpose
        "$venv/bin/python" -m pip install --quiet --disable-pip-version-check $requirements
        echo "$requirements" >"$stamp"
    fi
}

# launch_service LOG BINARY ARGS...: starts `BINARY serve ARGS... --listen
# 127.0.0.1:0` (the kernel picks the port, so no probe-then-bind race) with
# no PICKET_* settings inherited, its output in LOG, and sets server_pid.
launch_service() {
    local log="$1" bin="$2"
    shift 2
    env -u PICKET_CONFIG -u PICKET_LISTEN -u PICKET_CHECKPOINT -u PICKET_METRICS_LISTEN \
        -u PICKET_ADMIN_LISTEN -u PICKET_ADMIN_TOKEN_FILE -u PICKET_ADMIN_TOKEN NO_COLOR=1 \
        "$bin" serve "$@" --listen 127.0.0.1:0 >"$log" 2>&1 &
    server_pid=$!
}

# await_line LOG PATTERN: prints the first line of LOG holding PATTERN once
# there is one (polling every 10 ms, up to 120 s); prints nothing if the
# service exits first or the time runs out.
await_line() {
    local log="$1" pattern="$2" line=""
    for _ in $(seq 1 12000); do
        line="$(grep -m1 "$pattern" "$log" || true)"
        if [ -n "$line" ] || ! kill -0 "$server_pid" 2>/dev/null; then
            break
        fi
        sleep 0.01
    done
    printf '%s' "$line"
}

# start_service LOG BINARY ARGS...: launch_service, then waits for its
# "serving" line (written once the inference workers are warm) and sets
# server_pid and server_port. Returns 1 (log on stderr) if it exits first.
start_service() {
    local log="$1" bin="$2" line=""
    launch_service "$@"
    line="$(await_line "$log" 'serving picket.policy.v1.PolicyService')"
    server_port="$(printf '%s' "$line" | sed -n 's/.*addr=127\.0\.0\.1:\([0-9][0-9]*\).*/\1/p')"
    if [ -z "$server_port" ]; then
        shift 2
        echo "picket-service did not start serving ($bin serve $* --listen 127.0.0.1:0):" >&2
        cat "$log" >&2
        return 1
    fi
}

# stop_service: SIGTERM, wait; returns the exit status of the service.
stop_service() {
    local rc=0
    kill -TERM "$server_pid" 2>/dev/null || true
    wait "$server_pid" || rc=$?
    server_pid=""
    return "$rc"
}

# kill_service: for EXIT traps.
kill_service() {
    if [ -n "${server_pid:-}" ] && kill -0 "$server_pid" 2>/dev/null; then
        kill -KILL "$server_pid" 2>/dev/null || true
        wait "$server_pid" 2>/dev/null || true
    fi
}

# preflight NAME SERVICE: skips the calling script (exit 0, reason printed)
# without python3; fails it without the venv module or the service binary.
preflight() {
    local name="$1" service="$2"
    if ! command -v python3 >/dev/null 2>&1; then
        echo "$name: skipped: python3 is not installed, so this Python check cannot run"
        exit 0
    fi
    if ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then
        echo "$name: python3 has no venv/ensurepip module (Debian: apt-get install python3-venv)" >&2
        exit 1
    fi
    if [ ! -x "$service" ]; then
        echo "$name: $service is not an executable picket-service (cargo build -p service --bin picket-service)" >&2
        exit 1
    fi
}

# setup_work NAME: a scratch directory in $work, removed (and any service
# started here killed) when the script exits.
setup_work() {
    work="$(mktemp -d "${TMPDIR:-/tmp}/picket-$1.XXXXXX")"
    server_pid=""
    trap 'kill_service; rm -rf "$work"' EXIT
    trap 'exit 130' INT TERM
}
