"""PyTorch eager peer of `r3dp-perf peer`: the same models, weights and inputs, timed on the same cores.

`r3dp-perf peer` loads our shipped checkpoints in candle, times each model on fixed inputs and writes
those inputs and candle's outputs to one safetensors file (`--io`). This script builds the same
architectures in PyTorch with the official key names (torchvision's ResNet, diffusion_policy's
ConditionalUnet1D, our TFPNet in `tfpnet.py`, and for a geometric policy its whole observation encoder
— ResNet tokens, MVFF with PRoPE, keypoints — in `mvff.py`), loads the same checkpoint files by key
name with `strict=True` (a missing or extra key is an error, so both sides provably hold the same
weights), checks that its outputs equal candle's, and times them with the same iteration counts. It
prints one JSON object. Written from the Rust models' semantics; never run in CI (its torch comes
from PyPI).
"""

import argparse
import json
import math
import time

import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

import mvff as mvff_mod
import tfpnet as tfpnet_mod

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def gn(c):
    """GroupNorm with C/16 groups: diffusion_policy's `replace_bn_with_gn`, as ours."""
    return nn.GroupNorm(c // 16, c, eps=1e-5)


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.stride = stride
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = gn(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = gn(cout)
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), gn(cout))
        else:
            self.downsample = None

    def forward(self, x):
        h = F.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        return F.relu(h + (x if self.downsample is None else self.downsample(x)))


class ResNet18Gn(nn.Module):
    """torchvision's ResNet-18 up to `layer4` with GroupNorm; ImageNet normalisation of [0, 1] input."""

    def __init__(self, w):
        super().__init__()
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = gn(w)
        cin = w
        for i, c in enumerate([w, 2 * w, 4 * w, 8 * w]):
            s = 1 if i == 0 else 2
            setattr(self, f"layer{i + 1}", nn.Sequential(BasicBlock(cin, c, s), BasicBlock(c, c, 1)))
            cin = c
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x):
        x = (x - self.mean) / self.std
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
        return x


class Conv1dBlock(nn.Module):
    def __init__(self, cin, cout, k, groups):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout), nn.Mish())

    def forward(self, x):
        return self.block(x)


class ResBlock(nn.Module):
    """diffusion_policy's ConditionalResidualBlock1D with FiLM scale and bias."""

    def __init__(self, cin, cout, cond_dim, k, groups):
        super().__init__()
        self.cout = cout
        self.blocks = nn.ModuleList([Conv1dBlock(cin, cout, k, groups), Conv1dBlock(cout, cout, k, groups)])
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual_conv = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, cond):
        h = self.blocks[0](x)
        e = self.cond_encoder(cond).unsqueeze(-1)
        h = h * e[:, : self.cout] + e[:, self.cout :]
        return self.blocks[1](h) + self.residual_conv(x)


class Resample(nn.Module):
    def __init__(self, dim, up):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1) if up else nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x):
        return self.conv(x)


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, t):
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000) / (half - 1)))
        arg = t.float()[:, None] * freq[None]
        return torch.cat([arg.sin(), arg.cos()], -1)


class ConditionalUnet1d(nn.Module):
    """diffusion_policy's ConditionalUnet1D (global condition only), its key names."""

    def __init__(self, input_dim, global_cond_dim, dsed, down_dims, k, groups):
        super().__init__()
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed)
        )
        cd = dsed + global_cond_dim
        io = list(zip([input_dim, *down_dims[:-1]], down_dims))
        self.down_modules = nn.ModuleList()
        for i, (a, b) in enumerate(io):
            last = i == len(io) - 1
            self.down_modules.append(nn.ModuleList([
                ResBlock(a, b, cd, k, groups), ResBlock(b, b, cd, k, groups),
                nn.Identity() if last else Resample(b, up=False)]))
        mid = down_dims[-1]
        self.mid_modules = nn.ModuleList([ResBlock(mid, mid, cd, k, groups), ResBlock(mid, mid, cd, k, groups)])
        self.up_modules = nn.ModuleList()
        for a, b in reversed(io[1:]):
            self.up_modules.append(nn.ModuleList([
                ResBlock(2 * b, a, cd, k, groups), ResBlock(a, a, cd, k, groups), Resample(a, up=True)]))
        # The final block's GroupNorm has 8 groups whatever `n_groups` is (diffusion_policy's and ours).
        self.final_conv = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], k, 8),
                                        nn.Conv1d(down_dims[0], input_dim, 1))

    def forward(self, sample, t, global_cond):
        cond = torch.cat([self.diffusion_step_encoder(t), global_cond], -1)
        x, skips = sample.transpose(1, 2), []
        for r0, r1, rs in self.down_modules:
            x = r1(r0(x, cond), cond)
            skips.append(x)
            x = rs(x)
        for m in self.mid_modules:
            x = m(x, cond)
        for r0, r1, rs in self.up_modules:
            x = rs(r1(r0(torch.cat([x, skips.pop()], 1), cond), cond))
        return self.final_conv(x).transpose(1, 2)


