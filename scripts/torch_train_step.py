#!/usr/bin/env python3
"""The PyTorch twin of `npf bench train-step`: the same step, timed the same way.

psi = enc(L=6) -> 4 x W softplus -> 1 on 16,384 random points in [-1, 1]^3; grad psi,
loss = mean |grad psi - t1|^2 + mean(1 - cos(grad psi, t2)) + mean(psi^2); one Adam step
(lr 5e-4). One warm-up step, then the mean over 5 steps (3 at W = 256, 2 at W = 512). Prints
JSON lines like `npf bench --json`. Threads: torch's default (all cores), as rayon's in npf.

grad psi is by autograd's double backward (create_graph), or with --hand written out as
npf's fused op does it: forward-mode tangents through each layer (d softplus = sigmoid), so
the backward pass is a plain first-order one. --bf16 runs the step under
`torch.autocast("cpu", dtype=torch.bfloat16)` (what a PyTorch user would write; on a CPU with
AMX or AVX-512 BF16 oneDNN uses them, elsewhere it emulates bf16). Weights stay f32.

Usage: python3 scripts/torch_train_step.py [--bf16] [--hand] [--widths 128,512]
(needs `pip install torch`).
"""
import argparse
import contextlib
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


def encode_with_tangents(p, levels):
    """enc(p) and d enc / d p_j for j = 0, 1, 2 (each B x D)."""
    b = p.shape[0]
    eye = torch.eye(3, dtype=p.dtype)
    vals = [p]
    tans = [[eye[j].expand(b, 3)] for j in range(3)]
    for k in range(levels):
        f = (2.0**k) * math.pi
        s, c = torch.sin(f * p), torch.cos(f * p)
        vals += [s, c]
        for j in range(3):
            e = eye[j].expand(b, 3)
            tans[j] += [f * c * e, -f * s * e]
    return torch.cat(vals, dim=1), [torch.cat(t, dim=1) for t in tans]


def psi_and_grad_by_hand(linears, x, dxs):
    """psi and its gradient by forward tangents through Linear + Softplus layers."""
    h, ts = x, dxs
    for lin in linears[:-1]:
        z = lin(h)
        tz = [t @ lin.weight.t() for t in ts]
        s = torch.sigmoid(z)
        h = torch.nn.functional.softplus(z)
        ts = [s * t for t in tz]
    last = linears[-1]
    psi = last(h)
    g = torch.cat([t @ last.weight.t() for t in ts], dim=1)
    return psi, g


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bf16", action="store_true", help="torch.autocast on CPU with bfloat16")
    ap.add_argument("--hand", action="store_true", help="grad psi by forward tangents (no double backward)")
    ap.add_argument("--widths", default="64,128,256,512")
    args = ap.parse_args()
    torch.manual_seed(0)
    b = 16384
    for w in [int(v) for v in args.widths.split(",")]:
        linears = []
        d = 3 + 6 * 6
        for _ in range(4):
            linears.append(torch.nn.Linear(d, w))
            d = w
        linears.append(torch.nn.Linear(d, 1))
        params = [q for lin in linears for q in lin.parameters()]
        opt = torch.optim.Adam(params, lr=5e-4)
        p = torch.rand(b, 3) * 2 - 1
        t1 = torch.rand(b, 3) * 2 - 1
        t2 = torch.rand(b, 3) * 2 - 1

        def autocast():
            if args.bf16:
                return torch.autocast("cpu", dtype=torch.bfloat16)
            return contextlib.nullcontext()

        def step():
            with autocast():
                if args.hand:
                    x, dxs = encode_with_tangents(p, 6)
                    psi, g = psi_and_grad_by_hand(linears, x, dxs)
                else:
                    x = p.clone().requires_grad_(True)
                    h = encode(x, 6)
                    for lin in linears[:-1]:
                        h = torch.nn.functional.softplus(lin(h))
                    psi = linears[-1](h)
                    (g,) = torch.autograd.grad(psi.sum(), x, create_graph=True)
                g, psi = g.float(), psi.float()
                l2 = ((g - t1) ** 2).sum(dim=1).mean()
                cos = (g * t2).sum(dim=1) / (g.norm(dim=1).clamp_min(1e-6) * t2.norm(dim=1))
                loss = l2 + (1 - cos).mean() + (psi**2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

        step()
        reps = 2 if w >= 512 else 3 if w >= 256 else 5
        t0 = time.perf_counter()
        for _ in range(reps):
            step()
        ms = (time.perf_counter() - t0) * 1e3 / reps
        case = f"W={w},B={b},{'bf16' if args.bf16 else 'f32'}{',hand' if args.hand else ''}"
        for metric, value, unit in (("ms_per_step", ms, "ms"), ("points_per_s", b / (ms / 1e3), "points/s")):
            print(json.dumps({"bench": "train-step-torch", "case": case, "metric": metric, "value": value, "unit": unit,
                              "threads": torch.get_num_threads(), "torch": torch.__version__}), flush=True)


if __name__ == "__main__":
    main()
