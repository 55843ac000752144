"""TFPNet in PyTorch eager, for `r3dp-perf peer`: the same arithmetic as `shared/models/src/tfpnet.rs`.

Written from the Rust model's semantics (`tfpnet.rs`, `dinov2.rs`, `block.rs`, `r3dp_nn::ops`), with
its key names, so the shipped checkpoint loads with `strict=True`. The forward takes
`prev` `(taps, V, P, D)` and `images` `(V, 3, H, W)` in [0, 1] (H, W multiples of 14,
`P = H/14 · W/14`) and returns the new feature, `(taps, V, P, D)`, as Rust's `Tfpnet::forward`.

The configuration is a dict shaped as the Rust `tfpnet::Config` (serde names):
`{"dino": {"embed_dim", "depth", "num_heads", "num_register_tokens", "native_grid",
"interpolation"}, "aa_depth", "num_heads", "feature_dim", "taps"}`, `interpolation` being
`"antialias"` or `{"bicubic": {"offset": float}}`. `dino.ls_init` only seeds fresh Rust weights and
is not needed. A checkpoint's json names a `preset`, `feature_dim` and `taps`; `preset()` expands
those as `shared/train/src/tfpnet.rs::preset` does.

Run it under `torch.inference_mode()` (or with grad disabled) to compare with candle's inference.
"""

import json
import math

import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from torch import nn

PATCH = 14
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def preset(name: str, feature_dim: int, taps: list[int]) -> dict:
    """The architecture of a named preset (`tfpnet::Config::cpu_small` and the training `tiny`)."""
    dino = {"embed_dim": 96, "depth": 2, "num_heads": 2, "num_register_tokens": 4,
            "native_grid": 37, "interpolation": "antialias"}
    cfg = {"dino": dino, "aa_depth": 1, "num_heads": 2, "feature_dim": feature_dim,
           "taps": list(taps)}
    if name == "tiny":
        dino.update(embed_dim=16, depth=1, num_heads=1, native_grid=8)
        cfg["num_heads"] = 1
    elif name != "cpu-small":
        raise ValueError(f'preset {name!r}; the presets are "cpu-small" and "tiny"')
    return cfg


def _cubic_aa(x: float) -> float:
    """PyTorch's antialiasing cubic filter (Keys, a = -0.5)."""
    a, x = -0.5, abs(x)
    if x < 1.0:
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    if x < 2.0:
        return (((x - 5.0) * x + 8.0) * x - 4.0) * a
    return 0.0


def _aa_matrix(n_in: int, n_out: int) -> list[list[float]]:
    """`(n_out × n_in)` antialiased bicubic resize (`interpolate(antialias=True, size=…)`), in f64
    as Rust's `dinov2::aa_matrix`: the same truncating index bounds and row normalisation."""
    scale = n_in / n_out
    support, inv = (2.0 * scale, 1.0 / scale) if scale >= 1.0 else (2.0, 1.0)
    rows = []
    for i in range(n_out):
        center = scale * (i + 0.5)
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), n_in)
        w = [_cubic_aa((j - center + 0.5) * inv) for j in range(lo, hi)]
        total = sum(w)
        row = [0.0] * n_in
        for j, wj in zip(range(lo, hi), w):
            row[j] = wj / total if total != 0.0 else wj
        rows.append(row)
    return rows


def _bicubic_matrix(n_in: int, n_out: int, scale: float) -> list[list[float]]:
    """`(n_out × n_in)` plain bicubic resize (Keys, a = -0.75, borders replicated) with coordinate
    scale `1/scale_factor`, as Rust's `dinov2::bicubic_matrix`."""
    a = -0.75

    def c1(x):
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0

    def c2(x):
        return ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a

    rows = []
    for i in range(n_out):
        src = scale * (i + 0.5) - 0.5
        x0 = math.floor(src)
        t = src - x0
        row = [0.0] * n_in
        for k, wk in enumerate((c2(t + 1.0), c1(t), c1(1.0 - t), c2(2.0 - t))):
            row[min(max(x0 - 1 + k, 0), n_in - 1)] += wk
        rows.append(row)
    return rows


