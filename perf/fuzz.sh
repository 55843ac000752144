#!/usr/bin/env bash
# The long fuzz run (issue #19): every parser of outside data (wire headers, MCAP episodes and
# sessions, pipeline/supervisor/training configs, safetensors checkpoints) against structured random
# inputs, CASES per parser (default 20000), seeded (R3DP_FUZZ_SEED, default 0: the CI seed — pass
# another to explore new cases). CI runs the same suite at 200 cases per parser.
# Prints "fuzz <parser>: N cases in T s, no crash" per parser; a crash fails with the shrunk input.
# usage: perf/fuzz.sh [CASES] [SEED]
set -euo pipefail
cd "$(dirname "$0")/.."
export R3DP_FUZZ_CASES=${1:-20000}
export R3DP_FUZZ_SEED=${2:-0}
cargo test --release -p r3dp-tests --test fuzz -- --test-threads 1 --nocapture 2>&1 \
  | grep -oE "fuzz [a-z0-9.-]+: .*|test result.*|panicked.*"