class Ddim:
    """diffusers' DDIMScheduler as Diffusion Policy configures it: squared-cosine betas, 100 training
    steps, leading spacing, ε prediction, clipped x₀, ᾱ_final = 1, η = 0."""

    def __init__(self, train_steps=100, steps=10):
        def alpha_bar(s):
            return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [min(1 - alpha_bar((i + 1) / train_steps) / alpha_bar(i / train_steps), 0.999)
                 for i in range(train_steps)]
        self.ac = torch.cumprod(1 - torch.tensor(betas, dtype=torch.float32), 0)
        self.stride = train_steps // steps
        self.timesteps = [i * self.stride for i in reversed(range(steps))]

    def sample(self, x, eps_of):
        for t in self.timesteps:
            eps = eps_of(x, torch.tensor([t]))
            a = self.ac[t]
            a_prev = self.ac[t - self.stride] if t - self.stride >= 0 else torch.tensor(1.0)
            x0 = ((x - (1 - a).sqrt() * eps) / a.sqrt()).clamp(-1, 1)
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return x


def sub(state, prefix):
    """The tensors under `prefix.`, renamed without it, as float32."""
    p = prefix + "."
    return {k[len(p):]: v.float() for k, v in state.items() if k.startswith(p)}


def timed(f, iters):
    for _ in range(2):  # the same 2 warm-ups as the Rust side (plus the checked first call)
        f()
    out = []
    for _ in range(iters):
        t0 = time.perf_counter()
        f()
        out.append(time.perf_counter() - t0)
    out.sort()
    return out


def flops(f):
    with FlopCounterMode(display=False) as m:
        f()
    return m.get_total_flops()


def matmul_rate(iters, n=512):
    """GFLOP/s of an n×n×n float32 matmul: the machine's ceiling for these models."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    ts = timed(lambda: a @ b, iters)
    return 2 * n ** 3 / ts[len(ts) // 2] / 1e9


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--io", required=True, help="inputs and candle's outputs (r3dp-perf peer)")
    p.add_argument("--policy", required=True, help="policy checkpoint (safetensors)")
    p.add_argument("--policy-json", required=True, help="its json (model, views, camera_size, …)")
    p.add_argument("--tfpnet", required=True, help="TFPNet checkpoint (safetensors)")
    p.add_argument("--tfpnet-json", required=True)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--iters", type=int, default=20)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.set_grad_enabled(False)
    io = load_file(a.io)
    pol = load_file(a.policy)
    with open(a.policy_json) as f:
        pol_meta = json.load(f)
    meta = pol_meta["model"]

    resnet = ResNet18Gn(meta["resnet_width"])
    resnet.load_state_dict(sub(pol, "obs_encoder.resnet"), strict=True)
    unet_state = sub(pol, "model")
    dsed = meta["diffusion_step_embed_dim"]
    unet = ConditionalUnet1d(
        input_dim=unet_state["final_conv.1.weight"].shape[0],
        global_cond_dim=unet_state["down_modules.0.0.cond_encoder.1.weight"].shape[1] - dsed,
        dsed=dsed, down_dims=meta["down_dims"], k=meta["kernel_size"], groups=meta["n_groups"])
    unet.load_state_dict(unet_state, strict=True)
    tfp = tfpnet_mod.load(a.tfpnet, a.tfpnet_json)
    ddim = Ddim()
    # The whole observation encoder, when candle wrote its case (the geometric variants, r3dp and
    # dp-vggt-mvff) and the policy fuses 3-D tokens (`obs_encoder.mvff.*`); its own ResNet copy.
    enc = (mvff_mod.from_checkpoint(pol, pol_meta, ResNet18Gn(meta["resnet_width"]))
           if "obs.out" in io else None)

    cases = {
        "ResNet-18-GN": (lambda: resnet(io["resnet.images"]), "resnet.out"),
        "ConditionalUnet1D × 10 DDIM": (
            lambda: ddim.sample(io["ddim.x"], lambda x, t: unet(x, t, io["ddim.cond"])), "ddim.out"),
        "TFPNet": (lambda: tfp(io["tfpnet.prev"], io["tfpnet.images"]), "tfpnet.out"),
    }
    if enc is not None:
        # As the Rust side: cameras (K for the `camera_size` image) and PRoPE tables (the ResNet grid
        # of the policy's images) are built once, outside the timed call.
        cam_w, cam_h = pol_meta["camera_size"]
        cams = mvff_mod.Cameras(io["obs.K"], io["obs.T_cw"], cam_w, cam_h)
        _, _, h, w = io["obs.images"].shape
        prope = enc.prope_for(h, w)
        cases["ObsEncoder R3DP (ResNet + MVFF + keypoints)"] = (
            lambda: enc.encode(io["obs.images"], io["obs.feat3d"], cams, prope), "obs.out")
    out = {"torch": torch.__version__, "threads": a.threads, "iters": a.iters,
           "matmul_gflops": matmul_rate(a.iters), "models": {}}
    for name, (f, key) in cases.items():
        y = f()
        ref = io[key]
        ts = timed(f, a.iters)
        out["models"][name] = {
            "p50_s": ts[len(ts) // 2],
            "max_s": ts[-1],
            "flops": flops(f),
            "max_abs_diff": (y - ref).abs().max().item(),
            "max_abs_ref": ref.abs().max().item(),
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
