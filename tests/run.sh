#!/usr/bin/env bash
# The project's test command (the README's and .ci/run's): every Rust test of
# the workspace, then the independent clients: Python grpcio against the real
# picket-service binary, and the Python mcap reader against a recorded file.
# Each Python check makes its own venv under target/py, or skips with a
# printed reason when python3 is absent. Last, federated training on a real
# Flower SuperLink and SuperNodes (trainer/federated/tests/run.sh).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# Each step's seconds, printed when it ends (where a slow CI run spends them).
start=$SECONDS
mark=$SECONDS
took() {
    echo "tests/run.sh: $1 took $((SECONDS - mark)) s"
    mark=$SECONDS
}

cargo test --workspace
took "cargo test --workspace"
# The binaries the checks below run (picket-service, sim-client, trainer),
# built over the same packages and targets `cargo test --workspace` just
# built, so that they reuse its dependency builds. A build of the three bins
# alone resolves features without the dev-dependencies (proptest turns on
# getrandom's `std`), so it rebuilt candle and its tree: 222 s of a CI run.
cargo build --workspace --bins --tests
took "the binaries' build"
bash tests/python/grpc_client/run.sh target/debug/picket-service
took "the grpcio client"
if [ -f tests/python/mcap/run.sh ]; then
    bash tests/python/mcap/run.sh target/debug/sim-client
    took "the Python mcap reader"
fi
# deploy/: manifests rendered and validated offline, envoy.yaml, the systemd
# unit, the Dockerfile and the Foxglove layout checked, each shipped
# service.toml served by the real binary; then the Python client example.
bash tests/deploy/run.sh target/debug/picket-service
took "deploy/"
bash tests/deploy/python_example.sh target/debug/picket-service
took "the Python client example"
# The learning loop, short: record, upload, learn, push into the running
# service, and fail unless new episodes are answered by the pushed version.
loop_dir=$(mktemp -d /tmp/picket-loop.XXXXXX)
BIN=target/debug RECORD_EPISODES=2 EVAL_EPISODES=1 OPPONENTS=straight-charge \
    PRETRAIN=20 UPDATES=4 PORT_BASE=50190 bash trainer/examples/loop.sh "$loop_dir"
rm -rf "$loop_dir"
took "the learning loop"
# Federated training on Flower: a real SuperLink, 3 SuperNodes with their
# boats' learners and byte-counting relays, 4 rounds with a boat killed in
# round 2 and the ServerApp killed in round 4 (skipped, saying why, without
# python3).
bash trainer/federated/tests/run.sh target/debug
took "federated training"
echo "tests/run.sh: all tests passed in $((SECONDS - start)) s"
