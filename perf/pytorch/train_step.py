"""The ResNet-18-GN + ConditionalUnet1D training step of `r3dp-perf train-step`, in PyTorch eager.

Written from the shapes of our Rust models (width-16 ResNet-18 with GroupNorm(C/16), pooled per
view, into the `cpu_small` ConditionalUnet1D: step embedding 64, down dims 32/64/128, kernel 5,
8 groups, FiLM scale and bias), so both sides do the same arithmetic. Prints one JSON object with
the median forward, backward and whole-step seconds. Never run in CI.
"""

import argparse
import json
import math
import statistics
import time

import torch
from torch import nn
import torch.nn.functional as F

VIEWS, HEIGHT, WIDTH = 2, 126, 224
ACTION_DIM, HORIZON, WIDTH_RESNET = 14, 16, 16


def gn(c):
    return nn.GroupNorm(c // 16, c)


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = gn(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = gn(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), gn(cout))

    def forward(self, x):
        h = F.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        return F.relu(h + (x if self.down is None else self.down(x)))


class ResNet18Gn(nn.Module):
    def __init__(self, w):
        super().__init__()
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = gn(w)
        layers, cin = [], w
        for i, c in enumerate([w, 2 * w, 4 * w, 8 * w]):
            s = 1 if i == 0 else 2
            layers += [BasicBlock(cin, c, s), BasicBlock(c, c, 1)]
            cin = c
        self.layers = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, x):
        x = (x * 2 - 1 - self.mean) / self.std
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
        return self.layers(x).mean(dim=(2, 3))


class Conv1dBlock(nn.Module):
    def __init__(self, cin, cout, k, groups):
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, k, padding=k // 2)
        self.norm = nn.GroupNorm(groups, cout)

    def forward(self, x):
        return F.mish(self.norm(self.conv(x)))


class ResBlock(nn.Module):
    def __init__(self, cin, cout, cond_dim, k=5, groups=8):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(cin, cout, k, groups), Conv1dBlock(cout, cout, k, groups)])
        self.cond = nn.Linear(cond_dim, 2 * cout)
        self.cout = cout
        self.res = nn.Conv1d(cin, cout, 1) if cin != cout else None

    def forward(self, x, cond):
        h = self.blocks[0](x)
        e = self.cond(F.mish(cond)).unsqueeze(-1)
        h = h * e[:, : self.cout] + e[:, self.cout :]
        h = self.blocks[1](h)
        return h + (x if self.res is None else self.res(x))


class Unet1d(nn.Module):
    def __init__(self, input_dim, global_cond_dim, dsed=64, dims=(32, 64, 128)):
        super().__init__()
        self.dsed = dsed
        self.step = nn.Sequential(nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed))
        cd = dsed + global_cond_dim
        io = list(zip([input_dim, *dims[:-1]], dims))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(io):
            last = i == len(io) - 1
            self.down.append(nn.ModuleList([ResBlock(a, b, cd), ResBlock(b, b, cd),
                                             nn.Identity() if last else nn.Conv1d(b, b, 3, 2, 1)]))
        self.mid = nn.ModuleList([ResBlock(dims[-1], dims[-1], cd), ResBlock(dims[-1], dims[-1], cd)])
        self.up = nn.ModuleList()
        for a, b in reversed(io[1:]):
            self.up.append(nn.ModuleList([ResBlock(2 * b, a, cd), ResBlock(a, a, cd),
                                           nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(dims[0], dims[0], 5, 8), nn.Conv1d(dims[0], input_dim, 1))

    def forward(self, sample, t, global_cond):
        half = self.dsed // 2
        freq = torch.exp(torch.arange(half) * -(math.log(10000) / (half - 1)))
        arg = t.float()[:, None] * freq[None]
        emb = self.step(torch.cat([arg.sin(), arg.cos()], -1))
        cond = torch.cat([emb, global_cond], -1)
        x, skips = sample.transpose(1, 2), []
        for r0, r1, rs in self.down:
            x = r1(r0(x, cond), cond)
            skips.append(x)
            x = rs(x)
        for m in self.mid:
            x = m(x, cond)
        for r0, r1, rs in self.up:
            x = rs(r1(r0(torch.cat([x, skips.pop()], 1), cond), cond))
        return self.final(x).transpose(1, 2)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--iters", type=int, default=5)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    resnet, unet = ResNet18Gn(WIDTH_RESNET), None
    unet = Unet1d(ACTION_DIM, VIEWS * 8 * WIDTH_RESNET)
    params = list(resnet.parameters()) + list(unet.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4)
    b = a.batch
    imgs = torch.rand(b * VIEWS, 3, HEIGHT, WIDTH)
    noise = torch.randn(b, HORIZON, ACTION_DIM)
    noisy = torch.randn(b, HORIZON, ACTION_DIM) * 0.8 + noise * 0.6
    t = torch.tensor([(i * 37) % 100 for i in range(b)])
    fw, bw, st = [], [], []
    for i in range(a.iters + 1):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        cond = resnet(imgs).reshape(b, -1)
        loss = F.mse_loss(unet(noisy, t, cond), noise)
        loss.item()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        if i > 0:
            fw.append(t1 - t0)
            bw.append(t2 - t1)
            st.append(t3 - t0)
    print(json.dumps({
        "torch": torch.__version__,
        "threads": a.threads,
        "parameters": sum(x.numel() for x in params),
        "forward_s": statistics.median(fw),
        "backward_s": statistics.median(bw),
        "step_s": statistics.median(st),
    }))


if __name__ == "__main__":
    main()
