# Generator for tests/data/vggt_tiny_reference.safetensors and tests/data/vggt_tiny_keys.txt
# (a tiny, deterministically-weighted VGGT aggregator + DPT depth head).
#
# This script is our own code; it only *imports* the upstream VGGT package, which
# must be importable: the `vggt/` folder of github.com/facebookresearch/vggt at
# commit 44b3afbd1869d8bde4894dd8ea1e293112dd5eba (2025-10-11), e.g.
#
#   git clone https://github.com/facebookresearch/vggt /tmp/vggt
#   git -C /tmp/vggt archive 44b3afbd1869d8bde4894dd8ea1e293112dd5eba vggt \
#       | tar -x -C /work/refwork/vggt_src
#
# The script puts VGGT_ROOT (default /work/refwork/vggt_src, the folder that
# holds `vggt/`) on sys.path itself. Only vggt.models.aggregator and
# vggt.heads.dpt_head (+ vggt.layers, vggt.heads.head_act, vggt.heads.utils)
# are imported; no hydra, no xformers, no network, no pretrained weights.
#
# Regenerate:
#   /work/refwork/venv/bin/python /work/main/tests/data/gen_vggt_fixture.py
# Outputs: OUT_DIR/vggt_tiny_reference.safetensors, OUT_DIR/vggt_tiny_keys.txt
# (OUT_DIR default /work/main/tests/data) and WEIGHTS_OUT (default
# /work/refwork/vggt_tiny_weights.safetensors, not part of the repo).
# See REFERENCE.md section D for the exact weight / input formulas.

import os
import sys

VGGT_ROOT = os.environ.get("VGGT_ROOT", "/work/refwork/vggt_src")
OUT_DIR = os.environ.get("OUT_DIR", "/work/main/tests/data")
WEIGHTS_OUT = os.environ.get("WEIGHTS_OUT", "/work/refwork/vggt_tiny_weights.safetensors")
if VGGT_ROOT not in sys.path:
    sys.path.insert(0, VGGT_ROOT)

import numpy as np
import torch
import torch.nn as nn
from safetensors.torch import save_file

torch.set_num_threads(1)
torch.manual_seed(0)  # irrelevant for the result: every state-dict tensor is overwritten

from vggt.models.aggregator import Aggregator
from vggt.heads.dpt_head import DPTHead

S = 2
SIZES = [(28, 42), (126, 224), (168, 308)]
STRIDE = 13

LN_SUFFIXES = ("norm.weight", "norm1.weight", "norm2.weight", "q_norm.weight", "k_norm.weight")
BIG_KEYS = {
    "aggregator.camera_token",
    "aggregator.register_token",
    "aggregator.patch_embed.cls_token",
    "aggregator.patch_embed.register_tokens",
    "aggregator.patch_embed.pos_embed",
}


class TinyVGGT(nn.Module):
    def __init__(self):
        super().__init__()
        self.aggregator = Aggregator(
            img_size=518, patch_size=14, embed_dim=384, depth=2, num_heads=6, mlp_ratio=4.0,
            num_register_tokens=4, qkv_bias=True, proj_bias=True, ffn_bias=True,
            patch_embed="dinov2_vits14_reg", aa_order=["frame", "global"], aa_block_size=1,
            qk_norm=True, rope_freq=100, init_values=0.01,
        )
        # keep only the first 2 DINO blocks (block_chunks=0 -> plain ModuleList)
        assert not self.aggregator.patch_embed.chunked_blocks
        self.aggregator.patch_embed.blocks = self.aggregator.patch_embed.blocks[:2]
        self.depth_head = DPTHead(
            dim_in=768, patch_size=14, output_dim=2, activation="exp", conf_activation="expp1",
            features=32, out_channels=[16, 32, 64, 64], intermediate_layer_idx=[0, 0, 1, 1],
            pos_embed=True,
        )


