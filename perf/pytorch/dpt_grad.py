"""PyTorch side of `r3dp-perf dpt-grad`: the official VGGT DPT head's gradients in f32 and f64.

Reads the io file `r3dp-perf dpt-grad` wrote (the head's weights with official key names, the
tap-layer tokens, the loss projections R1/R2, and our gradients in f32 and f64), loads the weights
into `vggt.heads.dpt_head.DPTHead` with strict=True, computes d/dθ [Σ depth·R1 + Σ conf·R2] with
PyTorch autograd in f32 and in f64, and prints one JSON object: per tensor, max|g − g64| / max|g64|
for our f32, our f64 and PyTorch's f32 gradients, with g64 = PyTorch's f64 gradient.

This file is our own code; it only imports the upstream package (github.com/facebookresearch/vggt,
the folder that holds `vggt/`, given by --vggt-root) — the same arrangement as
tests/data/gen_vggt_fixture.py.
"""

import argparse
import json
import sys

TAPS = [1, 3, 5, 7]
PATCH_START_IDX = 5


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("io")
    ap.add_argument("--vggt-root", required=True)
    a = ap.parse_args()
    sys.path.insert(0, a.vggt_root)
    import torch
    from safetensors.torch import load_file
    from vggt.heads.dpt_head import DPTHead

    torch.set_num_threads(1)
    io = load_file(a.io)
    weights = {k[len("depth_head."):]: v for k, v in io.items() if k.startswith("depth_head.")}
    dim_in = weights["norm.weight"].shape[0]
    out_channels = [weights[f"projects.{k}.weight"].shape[0] for k in range(4)]
    features = weights["scratch.layer1_rn.weight"].shape[0]
    r1, r2 = io["input.r1"], io["input.r2"]
    views, h, w = r1.shape

    def grads(dtype):
        head = DPTHead(dim_in=dim_in, output_dim=2, activation="exp", conf_activation="expp1",
                       features=features, out_channels=out_channels, intermediate_layer_idx=TAPS)
        head.load_state_dict(weights, strict=True)
        head = head.to(dtype)
        toks = [None] * (max(TAPS) + 1)
        leaves = {}
        for l in TAPS:
            t = io[f"input.tokens.{l}"].to(dtype)[None].clone().requires_grad_(True)
            toks[l] = t
            leaves[l] = t
        images = torch.zeros(1, views, 3, h, w, dtype=dtype)
        depth, conf = head(toks, images, PATCH_START_IDX)
        loss = (depth[0, ..., 0] * r1.to(dtype)).sum() + (conf[0] * r2.to(dtype)).sum()
        loss.backward()
        g = {"depth_head." + k: p.grad.double() for k, p in head.named_parameters()}
        for l, t in leaves.items():
            g[f"tokens.{l}"] = t.grad[0].double()
        return g

    g32, g64 = grads(torch.float32), grads(torch.float64)

    def rel(a, ref):
        return float((a.double() - ref).abs().max() / ref.abs().max().clamp_min(1e-300))

    rows = []
    for k in sorted(g64):
        ref = g64[k]
        o32, o64 = io[f"ours32.{k}"].double(), io[f"ours64.{k}"].double()
        if o32.shape != ref.shape:
            raise SystemExit(f"{k}: our gradient has shape {list(o32.shape)}, PyTorch's {list(ref.shape)}")
        rows.append({
            "name": k,
            "ours32": rel(o32, ref),
            "ours64": rel(o64, ref),
            "torch32": rel(g32[k], ref),
            "ours32_vs_torch32": rel(o32, g32[k].double()),
        })
    print(json.dumps({"torch": torch.__version__, "rows": rows}))


if __name__ == "__main__":
    main()
