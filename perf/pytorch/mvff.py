"""The geometric observation encoder (`r3dp`, `dp-vggt-mvff`) in PyTorch eager, for `r3dp-perf peer`:
the same arithmetic as `ObsEncoder::encode` in `shared/models/src/policy.rs` with a fuser.

Written from the Rust models' semantics (`policy.rs`, `mvff.rs`, `prope.rs`, `spatial_softmax.rs`,
`block.rs`, `resnet.rs`, `r3dp_nn::ops`), with their key names, so the tensors of a policy checkpoint
under `obs_encoder.` load with `strict=True`: `resnet.*` (the ResNet-18-GN given to the constructor,
`peer.ResNet18Gn`; this module does not import `peer`), `mvff.*` and `keypoints.nets.{weight,bias}`.

One observation of `V` views, as Rust's `ObsEncoder::encode`:

1. ResNet tokens `(V, h'·w', C)` of the images, row-major on the stride-32 grid (`resnet_grid`);
2. MVFF (`Mvff::forward_tokens`): per view, the 2-D tokens cross-attend to that view's `P` 3-D tokens
   (all taps of a patch concatenated; position-free, so `P` need not match `h'·w'`), then all `V·h'·w'`
   tokens, camera-major, attend to each other with PRoPE, then an MLP; the fused tokens `(V, h'·w', d)`
   and their per-view mean through `out_norm`;
3. spatial-softmax keypoints of the fused tokens (`SpatialSoftmax::forward`), `(V, 2K)`;
4. per view `[pooled, keypoints]`, views concatenated: `(1, V·(d + 2K))`.

PRoPE (`prope.rs`): the camera matrices are built in f64 from `K` (for the `width × height` camera
image, not the ResNet input) and `T_cw`, with analytic inverses, then cast; the RoPE tables are built
in f64 over the ResNet grid's integer indices and cast. Run under `torch.inference_mode()` (or with
grad disabled) to compare with candle's inference.
"""

import math

import torch
from torch import nn

import tfpnet as tfpnet_mod

FREQ_BASE = 100.0  # `prope.rs` `FREQ_BASE`: RoPE frequency base


def resnet_grid(h: int, w: int) -> tuple[int, int]:
    """`ResNet18Gn::grid`: the `(h', w')` token grid of an `h × w` image (five halvings, rounding up)."""
    for _ in range(5):
        h, w = -(-h // 2), -(-w // 2)
    return h, w


def attention(q, k, v):
    """`r3dp_nn::ops::attention`: `softmax(q kᵀ · (1/√d)) v` over the last two axes. candle divides by
    a scalar as `affine(1/√d, 0)`, a multiplication by the f32-rounded reciprocal, so this does too."""
    d = q.shape[-1]
    logits = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(d))
    return torch.softmax(logits, dim=-1) @ v


# --- PRoPE (`prope.rs`) ------------------------------------------------------------------------


def _dot(xs, ys) -> float:
    """A left-to-right f64 sum of products, as Rust's `.map(…).sum()` (no compensated summation)."""
    acc = 0.0
    for x, y in zip(xs, ys):
        acc += x * y
    return acc


def _matmul4(a, b):
    """`prope.rs` `matmul4`, in Python floats (f64)."""
    return [[_dot(a[i], [b[k][j] for k in range(4)]) for j in range(4)] for i in range(4)]


