#!/usr/bin/env bash
# The offline test of deploy/: renders the Kustomize base, both overlays and
# the load-test Job with the real kustomize (kubectl's built-in, or a
# `kustomize` binary), validates every object against the Kubernetes schemas
# in strict mode (kubernetes-validate from PyPI), checks envoy.yaml (and
# parses it as Envoy's Bootstrap message with envoy-data-plane), the systemd
# unit, the Dockerfile and the Foxglove layout (check_deploy.py), and
# starts the real picket-service with each shipped service.toml.
#
#   tests/deploy/run.sh [PATH_TO_picket-service]
#
# Default binary: target/debug/picket-service. The venv lives in
# target/py/deploy-venv (PICKET_DEPLOY_VENV overrides). Without python3 the
# test is skipped (exit 0, reason printed); every other problem fails it,
# including the absence of kustomize. systemd-analyze (verify, and the
# offline security score) runs where it is installed and is reported as not
# run where it is not. No container engine is used: the Dockerfile is checked
# statically (see deploy/README.md for what that does and does not prove).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
service="${1:-$repo/target/debug/picket-service}"
venv="${PICKET_DEPLOY_VENV:-$repo/target/py/deploy-venv}"
requirements="kubernetes-validate==1.37.0 pyyaml==6.0.3 envoy-data-plane==2.2.0 dockerfile==3.4.0"

# shellcheck source=tests/deploy/lib.sh
source "$here/lib.sh"
preflight "deploy" "$service"
if command -v kubectl >/dev/null 2>&1 && kubectl kustomize --help >/dev/null 2>&1; then
    kustomize=(kubectl kustomize)
    echo "deploy: rendering with kubectl kustomize ($(kubectl version --client 2>/dev/null | grep -i kustomize | tr -d '\n'))"
elif command -v kustomize >/dev/null 2>&1; then
    kustomize=(kustomize build)
    echo "deploy: rendering with $(kustomize version 2>/dev/null | head -n1)"
else
    echo "deploy: FAIL: no kustomize found (kubectl with its built-in kustomize, or a kustomize binary); the manifests cannot be rendered" >&2
    exit 1
fi

ensure_venv "$venv" "$requirements"
py="$venv/bin/python"

setup_work deploy

# Render. prod takes its admin token from a file the operator supplies (and
# git ignores): render a copy of deploy/k8s with a throwaway token.
mkdir -p "$work/rendered"
"${kustomize[@]}" "$repo/deploy/k8s/base" >"$work/rendered/base.yaml"
"${kustomize[@]}" "$repo/deploy/k8s/overlays/dev" >"$work/rendered/dev.yaml"
"${kustomize[@]}" "$repo/deploy/k8s/load-test" >"$work/rendered/load-test.yaml"
cp -r "$repo/deploy/k8s" "$work/k8s"
rm -f "$work/k8s/overlays/prod/admin-token"
"$py" -c 'import secrets; print(secrets.token_urlsafe(32), end="")' >"$work/k8s/overlays/prod/admin-token"
"${kustomize[@]}" "$work/k8s/overlays/prod" >"$work/rendered/prod.yaml"
for f in base dev prod load-test; do
    echo "deploy: rendered $f: $(grep -c '^kind:' "$work/rendered/$f.yaml") objects"
done

env -u PICKET_CONFIG "$service" serve --help >"$work/serve-help.txt"
(cd "$repo" && cargo metadata --no-deps --format-version 1 --offline) >"$work/metadata.json"

"$py" "$here/check_deploy.py" --repo "$repo" --rendered "$work/rendered" \
    --serve-help "$work/serve-help.txt" --cargo-metadata "$work/metadata.json" \
    --k8s-versions 1.30.0,1.37.0

# drains LOG WHAT: SIGTERM the service started last and expect a clean drain
# (exit 0); else fail, saying WHAT it was doing, with its log.
drains() {
    local log="$1" what="$2" rc=0
    stop_service || rc=$?
    if [ "$rc" != 0 ]; then
        echo "deploy: FAIL: picket-service $what exited $rc on SIGTERM:" >&2
        cat "$log" >&2
        exit 1
    fi
}