def weight_values(name, n):
    phase = (sum(name.encode("utf-8")) % 1000) / 100.0
    s = np.sin(phase + 0.7 * np.arange(n, dtype=np.float64))
    if name.endswith(LN_SUFFIXES):
        v = 1.0 + 0.05 * s
    elif name.endswith(".gamma"):
        v = 0.1 + 0.05 * s
    elif name in BIG_KEYS:
        v = 0.5 * s
    else:
        v = 0.05 * s
    return v.astype(np.float32)


def make_images(h, w):
    n = S * 3 * h * w
    i = np.arange(n, dtype=np.float64)
    x = (0.5 + 0.45 * np.sin(0.013 * i + 0.3)).astype(np.float32)
    return torch.from_numpy(x.reshape(S, 3, h, w))


def main():
    model = TinyVGGT().eval().float()
    sd = model.state_dict()
    new_sd = {}
    for k, t in sd.items():
        assert t.dtype == torch.float32, (k, t.dtype)
        new_sd[k] = torch.from_numpy(weight_values(k, t.numel()).reshape(tuple(t.shape)))
    model.load_state_dict(new_sd, strict=True)

    persistent = set(sd.keys())
    nonpersistent = [n for n, _ in model.named_buffers() if n not in persistent]
    print("non-persistent buffers:", nonpersistent)
    print("mask_token present:", "aggregator.patch_embed.mask_token" in persistent)

    with open(os.path.join(OUT_DIR, "vggt_tiny_keys.txt"), "w") as f:
        for k, t in new_sd.items():
            f.write(f"{k}\t{list(t.shape)}\n")
    save_file({k: v.contiguous() for k, v in new_sd.items()}, WEIGHTS_OUT)
    print(f"{len(new_sd)} tensors, {sum(v.numel() for v in new_sd.values())} values")

    agg, head = model.aggregator, model.depth_head
    captured = {}

    def hook(_mod, _inp, out):
        captured["dino"] = out["x_norm_patchtokens"].detach().clone()

    agg.patch_embed.register_forward_hook(hook)

    out = {}
    for (h, w) in SIZES:
        tag = f"s{h}x{w}"
        images = make_images(h, w)
        with torch.no_grad():
            tokens_list, patch_start_idx = agg(images[None])
            depth, conf = head(tokens_list, images=images[None], patch_start_idx=patch_start_idx)
            # cross-check the hook against a direct call done the aggregator's way
            normed = (images[None] - agg._resnet_mean) / agg._resnet_std
            direct = agg.patch_embed.forward_features(normed.view(S, 3, h, w))["x_norm_patchtokens"]
        assert torch.equal(direct, captured["dino"])
        print(tag, "tokens_list:", len(tokens_list), [tuple(t.shape) for t in tokens_list],
              "patch_start_idx:", patch_start_idx, "depth raw:", tuple(depth.shape),
              "conf raw:", tuple(conf.shape))
        assert depth.shape == (1, S, h, w, 1) and conf.shape == (1, S, h, w)
        res = {
            "layer.0": tokens_list[0][0],
            "layer.1": tokens_list[1][0],
            "dino_patch_tokens": captured["dino"],
            "depth": depth[0, ..., 0],
            "depth_conf": conf[0],
        }
        for k, v in res.items():
            print(f"  {tag}.{k} shape {list(v.shape)} max|v| {v.abs().max().item():.6g}"
                  f" min {v.min().item():.6g} max {v.max().item():.6g}")
        out[f"{tag}.patch_start_idx"] = torch.tensor([float(patch_start_idx)], dtype=torch.float32)
        if (h, w) == SIZES[0]:
            for k, v in res.items():
                out[f"{tag}.{k}"] = v.contiguous()
            out[f"{tag}.images"] = images.contiguous()
        else:
            out[f"{tag}.stride"] = torch.tensor([float(STRIDE)], dtype=torch.float32)
            for k, v in res.items():
                out[f"{tag}.{k}"] = v.reshape(-1)[::STRIDE].contiguous()
                out[f"{tag}.{k}.shape"] = torch.tensor(list(v.shape), dtype=torch.int64)

    path = os.path.join(OUT_DIR, "vggt_tiny_reference.safetensors")
    save_file(out, path)
    print("wrote", path, os.path.getsize(path), "bytes")


if __name__ == "__main__":
    main()
