# Copy of /work/refwork/gen_fixtures.py: generator for numerical reference fixtures (tests/data/*.safetensors).
#
# This script is our own code; it only *imports* the upstream reference
# implementations, which must be importable (on PYTHONPATH):
#
#   * diffusers (pip)                          -> DDIMScheduler
#   * real-stanford/diffusion_policy checkout  -> ConditionalUnet1D
#       git clone https://github.com/real-stanford/diffusion_policy \
#           /work/refwork/diffusion_policy   (only diffusion_policy/model/ is needed)
#   * liruilong940607/prope checkout           -> prope.per_img_camera.prope_dot_product_attention
#       git clone https://github.com/liruilong940607/prope /work/refwork/prope
#
# The script adds /work/refwork/diffusion_policy and /work/refwork/prope to
# sys.path itself (override with DP_ROOT / PROPE_ROOT env vars), and writes to
# OUT_DIR (default /work/main/tests/data).
#
# Regenerate:  /work/refwork/venv/bin/python /work/refwork/gen_fixtures.py
# See REFERENCE.md next to the fixtures for versions, commits and seeds.

import os
import sys

DP_ROOT = os.environ.get("DP_ROOT", "/work/refwork/diffusion_policy")
PROPE_ROOT = os.environ.get("PROPE_ROOT", "/work/refwork/prope")
OUT_DIR = os.environ.get("OUT_DIR", "/work/main/tests/data")
for p in (DP_ROOT, PROPE_ROOT):
    if p not in sys.path:
        sys.path.insert(0, p)

import numpy as np
import torch
from safetensors.torch import save_file

torch.set_num_threads(1)
np.random.seed(0)
torch.manual_seed(0)


def _save(tensors, name):
    path = os.path.join(OUT_DIR, name)
    save_file({k: v.detach().contiguous() for k, v in tensors.items()}, path)
    print(f"wrote {path} ({os.path.getsize(path)} bytes)")


# ---------------------------------------------------------------------------
# A. DDIM scheduler (diffusers)
# ---------------------------------------------------------------------------
def gen_ddim():
    from diffusers import DDIMScheduler

    def make():
        s = DDIMScheduler(
            num_train_timesteps=100,
            beta_schedule="squaredcos_cap_v2",
            clip_sample=True,
            set_alpha_to_one=True,
            steps_offset=0,
            prediction_type="epsilon",
        )
        s.set_timesteps(10)
        return s

    sched = make()
    out = {
        "alphas_cumprod": sched.alphas_cumprod.to(torch.float32).clone(),
        "betas": sched.betas.to(torch.float32).clone(),
        "timesteps": sched.timesteps.to(torch.int64).clone(),
    }

    def eps_model(x, t):
        return 0.1 * x + 0.01 * t.to(torch.float32) / 100.0

    def run_trace(x_init):
        s = make()
        x = x_init.clone()
        steps = []
        for t in s.timesteps:
            eps = eps_model(x, t)
            x = s.step(eps, t, x).prev_sample  # eta=0 default
            steps.append(x.clone())
        return torch.stack(steps, 0)

    g = torch.Generator().manual_seed(0)
    x_init = torch.randn(2, 8, 3, generator=g, dtype=torch.float32)
    out["x_init"] = x_init
    out["trace"] = run_trace(x_init)

    x_init3 = torch.tensor([-1.5, 0.0, 0.7], dtype=torch.float32)
    out["x_init3"] = x_init3
    out["trace3"] = run_trace(x_init3)

    # single step with large values (clip_sample matters)
    g = torch.Generator().manual_seed(1)
    step_x = 3.0 * torch.randn(2, 8, 3, generator=g)
    step_eps = torch.randn(2, 8, 3, generator=g)
    s = make()
    step_out = s.step(step_eps, 50, step_x).prev_sample
    out["step_x"] = step_x
    out["step_eps"] = step_eps
    out["step_t"] = torch.tensor([50], dtype=torch.int64)
    out["step_out"] = step_out

    # add_noise
    g = torch.Generator().manual_seed(2)
    noise_x0 = torch.randn(2, 8, 3, generator=g)
    noise_eps = torch.randn(2, 8, 3, generator=g)
    noise_t = torch.tensor([7, 93], dtype=torch.int64)
    s = make()
    out["noise_x0"] = noise_x0
    out["noise_eps"] = noise_eps
    out["noise_t"] = noise_t
    out["noise_out"] = s.add_noise(noise_x0, noise_eps, noise_t)

    _save(out, "ddim_reference.safetensors")


