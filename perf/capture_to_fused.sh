#!/usr/bin/env bash
# The paper's latency metric with the trained bundle: capture → fused feature (the fuser's end to
# end: camera send to the fused embedding, so TFPNet or VGGT, the ResNet and MVFF are all in it),
# for realtime and inline (the paper's set-up) at τ = 1, 2, 4, 8, 16, one run after the other on one
# machine: `r3dp eval policy --live configs/default.toml` (the shipped R3DP pick-place bundle, chunk
# execution, 4 executed steps) for EPISODES simulator episodes per cell from SEED. Prints one
# markdown row per cell from the run's HDR histograms (summary.txt): capture → fused mean / p50 /
# p99, the fast encoder's R3DF alone, the success of those episodes. Inline at τ = 1 runs the
# DP+VGGT+MVFF bundle (VGGT on every frame is that variant).
# usage: perf/capture_to_fused.sh [EPISODES] [SEED]   (default 10 episodes from seed 919500)
set -euo pipefail
cd "$(dirname "$0")/.."
episodes=${1:-10}
seed=${2:-919500}
cargo build --release -q -p r3dp
B=target/release/r3dp
echo "| mode | τ | capture → fused mean | p50 | p99 | R3DF alone p50 | p99 | observations | success |"
echo "|---|---|---|---|---|---|---|---|---|"
for mode in realtime inline; do
    for tau in 1 2 4 8 16; do
        out="runs/capture-to-fused/$mode-tau$tau"
        rm -rf "$out"; mkdir -p "$(dirname "$out")"
        # Inline at τ = 1 is VGGT on every frame, no TFPNet: the DP+VGGT+MVFF variant, whose bundle
        # the naive row runs (the R3DP bundle refuses it).
        bundle=()
        if [ "$mode" = inline ] && [ "$tau" = 1 ]; then
            bundle=(--checkpoint checkpoints/policy-dp-vggt-mvff-pick-place.safetensors)
        fi
        "$B" eval policy --live configs/default.toml --mode "$mode" --tau "$tau" "${bundle[@]}" \
            --episodes "$episodes" --seed-start "$seed" --namespace "c2f-$mode-$tau-$$" \
            --out "$out" > "$out.log" 2>&1 || { echo "| $mode | $tau | failed: see $out.log |"; continue; }
        # summary.txt columns: stage unit count p50 p90 p99 p99.9 max mean (value and unit each).
        awk -v mode="$mode" -v tau="$tau" '
            $1 == "fuser.end_to_end" { n = $3; p50 = $4 " " $5; p99 = $8 " " $9; mean = $14 " " $15 }
            $1 == "fast_encoder.end_to_end" { r50 = $4 " " $5; r99 = $8 " " $9 }
            /^episodes/ { sub(/.*solved — /, ""); sub(/ \(Wilson.*/, ""); ok = $0 }
            END { printf "| %s | %d | %s | %s | %s | %s | %s | %s | %s |\n", mode, tau, mean, p50, p99, r50, r99, n, ok }
        ' "$out/summary.txt"
    done
done