def _projective(k, t, width: float, height: float):
    """`Camera::projective`: `(P, P⁻¹)` with `P = lift(K̃)·T_cw`, `K̃` the intrinsics normalised by
    `width × height` with the principal point measured from the image centre. `k` 3×3 and `t` 4×4
    nested lists of f64."""
    fx, fy = k[0][0] / width, k[1][1] / height
    cx, cy = k[0][2] / width - 0.5, k[1][2] / height - 0.5
    if not (fx > 0.0 and fy > 0.0 and all(math.isfinite(c) for c in (fx, fy, cx, cy))):
        raise ValueError(f"prope: K {k}; want positive, finite focal lengths")
    lift_k = [[fx, 0.0, cx, 0.0], [0.0, fy, cy, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    lift_k_inv = [[1.0 / fx, 0.0, -cx / fx, 0.0], [0.0, 1.0 / fy, -cy / fy, 0.0],
                  [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    # SE(3) inverse: Rᵀ and −Rᵀ·t.
    t_inv = [[0.0] * 4 for _ in range(4)]
    for i in range(3):
        for j in range(3):
            t_inv[i][j] = t[j][i]
        t_inv[i][3] = -_dot([t[j][i] for j in range(3)], [t[j][3] for j in range(3)])
    t_inv[3][3] = 1.0
    p, p_inv = _matmul4(lift_k, t), _matmul4(t_inv, lift_k_inv)
    # The matrices are used in f32: a camera far away or with a tiny focal length overflows.
    if not torch.isfinite(torch.tensor([p, p_inv], dtype=torch.float64).float()).all():
        raise ValueError(f"prope: K {k}, T_cw {t}; want a camera whose projective matrices fit f32")
    return p, p_inv


class Cameras:
    """`Cameras`: the per-view matrices of a batch, `(b, views, 4, 4)` each: `p_t = Pᵀ` (queries),
    `p_inv = P⁻¹` (keys and values), `p = P` (the attention output)."""

    def __init__(self, K, T_cw, width: int, height: int, dtype=torch.float32, device=None):
        """`Cameras::new`: `K` `(V, 3, 3)` or `(b, V, 3, 3)` in pixels of a `width × height` image,
        `T_cw` `(V, 4, 4)` or `(b, V, 4, 4)` world-to-camera. Any dtype: the values are read as f64,
        the matrices built in f64 and cast to `dtype`."""
        K, T_cw = torch.as_tensor(K), torch.as_tensor(T_cw)
        if K.dim() == 3:
            K, T_cw = K.unsqueeze(0), T_cw.unsqueeze(0)
        b, views = K.shape[:2]
        if views == 0 or tuple(K.shape[2:]) != (3, 3) or tuple(T_cw.shape) != (b, views, 4, 4):
            raise ValueError(f"prope: K {tuple(K.shape)}, T_cw {tuple(T_cw.shape)}; want "
                             "(b, V, 3, 3) and (b, V, 4, 4) with V > 0")
        ks, ts = K.double().tolist(), T_cw.double().tolist()
        p, p_t, p_inv = [], [], []
        for kb, tb in zip(ks, ts):
            for k, t in zip(kb, tb):
                m, mi = _projective(k, t, float(width), float(height))
                p.append(m)
                p_t.append([[m[j][i] for j in range(4)] for i in range(4)])
                p_inv.append(mi)

        def tensor(ms):
            return torch.tensor(ms, dtype=torch.float64).reshape(b, views, 4, 4).to(dtype=dtype,
                                                                                   device=device)

        self.p, self.p_t, self.p_inv = tensor(p), tensor(p_t), tensor(p_inv)
        self.views = views


class Prope:
    """`Prope`: PRoPE attention on one patch grid; holds the RoPE tables.

    Per head of width `d` (a multiple of 8), the first half is `d/8` chunks of 4 channels, each
    multiplied by the token's camera matrix; the third quarter is RoPE'd by the token's grid column,
    the last by its row ("split" pairing: channel `f` with `f + d/8`, angle `pos · 100^(−f/(d/8))`).
    Tokens are row-major per view (`index = y · patches_x + x`), views concatenated (camera-major)."""

    def __init__(self, head_dim: int, patches_x: int, patches_y: int, dtype=torch.float32, device=None):
        if head_dim <= 0 or head_dim % 8:
            raise ValueError(f"prope: head_dim = {head_dim}; want a positive multiple of 8 "
                             "(4×4 projective tiles on half, RoPE pairs on the rest)")
        self.head_dim = head_dim
        nf = head_dim // 8
        n = patches_x * patches_y
        self.tokens_per_view = n
        freqs = [FREQ_BASE ** (-f / nf) for f in range(nf)]

        def table(pos, trig):
            v = [[trig(pos(i) * w) for w in freqs] for i in range(n)]
            return torch.tensor(v, dtype=torch.float64).reshape(1, 1, n, nf).to(dtype=dtype,
                                                                                device=device)

        def px(i):
            return float(i % patches_x)

        def py(i):
            return float(i // patches_x)

        # cos/sin for x, then for y, each (1, 1, n, d/8).
        self.rope = [table(px, math.cos), table(px, math.sin), table(py, math.cos), table(py, math.sin)]

    def attention(self, q, k, v, cams: Cameras):
        """`Prope::attention`: `q`, `k`, `v` `(b, heads, views·tokens, d)`, camera-major. Queries get
        `Dᵀ`, keys and values `D⁻¹`, then plain attention, then `D` on the output."""
        b, _, s, d = q.shape
        if (d != self.head_dim or s != cams.views * self.tokens_per_view
                or k.shape != q.shape or v.shape != q.shape):
            raise ValueError(f"prope: q {tuple(q.shape)}; want (b, heads, {cams.views} views × "
                             f"{self.tokens_per_view} tokens, {self.head_dim}) for q, k and v alike")
        if cams.p.shape[0] != b:
            raise ValueError(f"prope: cameras {tuple(cams.p.shape)}; want batch {b}")
        q = self._transform(q, cams.p_t, cams.views, False)
        k = self._transform(k, cams.p_inv, cams.views, False)
        v = self._transform(v, cams.p_inv, cams.views, False)
        return self._transform(attention(q, k, v), cams.p, cams.views, True)

    def _transform(self, x, m, views: int, inverse_rope: bool):
        """`Prope::transform`: each 4-chunk `c ← M·c` of the first half (rows × Mᵀ, one matrix per
        batch, head and view), RoPE on the two last quarters (x, then y)."""
        b, h, s, d = x.shape
        n = s // views
        proj = x[..., : d // 2].reshape(b * h * views, n * d // 8, 4)
        mt = m.transpose(2, 3).unsqueeze(1).expand(b, h, views, 4, 4).reshape(b * h * views, 4, 4)
        proj = (proj @ mt).reshape(b, h, s, d // 2)
        rx = self._rope_apply(x[..., d // 2: 3 * d // 4], 0, views, inverse_rope)
        ry = self._rope_apply(x[..., 3 * d // 4:], 2, views, inverse_rope)
        return torch.cat([proj, rx, ry], dim=3)

    def _rope_apply(self, x, table: int, views: int, inverse: bool):
        """`Prope::rope_apply`: split pairs `(u, w) ← (cos·u + sin·w, cos·w − sin·u)`, or the inverse
        `(cos·u − sin·w, sin·u + cos·w)`; the per-view table tiled for every view."""
        half = x.shape[3] // 2
        cos = self.rope[table].repeat(1, 1, views, 1)
        sin = self.rope[table + 1].repeat(1, 1, views, 1)
        u, w = x[..., :half], x[..., half:]
        uc, us, wc, ws = u * cos, u * sin, w * cos, w * sin
        if inverse:
            a, c = uc - ws, us + wc
        else:
            a, c = uc + ws, wc - us
        return torch.cat([a, c], dim=3)


# --- MVFF (`mvff.rs`, `block.rs`) -------------------------------------------------------------


def CrossAttention(dim: int, ctx_dim: int, num_heads: int):
    """`block.rs` `CrossAttention` (keys `q`, `k`, `v`, `proj`): TFPNet's mirror with attention as
    `r3dp_nn::ops::attention` rounds it."""
    return tfpnet_mod.CrossAttention(dim, ctx_dim, num_heads, attend=attention)


Mlp = tfpnet_mod.Mlp  # `block.rs` `Mlp`: `fc1 → GELU (erf) → fc2`


class MvAttention(nn.Module):
    """The holder of MVFF's cross-view projections (keys `mv_attn.qkv`, `mv_attn.proj`); the
    attention itself is in `Mvff.forward_tokens`, as in Rust."""

    def __init__(self, dim: int):
        super().__init__()
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)


class Mvff(nn.Module):
    """`Mvff`: cross-attention from 2-D to 3-D tokens per view, attention across views (PRoPE when
    `geom`, plain otherwise), MLP; all LayerNorms eps 1e-5."""

    def __init__(self, dim: int, num_heads: int, feat2d_dim: int, feature_dim: int, num_taps: int,
                 geom: bool = True):
        super().__init__()
        if num_heads == 0 or dim % num_heads or (geom and (dim // num_heads) % 8):
            raise ValueError(f"mvff: num_heads {num_heads}; want a divisor of dim {dim} leaving a "
                             "head width that is a multiple of 8 (PRoPE)")
        self.dim, self.num_heads, self.geom = dim, num_heads, geom
        self.feature_dim, self.num_taps = feature_dim, num_taps
        self.proj2d = nn.Linear(feat2d_dim, dim)
        self.proj3d = nn.Linear(num_taps * feature_dim, dim)
        self.norm_q = nn.LayerNorm(dim, eps=1e-5)
        self.norm_kv = nn.LayerNorm(dim, eps=1e-5)
        self.cross_attn = CrossAttention(dim, dim, num_heads)
        self.norm_mv = nn.LayerNorm(dim, eps=1e-5)
        self.mv_attn = MvAttention(dim)
        self.norm_mlp = nn.LayerNorm(dim, eps=1e-5)
        self.mlp = Mlp(dim, 4 * dim)
        self.out_norm = nn.LayerNorm(dim, eps=1e-5)

    def forward_tokens(self, tokens2d, feat3d, geometry: tuple[Prope, Cameras] | None = None):
        """`Mvff::forward_tokens`: `tokens2d` `(V, n, feat2d_dim)`, `feat3d` `(taps, V, P, D)`,
        `geometry` `(prope, cameras)` (required when `geom`). Returns the fused tokens `(V, n, dim)`
        and the embedding `(1, V·dim)`: each view's mean token through `out_norm`."""
        v, n, _ = tokens2d.shape
        taps, v3, p, fd = feat3d.shape
        if v3 != v or taps != self.num_taps or fd != self.feature_dim:
            raise ValueError(f"mvff: feat3d {tuple(feat3d.shape)}; want "
                             f"[{self.num_taps}, {v}, P, {self.feature_dim}]")
        d, h = self.dim, self.num_heads
        q = self.proj2d(tokens2d)
        kv = self.proj3d(feat3d.permute(1, 2, 0, 3).reshape(v, p, taps * fd))  # per view, per patch
        x = q + self.cross_attn(self.norm_q(q), self.norm_kv(kv))

        # Across views: one sequence of V·n tokens, camera-major.
        y = self.norm_mv(x).reshape(1, v * n, d)
        qkv = self.mv_attn.qkv(y).reshape(1, v * n, 3, h, d // h).permute(2, 0, 3, 1, 4)
        qh, kh, vh = qkv[0], qkv[1], qkv[2]
        if self.geom:
            if geometry is None:
                raise ValueError("mvff: geom is true; want camera geometry (K, T_cw) for every view")
            prope, cams = geometry
            a = prope.attention(qh, kh, vh, cams)
        else:
            a = attention(qh, kh, vh)
        a = self.mv_attn.proj(a.transpose(1, 2).reshape(1, v * n, d)).reshape(v, n, d)
        x = x + a
        x = x + self.mlp(self.norm_mlp(x))
        pooled = self.out_norm(x.mean(dim=-2))  # (V, d)
        return x, pooled.reshape(1, v * d)

    def forward(self, tokens2d, feat3d, geometry=None):
        """`Mvff::forward`: the embedding `(1, V·dim)` alone."""
        return self.forward_tokens(tokens2d, feat3d, geometry)[1]


# --- Keypoints (`spatial_softmax.rs`) -----------------------------------------------------------


class SpatialSoftmax(nn.Module):
    """`SpatialSoftmax`: a 1×1 convolution `C → K` (key `nets`, weight `(K, C, 1, 1)`), a softmax
    over the grid per keypoint, and the expected coordinates: `x` spans `[−1, 1]` over the columns,
    `y` over the rows (a single column or row at −1). Output `(B, 2K)`, keypoint-major `x, y`."""

    def __init__(self, channels: int, keypoints: int):
        super().__init__()
        if channels == 0 or keypoints == 0:
            raise ValueError(f"spatial_softmax: {keypoints} keypoints of {channels} channels; want "
                             "at least one keypoint and one channel")
        self.keypoints = keypoints
        self.nets = nn.Conv2d(channels, keypoints, 1)
        self._pos = {}  # (h, w, dtype, device) → (h·w, 2); Rust rebuilds it per call

    def output_dim(self) -> int:
        return 2 * self.keypoints

    def _positions(self, h: int, w: int, dtype, device):
        key = (h, w, dtype, device)
        if key not in self._pos:
            def lin(m, i):
                return -1.0 if m <= 1 else -1.0 + 2.0 * i / (m - 1)

            pos = [[lin(w, i % w), lin(h, i // w)] for i in range(h * w)]
            self._pos[key] = torch.tensor(pos, dtype=torch.float64).to(dtype=dtype, device=device)
        return self._pos[key]

    def forward(self, tokens, grid: tuple[int, int]):
        """`SpatialSoftmax::forward`: `tokens` `(B, h·w, C)`, row-major on `grid = (h, w)`."""
        b, n, c = tokens.shape
        h, w = grid
        k = self.keypoints
        if n != h * w or c != self.nets.weight.shape[1]:
            raise ValueError(f"spatial_softmax: tokens {tuple(tokens.shape)}; want "
                             f"(B, {h}·{w}, {self.nets.weight.shape[1]})")
        pos = self._positions(h, w, tokens.dtype, tokens.device)
        wt = self.nets.weight.reshape(k, c).t()
        logits = (tokens.reshape(b * n, c) @ wt + self.nets.bias).reshape(b, n, k).transpose(1, 2)
        attn = torch.softmax(logits, dim=-1)  # (B, K, n)
        return (attn.reshape(b * k, n) @ pos).reshape(b, 2 * k)


# --- The encoder (`policy.rs`) ------------------------------------------------------------------


class ObsEncoderR3dp(nn.Module):
    """`ObsEncoder` of a variant with a fuser (`dp-vggt`, `dp-vggt-mvff`, `r3dp`; `geom` for the last
    two): keys `resnet.*`, `mvff.*`, `keypoints.*` (the latter only with `keypoints > 0`).

    `resnet` is a module with torchvision's ResNet-18-GN keys whose call maps images `(n, 3, H, W)`
    in [0, 1] to the last feature map `(n, C, H/32, W/32)` (`peer.ResNet18Gn`); `feat2d_dim` is its
    `C` (8 × its width)."""

    def __init__(self, resnet: nn.Module, feat2d_dim: int, views: int, fuse_dim: int, fuse_heads: int,
                 feature_dim: int, num_taps: int, keypoints: int, geom: bool = True):
        super().__init__()
        self.views, self.fuse_dim, self.fuse_heads, self.geom = views, fuse_dim, fuse_heads, geom
        self.resnet = resnet
        self.mvff = Mvff(fuse_dim, fuse_heads, feat2d_dim, feature_dim, num_taps, geom)
        self.keypoints = SpatialSoftmax(fuse_dim, keypoints) if keypoints > 0 else None
        self._prope = {}  # (h, w, dtype, device) → Prope; Rust's caller builds it once (`prope_for`)

    def embedding_dim(self) -> int:
        """`ObsEncoder::embedding_dim` of the fuser variants: `V · (dim + 2K)`."""
        kp = self.keypoints.output_dim() if self.keypoints is not None else 0
        return self.views * (self.fuse_dim + kp)

    def prope_for(self, h: int, w: int, dtype=torch.float32, device=None) -> Prope | None:
        """`ObsEncoder::prope_for`: PRoPE tables for the ResNet grid of `h × w` images (`None`
        without geometry)."""
        if not self.geom:
            return None
        key = (h, w, dtype, device)
        if key not in self._prope:
            gh, gw = resnet_grid(h, w)
            self._prope[key] = Prope(self.fuse_dim // self.fuse_heads, gw, gh, dtype, device)
        return self._prope[key]

    def tokens(self, images):
        """`ResNet18Gn::tokens`: the last feature map as `(n, h'·w', C)`, row-major."""
        return self.resnet(images).flatten(2).transpose(1, 2)

    def encode(self, images, feat3d, cameras: Cameras | None = None, prope: Prope | None = None):
        """`ObsEncoder::encode` with prepared geometry: `images` `(V, 3, H, W)` in [0, 1], `feat3d`
        `(taps, V, P, D)`, `cameras` of one observation (`Cameras`, batch 1) and the tables of
        `prope_for(H, W)` (the default). Returns `(1, V·(dim + 2K))`."""
        n, _, h, w = images.shape
        if n != self.views:
            raise ValueError(f"obs_encoder: images {tuple(images.shape)}; want {self.views} views "
                             "(one observation)")
        geometry = None
        if self.geom:
            if cameras is None:
                raise ValueError("obs_encoder: a geometric variant needs cameras")
            if prope is None:
                prope = self.prope_for(h, w, images.dtype, images.device)
            geometry = (prope, cameras)
        grid = resnet_grid(h, w)
        fused, pooled = self.mvff.forward_tokens(self.tokens(images), feat3d, geometry)
        if self.keypoints is None:
            return pooled
        xy = self.keypoints(fused, grid)  # (V, 2K)
        return torch.cat([pooled.reshape(self.views, -1), xy], dim=1).reshape(1, -1)

    def forward(self, images, feat3d, K=None, T_cw=None, cam_width: int | None = None,
                cam_height: int | None = None):
        """`encode` with the cameras built here: `K` `(V, 3, 3)` for the `cam_width × cam_height`
        camera image (not the ResNet input), `T_cw` `(V, 4, 4)`, any float dtype (all four unused
        without `geom`). Returns `(1, V·(dim + 2K))`."""
        cams = None
        if self.geom:
            if K is None or T_cw is None or not cam_width or not cam_height:
                raise ValueError("obs_encoder: a geometric variant needs K, T_cw and the camera "
                                 "image's width and height")
            cams = Cameras(K, T_cw, cam_width, cam_height, images.dtype, images.device)
        return self.encode(images, feat3d, cams)


def from_checkpoint(state: dict, meta: dict, resnet: nn.Module) -> ObsEncoderR3dp | None:
    """The encoder of a policy checkpoint, in f32 eval mode, or `None` when it has no fuser.
    `state`: the checkpoint's tensors (all of them, f16 on disk); `meta`: its json (`variant`,
    `views`, `feature_dim`, `num_taps`, `model.{resnet_width, fuse_dim, fuse_heads, keypoints}`);
    `resnet`: an (unloaded) ResNet-18-GN of `model.resnet_width`, loaded here with the rest."""
    p = "obs_encoder."
    enc_state = {k[len(p):]: v.float() for k, v in state.items() if k.startswith(p)}
    if not any(k.startswith("mvff.") for k in enc_state):
        return None
    m = meta["model"]
    enc = ObsEncoderR3dp(
        resnet, feat2d_dim=8 * m["resnet_width"], views=meta["views"], fuse_dim=m["fuse_dim"],
        fuse_heads=m["fuse_heads"], feature_dim=meta["feature_dim"], num_taps=meta["num_taps"],
        keypoints=m.get("keypoints", 0), geom=meta["variant"] in ("dp-vggt-mvff", "r3dp"))
    enc.load_state_dict(enc_state, strict=True)
    return enc.eval()
