#!/usr/bin/env bash
# Fuzzes request validation and the observation encoding, each target for
# FUZZ_SECONDS (default 600) on one core. Needs the nightly toolchain and
# cargo-fuzz (`rustup toolchain install nightly`, `cargo install cargo-fuzz`).
# Seeds come from `service/examples/fuzz_seeds.rs`; a crash is written to fuzz/artifacts/<target>/
# and the script exits non-zero; turn each crash into a regression test.
set -euo pipefail
cd "$(dirname "$0")"
secs="${FUZZ_SECONDS:-600}"
targets=("${@:-act_request observation_encoding}")
(cd .. && cargo run -q -p service --example fuzz_seeds)
for t in ${targets[*]}; do
    echo "== $t for ${secs}s"
    cargo +nightly fuzz run "$t" "corpus/$t" -- \
        -max_total_time="$secs" -rss_limit_mb=4096 -print_final_stats=1
done
