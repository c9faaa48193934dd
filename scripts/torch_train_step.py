#!/usr/bin/env python3
"""The PyTorch twin of `npf bench train-step`: the same step, timed the same way.

psi = enc(L=6) -> 4 x W softplus -> 1 on 16,384 random points in [-1, 1]^3; grad psi by
autograd (create_graph), loss = mean |grad psi - t1|^2 + mean(1 - cos(grad psi, t2)) +
mean(psi^2); one Adam step (lr 5e-4). One warm-up step, then the mean over 5 steps (3 at
W = 256). Prints JSON lines like `npf bench --json`. Threads: torch's default (all cores),
as rayon's in npf. Usage: python3 scripts/torch_train_step.py  (needs `pip install torch`).
"""
import json
import math
import time

import torch


def encode(p, levels):
    out = [p]
    for k in range(levels):
        f = (2.0**k) * math.pi
        out += [torch.sin(f * p), torch.cos(f * p)]
    return torch.cat(out, dim=1)


def main():
    torch.manual_seed(0)
    b = 16384
    for w in (64, 128, 256):
        layers = []
        d = 3 + 6 * 6
        for _ in range(4):
            layers += [torch.nn.Linear(d, w), torch.nn.Softplus()]
            d = w
        layers.append(torch.nn.Linear(d, 1))
        mlp = torch.nn.Sequential(*layers)
        opt = torch.optim.Adam(mlp.parameters(), lr=5e-4)
        p = torch.rand(b, 3) * 2 - 1
        t1 = torch.rand(b, 3) * 2 - 1
        t2 = torch.rand(b, 3) * 2 - 1

        def step():
            x = p.clone().requires_grad_(True)
            psi = mlp(encode(x, 6))
            (g,) = torch.autograd.grad(psi.sum(), x, create_graph=True)
            l2 = ((g - t1) ** 2).sum(dim=1).mean()
            cos = (g * t2).sum(dim=1) / (g.norm(dim=1).clamp_min(1e-6) * t2.norm(dim=1))
            loss = l2 + (1 - cos).mean() + (psi**2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

        step()
        reps = 3 if w >= 256 else 5
        t0 = time.perf_counter()
        for _ in range(reps):
            step()
        ms = (time.perf_counter() - t0) * 1e3 / reps
        case = f"W={w},B={b}"
        for metric, value, unit in (("ms_per_step", ms, "ms"), ("points_per_s", b / (ms / 1e3), "points/s")):
            print(json.dumps({"bench": "train-step-torch", "case": case, "metric": metric, "value": value, "unit": unit,
                              "threads": torch.get_num_threads(), "torch": torch.__version__}))


if __name__ == "__main__":
    main()
