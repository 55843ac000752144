#!/usr/bin/env bash
# Realtime decoupling, measured side by side: the fast path's latency with the slow encoder switched
# off, and with it made 2 s slower per encode (VGGT cpu_small + --extra-delay-ms 2000), same machine,
# same settings, one run after the other. Prints the per-stage HDR tables of both runs.
# usage: perf/decoupling.sh [FRAMES]   (default 200 frames at 10 Hz = 20 s per run)
set -euo pipefail
cd "$(dirname "$0")/.."
frames=${1:-200}
cargo build --release -q -p r3dp-services -p r3dp-perf
B=target/release
run() { # name, slow-encoder extra args ("off" = no slow encoder)
    local name=$1 slow=$2 ns="dec-$1-$$" out="runs/decoupling/$1"
    rm -rf "$out"; mkdir -p "$out"
    local args=(--namespace "$ns" --mode realtime --tau 8 --rate-hz 10 --out "$out")
    local pids=() subs=2
    if [ "$slow" != off ]; then
        RAYON_NUM_THREADS=1 "$B/slow-encoder" "${args[@]}" $slow > "$out/slow-encoder.log" 2>&1 & pids+=($!); subs=3
    fi
    for s in fast-encoder fuser policy; do
        RAYON_NUM_THREADS=1 "$B/$s" "${args[@]}" > "$out/$s.log" 2>&1 & pids+=($!)
    done
    "$B/camera" "${args[@]}" --frames "$frames" --wait-subscribers "$subs" > "$out/camera.log" 2>&1
    sleep 1
    kill -TERM "${pids[@]}"; wait "${pids[@]}" || true
    rm -f "$out"/camera.json # the camera's action latency only
}
run off off
run slow "--extra-delay-ms 2000"
"$B/r3dp-perf" summary runs/decoupling/off/*.json runs/decoupling/slow/*.json
grep -h "produced\|dropped\|rebased" runs/decoupling/*/*.log