class LayerScale(nn.Module):
    """Per-channel scale (key `gamma`)."""

    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class Mlp(nn.Module):
    """`fc1 → GELU (erf) → fc2` (`block.rs` `Mlp`)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Rope2d:
    """VGGT's 2-D RoPE tables (`block.rs` `Rope2d`): the head's first half rotates by the row, the
    second by the column; within a half, channels `j` and `j + half/2` pair up ("rotate half") at
    angle `pos · base^(−2j/half)`. Tables are built in f64 and cast, as in Rust."""

    def __init__(self, positions: torch.Tensor, head_dim: int, base: float, dtype, device):
        if head_dim % 4:
            raise ValueError(f"rope2d: head_dim {head_dim} is not a multiple of 4")
        half = head_dim // 2
        q = half // 2
        inv = torch.tensor([base ** (-(2 * j) / half) for j in range(q)], dtype=torch.float64)
        inv = torch.cat([inv, inv])  # column c uses frequency c mod q
        ang_y = positions[:, 0:1].double() * inv
        ang_x = positions[:, 1:2].double() * inv
        self.tables = [t.to(dtype=dtype, device=device)
                       for t in (ang_y.cos(), ang_y.sin(), ang_x.cos(), ang_x.sin())]

    @staticmethod
    def _rot(t, cos, sin):
        reps = t.shape[-2] // cos.shape[0]
        if reps > 1:  # a global block's tokens: the table again for every view
            cos, sin = cos.repeat(reps, 1), sin.repeat(reps, 1)
        q = t.shape[-1] // 2
        return t * cos + torch.cat([-t[..., q:], t[..., :q]], dim=-1) * sin

    def apply(self, x):
        half = x.shape[-1] // 2
        cy, sy, cx, sx = self.tables
        return torch.cat([self._rot(x[..., :half], cy, sy), self._rot(x[..., half:], cx, sx)], dim=-1)


class Attention(nn.Module):
    """Self-attention with fused `qkv`, optional per-head q/k LayerNorm (eps 1e-5) applied before
    RoPE, softmax(q kᵀ/√head_dim) v (`block.rs` `Attention`)."""

    def __init__(self, dim: int, num_heads: int, qk_norm: bool):
        super().__init__()
        if num_heads == 0 or dim % num_heads:
            raise ValueError(f"attention: dim {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        hd = dim // num_heads
        self.q_norm = nn.LayerNorm(hd, eps=1e-5) if qk_norm else None
        self.k_norm = nn.LayerNorm(hd, eps=1e-5) if qk_norm else None

    def forward(self, x, rope: Rope2d | None):
        b, n, c = x.shape
        h = self.num_heads
        q, k, v = self.qkv(x).reshape(b, n, 3, h, c // h).permute(2, 0, 3, 1, 4).unbind(0)
        if self.q_norm is not None:
            q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = rope.apply(q), rope.apply(k)
        o = F.scaled_dot_product_attention(q, k, v)  # default scale 1/√head_dim, as Rust's
        return self.proj(o.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
    """Pre-norm block with LayerScale: `x += ls1·attn(norm1 x)`, `x += ls2·mlp(norm2 x)`."""

    def __init__(self, dim: int, num_heads: int, qk_norm: bool, eps: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads, qk_norm)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x, rope: Rope2d | None = None):
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    """Key `patch_embed.proj`: a 14×14, stride-14 convolution."""

    def __init__(self, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, PATCH, PATCH)


class DinoV2(nn.Module):
    """DINOv2 with registers (`dinov2.rs`): patch tokens plus the resized positional embedding,
    `cls + pos_embed[0]`, then the registers (no positional embedding), blocks without q/k norm or
    RoPE (eps 1e-6), the final norm, and only the patch tokens returned."""

    def __init__(self, cfg: dict):
        super().__init__()
        c, n = cfg["embed_dim"], cfg["native_grid"]
        if cfg["num_heads"] == 0 or c % cfg["num_heads"]:
            raise ValueError(f"dinov2: num_heads {cfg['num_heads']} does not divide embed_dim {c}")
        self.embed_dim, self.native_grid = c, n
        self.num_register_tokens = cfg["num_register_tokens"]
        self.interpolation = cfg["interpolation"]
        if self.interpolation != "antialias" and not (
                isinstance(self.interpolation, dict) and "bicubic" in self.interpolation):
            raise ValueError(f"dinov2: interpolation {self.interpolation!r}; want \"antialias\" "
                             'or {"bicubic": {"offset": …}}')
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c))
        self.pos_embed = nn.Parameter(torch.zeros(1, n * n + 1, c))
        if self.num_register_tokens > 0:
            self.register_tokens = nn.Parameter(torch.zeros(1, self.num_register_tokens, c))
        self.patch_embed = PatchEmbed(c)
        self.blocks = nn.ModuleList(
            Block(c, cfg["num_heads"], qk_norm=False, eps=1e-6) for _ in range(cfg["depth"]))
        self.norm = nn.LayerNorm(c, eps=1e-6)
        self._resize = {}  # (h, w, dtype, device) → the two resize matrices; Rust rebuilds them per call

    def _matrices(self, h: int, w: int, dtype, device):
        key = (h, w, dtype, device)
        if key not in self._resize:
            n = self.native_grid
            if self.interpolation == "antialias":
                ah, aw = _aa_matrix(n, h), _aa_matrix(n, w)
            else:
                offset = self.interpolation["bicubic"]["offset"]
                ah = _bicubic_matrix(n, h, n / (h + offset))
                aw = _bicubic_matrix(n, w, n / (w + offset))
            self._resize[key] = tuple(
                torch.tensor(m, dtype=torch.float64).to(dtype=dtype, device=device) for m in (ah, aw))
        return self._resize[key]

    def patch_pos_embed(self, h: int, w: int):
        """The patch grid's positional embedding `(1, h·w, C)`: `A_h · pos · A_wᵀ`, rows resized
        from the height, columns from the width (the stored grid as is when it already fits)."""
        n, c = self.native_grid, self.embed_dim
        grid = self.pos_embed[:, 1:].reshape(n, n, c)
        if (h, w) == (n, n):
            return grid.reshape(1, n * n, c)
        ah, aw = self._matrices(h, w, grid.dtype, grid.device)
        rows = (ah @ grid.reshape(n, n * c)).reshape(h, n, c).transpose(1, 2)  # (h, C, n)
        return (rows @ aw.t()).transpose(1, 2).reshape(1, h * w, c)

    def forward(self, images):
        b, ch, h, w = images.shape
        if ch != 3 or h % PATCH or w % PATCH or h == 0 or w == 0:
            raise ValueError(f"dinov2: images {tuple(images.shape)}; want (b, 3, h, w) with h and w "
                             "positive multiples of 14")
        gh, gw = h // PATCH, w // PATCH
        c = self.embed_dim
        x = self.patch_embed.proj(images).flatten(2).transpose(1, 2)  # (b, gh·gw, C)
        x = x + self.patch_pos_embed(gh, gw)
        parts = [(self.cls_token + self.pos_embed[:, :1]).expand(b, 1, c)]
        if self.num_register_tokens > 0:
            parts.append(self.register_tokens.expand(b, -1, -1))
        x = torch.cat(parts + [x], dim=1)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)[:, 1 + self.num_register_tokens:]


class CrossAttention(nn.Module):
    """Queries from `x`, keys and values from `context` (keys `q`, `k`, `v`, `proj`); `attend(q, k, v)`
    per head is torch's fused attention unless a mirror needs another rounding (`mvff.py`)."""

    def __init__(self, dim: int, ctx_dim: int, num_heads: int, attend=F.scaled_dot_product_attention):
        super().__init__()
        self.attend = attend
        if num_heads == 0 or dim % num_heads:
            raise ValueError(f"cross-attention: dim {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(ctx_dim, dim)
        self.v = nn.Linear(ctx_dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, context):
        b, n, c = x.shape
        h = self.num_heads

        def heads(t):
            return t.reshape(b, t.shape[1], h, c // h).transpose(1, 2)

        o = self.attend(heads(self.q(x)), heads(self.k(context)), heads(self.v(context)))
        return self.proj(o.transpose(1, 2).reshape(b, n, c))


class Tfpnet(nn.Module):
    """`F_t[tap] = F_{t−1}[tap] + head_tap(x)`, `x` the DINOv2 patch tokens after the
    frame/global block pairs (q/k norm, 2-D RoPE, eps 1e-5), a cross-attention to the
    LayerNorm'd previous feature (all taps of a patch concatenated) and an MLP."""

    def __init__(self, cfg: dict):
        super().__init__()
        if not cfg["taps"]:
            raise ValueError("tfpnet: taps is empty; want at least one tap layer")
        c = cfg["dino"]["embed_dim"]
        self.embed_dim, self.num_heads = c, cfg["num_heads"]
        self.num_taps, self.feature_dim = len(cfg["taps"]), cfg["feature_dim"]
        ctx = self.num_taps * self.feature_dim
        self.dino = DinoV2(cfg["dino"])
        self.frame_blocks = nn.ModuleList(
            Block(c, cfg["num_heads"], qk_norm=True, eps=1e-5) for _ in range(cfg["aa_depth"]))
        self.global_blocks = nn.ModuleList(
            Block(c, cfg["num_heads"], qk_norm=True, eps=1e-5) for _ in range(cfg["aa_depth"]))
        self.cross_norm = nn.LayerNorm(c, eps=1e-5)
        self.prev_norm = nn.LayerNorm(ctx, eps=1e-5)
        self.cross_attn = CrossAttention(c, ctx, cfg["num_heads"])
        self.mlp_norm = nn.LayerNorm(c, eps=1e-5)
        self.mlp = Mlp(c, 4 * c)
        self.heads = nn.ModuleList(nn.Linear(c, self.feature_dim) for _ in cfg["taps"])
        # f64, cast to the images' dtype at use, as `dinov2::imagenet_normalize`; not in the state dict.
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN, dtype=torch.float64).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD, dtype=torch.float64).view(1, 3, 1, 1),
                             persistent=False)
        self._rope = {}  # (gh, gw, dtype, device) → tables; Rust rebuilds them per call

    def _rope_for(self, gh: int, gw: int, dtype, device) -> Rope2d:
        key = (gh, gw, dtype, device)
        if key not in self._rope:
            # `Rope2d::vggt_positions(0, gh, gw)`: no special tokens, patch (y, x) at (y+1, x+1).
            ys, xs = torch.meshgrid(torch.arange(gh), torch.arange(gw), indexing="ij")
            pos = torch.stack([ys.flatten() + 1, xs.flatten() + 1], dim=1)
            self._rope[key] = Rope2d(pos, self.embed_dim // self.num_heads, 100.0, dtype, device)
        return self._rope[key]

    def forward(self, prev, images):
        v, _, h, w = images.shape
        gh, gw = h // PATCH, w // PATCH
        n, taps, d, c = gh * gw, self.num_taps, self.feature_dim, self.embed_dim
        if tuple(prev.shape) != (taps, v, n, d):
            raise ValueError(f"tfpnet: prev {tuple(prev.shape)}; want [{taps} taps, {v} views, "
                             f"{n} patches ({gh}×{gw}), {d}]")
        x = self.dino((images - self.mean.to(images.dtype)) / self.std.to(images.dtype))  # (V, n, C)
        rope = self._rope_for(gh, gw, x.dtype, x.device)
        for fb, gb in zip(self.frame_blocks, self.global_blocks):
            x = fb(x, rope)  # within each view
            x = gb(x.reshape(1, v * n, c), rope).reshape(v, n, c)  # across all views' tokens
        ctx = self.prev_norm(prev.permute(1, 2, 0, 3).reshape(v, n, taps * d))  # per view, per patch
        x = x + self.cross_attn(self.cross_norm(x), ctx)
        x = x + self.mlp(self.mlp_norm(x))
        return torch.stack([prev[t] + head(x) for t, head in enumerate(self.heads)], dim=0)


def load(path_safetensors: str, path_json: str) -> Tfpnet:
    """The checkpoint's network in f32 eval mode: architecture from the json's `preset`,
    `feature_dim` and `taps`, weights (f16 on disk) by key name with `strict=True`."""
    with open(path_json) as f:
        meta = json.load(f)
    net = Tfpnet(preset(meta["preset"], meta["feature_dim"], meta["taps"]))
    state = {k: t.to(torch.float32) for k, t in load_file(path_safetensors).items()}
    state.pop("dino.mask_token", None)  # DINOv2's pre-training token, which Rust skips too
    net.load_state_dict(state, strict=True)
    return net.eval()