# ---------------------------------------------------------------------------
# B. ConditionalUnet1D (diffusion_policy)
# ---------------------------------------------------------------------------
def gen_unet1d():
    from diffusion_policy.model.diffusion.conditional_unet1d import ConditionalUnet1D

    torch.manual_seed(0)
    model = ConditionalUnet1D(
        input_dim=3,
        local_cond_dim=None,
        global_cond_dim=5,
        diffusion_step_embed_dim=8,
        down_dims=[8, 16, 32],
        kernel_size=5,
        n_groups=2,
        cond_predict_scale=True,
    )
    g = torch.Generator().manual_seed(1234)
    with torch.no_grad():
        for _, p in model.named_parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    model.eval()

    sd = model.state_dict()
    weights = {k: v.to(torch.float32).clone() for k, v in sd.items()}
    _save(weights, "unet1d_weights.safetensors")
    with open(os.path.join(OUT_DIR, "unet1d_keys.txt"), "w") as f:
        for k, v in sd.items():
            f.write(f"{k}\t{list(v.shape)}\n")
    print(f"wrote unet1d_keys.txt ({len(sd)} keys)")

    g = torch.Generator().manual_seed(5678)
    sample = torch.randn(2, 8, 3, generator=g)
    global_cond = torch.randn(2, 5, generator=g)
    timestep = torch.tensor([3, 71], dtype=torch.int64)
    with torch.no_grad():
        output = model(sample, timestep, global_cond=global_cond)
        output_t42 = model(
            sample, torch.tensor(42, dtype=torch.int64), global_cond=global_cond
        )
    _save(
        {
            "sample": sample,
            "timestep": timestep,
            "global_cond": global_cond,
            "output": output,
            "output_t42": output_t42,
        },
        "unet1d_io.safetensors",
    )


# ---------------------------------------------------------------------------
# C. PRoPE attention (float64)
# ---------------------------------------------------------------------------
def gen_prope():
    from prope.per_img_camera import prope_dot_product_attention

    # Upstream's _lift_K allocates with torch.zeros(...) without dtype, so the
    # default dtype must be float64 for a float64 run (upstream's own test does
    # the same: torch.set_default_dtype(torch.float64)).
    prev = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        B, H, C, PX, PY, D = 1, 2, 2, 3, 2, 16
        W, HH = 42, 28
        S = C * PX * PY
        g = torch.Generator().manual_seed(0)
        q = torch.randn(B, H, S, D, generator=g, dtype=torch.float64)
        k = torch.randn(B, H, S, D, generator=g, dtype=torch.float64)
        v = torch.randn(B, H, S, D, generator=g, dtype=torch.float64)

        viewmats = torch.zeros(B, C, 4, 4, dtype=torch.float64)
        for c in range(C):
            a = torch.randn(3, 3, generator=g, dtype=torch.float64)
            qm, r = torch.linalg.qr(a)
            qm = qm * torch.sign(torch.diagonal(r))[None, :]
            if torch.det(qm) < 0:
                qm[:, 2] = -qm[:, 2]
            t = torch.randn(3, generator=g, dtype=torch.float64)
            viewmats[0, c, :3, :3] = qm
            viewmats[0, c, :3, 3] = t
            viewmats[0, c, 3, 3] = 1.0

        Ks = torch.zeros(B, C, 3, 3, dtype=torch.float64)
        fx = [40.0, 41.5]
        fy = [38.0, 37.2]
        cx = [21.0, 20.3]
        cy = [14.0, 14.6]
        for c in range(C):
            Ks[0, c, 0, 0] = fx[c]
            Ks[0, c, 1, 1] = fy[c]
            Ks[0, c, 0, 2] = cx[c]
            Ks[0, c, 1, 2] = cy[c]
            Ks[0, c, 2, 2] = 1.0

        out = prope_dot_product_attention(
            q,
            k,
            v,
            viewmats=viewmats,
            Ks=Ks,
            patches_x=PX,
            patches_y=PY,
            image_width=W,
            image_height=HH,
        )
        assert out.dtype == torch.float64
    finally:
        torch.set_default_dtype(prev)

    _save(
        {"q": q, "k": k, "v": v, "viewmats": viewmats, "Ks": Ks, "out": out},
        "prope_reference.safetensors",
    )


if __name__ == "__main__":
    os.makedirs(OUT_DIR, exist_ok=True)
    gen_ddim()
    gen_unet1d()
    gen_prope()
    import diffusers

    print("torch", torch.__version__, "diffusers", diffusers.__version__, "numpy", np.__version__)