# Each shipped service.toml is accepted by the real binary (deny_unknown_fields,
# validate()): start it with the file, on loopback ports and the repository's
# checkpoint (the file's own paths are the container's and the boat's), wait
# until it serves, then SIGTERM and expect a clean drain.
accepts_config() {
    local toml="$1"
    start_service "$work/serve.log" "$service" --config "$toml" \
        --metrics-listen 127.0.0.1:0 --checkpoint "$repo/checkpoints/default" || {
        echo "deploy: FAIL: picket-service refused $toml" >&2
        exit 1
    }
    drains "$work/serve.log" "serving with $toml"
    echo "deploy: picket-service serves with ${toml#"$repo"/} (port $server_port) and drains on SIGTERM"
}
accepts_config "$repo/deploy/k8s/base/service.toml"
accepts_config "$repo/deploy/systemd/service.toml"

# A SIGTERM in the middle of the start (the checkpoint loaded, the workers
# still warming up) drains the service that has not served yet: exit 0. A
# Pod deleted while it starts gets one, and so did this check's first form
# when a loaded machine made the warm-up slow: the handler was installed
# after the start, so the default action killed it (exit 143).
terminated_while_starting() {
    local log="$work/start-term.log"
    launch_service "$log" "$service" --config "$repo/deploy/k8s/base/service.toml" \
        --metrics-listen 127.0.0.1:0 --checkpoint "$repo/checkpoints/default"
    if [ -z "$(await_line "$log" 'model loaded')" ]; then
        echo "deploy: FAIL: picket-service did not load its checkpoint:" >&2
        cat "$log" >&2
        exit 1
    fi
    drains "$log" "starting (its checkpoint loaded)"
    echo "deploy: picket-service drains on a SIGTERM during its start (sent on its 'model loaded' line)"
}
terminated_while_starting
# The rendered dev ConfigMap's file, as the pod would read it.
"$py" - "$work/rendered/dev.yaml" "$work/dev-service.toml" <<'EOF'
import sys, yaml
docs = [d for d in yaml.safe_load_all(open(sys.argv[1])) if d]
cm = next(d for d in docs if d["kind"] == "ConfigMap" and "service.toml" in d.get("data", {}))
open(sys.argv[2], "w").write(cm["data"]["service.toml"])
EOF
accepts_config "$work/dev-service.toml"

# systemd's own checks of the units, in a scratch root holding each unit,
# its binary at its ExecStart path and this machine's stock units: the
# policy service, and federated training's boat side (the learner, and
# Flower's SuperNode from the pinned venv of trainer/federated/install.sh).
if command -v systemd-analyze >/dev/null 2>&1 && [ -d /lib/systemd/system ]; then
    root="$work/sdroot"
    mkdir -p "$root/usr/local/bin" "$root/opt/flwr/bin" "$root/etc/systemd/system" "$root/usr/lib/systemd"
    cp "$service" "$root/usr/local/bin/picket-service"
    cp "$(dirname "$service")/trainer" "$root/usr/local/bin/trainer"
    units=(picket-service picket-edge)
    if flwr_venv="$("$repo/trainer/federated/install.sh")"; then
        cp "$flwr_venv/bin/flower-supernode" "$root/opt/flwr/bin/"
        units+=(picket-supernode)
    else
        echo "deploy: picket-supernode.service not verified: no Flower venv (python3 absent)"
    fi
    cp -r /lib/systemd/system "$root/usr/lib/systemd/"
    for unit in "${units[@]}"; do
        cp "$repo/deploy/systemd/$unit.service" "$root/etc/systemd/system/"
        systemd-analyze verify --root="$root" --man=no "/etc/systemd/system/$unit.service"
        echo "deploy: systemd-analyze verify $unit: passed"
        systemd-analyze security --offline=yes --root="$root" --threshold=20 \
            "/etc/systemd/system/$unit.service" >"$work/security.txt" 2>&1 || {
            cat "$work/security.txt" >&2
            echo "deploy: FAIL: systemd-analyze security rates $unit worse than 2.0" >&2
            exit 1
        }
        echo "deploy: systemd-analyze security $unit: $(grep 'Overall exposure' "$work/security.txt")"
    done
else
    echo "deploy: systemd-analyze not installed: the units were checked by check_deploy.py only (systemd's verify and security score not run)"
fi

if [ "${PICKET_DOCKER_BUILD:-0}" = 1 ]; then
    docker build -f "$repo/deploy/Dockerfile" -t picket:0.1.0 "$repo"
    docker build -f "$repo/deploy/Dockerfile.federated" -t picket-federated:0.1.0 "$repo"
else
    echo "deploy: the image was not built (no container engine here; PICKET_DOCKER_BUILD=1 builds it where one runs)"
fi
echo "deploy: passed"
