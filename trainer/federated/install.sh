#!/usr/bin/env bash
# Puts the pinned Flower (requirements.txt) into its own venv and prints the
# venv's path. Reused while the pinned requirements are unchanged.
#
#   trainer/federated/install.sh            # target/py/flwr-venv
#   PICKET_FLWR_VENV=DIR trainer/federated/install.sh
#
# Exits 3, with the reason on stderr, when python3 is absent (callers that
# may skip then say so).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="${PICKET_FLWR_VENV:-$repo/target/py/flwr-venv}"
if ! command -v python3 >/dev/null 2>&1; then
    echo "federated: python3 is not installed, so Flower cannot run" >&2
    exit 3
fi
stamp="$venv/.picket-requirements"
want="$(sha256sum "$here/requirements.txt" | cut -d' ' -f1)"
if [ ! -x "$venv/bin/flower-superlink" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    echo "federated: creating $venv ($(grep -v '^#' "$here/requirements.txt" | xargs))" >&2
    rm -rf "$venv"
    python3 -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$here/requirements.txt"
    echo "$want" >"$stamp"
fi
echo "$venv"
