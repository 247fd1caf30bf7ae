#!/usr/bin/env python3
"""The `superglue` preset's architecture in PyTorch, timed next to ours, alternating, one thread.

Same blocks as src/model: keypoint encoder MLP (3 -> 32 -> 64 -> 128 -> 256 -> 256, LayerNorm +
ReLU between layers), descriptor projection 128 -> 256, 18 attentional layers (self/cross
alternating, 4 heads, materialized einsum attention as in the original SuperGlue, message MLP
512 -> 512 -> 256), final projection, dustbin, log-space Sinkhorn (100 iterations).
Random weights and random features (keypoints uniform in 1024 x 768, unit descriptors), as in
`clustergnn bench`.

    pip install torch numpy
    python3 scripts/superglue_torch.py --binary target/release/clustergnn --keypoints 2048 --rounds 3

Prints one JSON line per measurement and the medians with the ratios at the end.
"""
import argparse
import json
import statistics
import subprocess
import time

import torch
from torch import nn


def mlp(channels):
    layers = []
    for i in range(1, len(channels)):
        layers.append(nn.Linear(channels[i - 1], channels[i]))
        if i < len(channels) - 1:
            layers.append(nn.LayerNorm(channels[i]))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Attn(nn.Module):
    def __init__(self, d, h):
        super().__init__()
        self.h = h
        self.q, self.k, self.v, self.merge = (nn.Linear(d, d) for _ in range(4))
        self.mlp = mlp([2 * d, 2 * d, d])

    def forward(self, x, src):
        n, d = x.shape
        dh = d // self.h
        q = self.q(x).view(n, self.h, dh)
        k = self.k(src).view(-1, self.h, dh)
        v = self.v(src).view(-1, self.h, dh)
        scores = torch.einsum("nhd,mhd->hnm", q, k) / dh**0.5
        prob = scores.softmax(dim=-1)
        msg = torch.einsum("hnm,mhd->nhd", prob, v).reshape(n, d)
        return x + self.mlp(torch.cat([x, self.merge(msg)], dim=1))


class SuperGlueLike(nn.Module):
    def __init__(self, d=256, h=4, layers=18, iters=100):
        super().__init__()
        self.kenc = mlp([3, 32, 64, 128, 256, d])
        self.proj = nn.Linear(128, d)
        self.layers = nn.ModuleList(Attn(d, h) for _ in range(layers))
        self.final = nn.Linear(d, d)
        self.bin = nn.Parameter(torch.tensor(1.0))
        self.iters = iters

    def forward(self, k0, s0, d0, k1, s1, d1, size):
        w, h = size
        c = torch.tensor([w / 2, h / 2])
        sc = 0.7 * max(w, h)
        x0 = self.proj(d0) + self.kenc(torch.cat([(k0 - c) / sc, s0[:, None]], 1))
        x1 = self.proj(d1) + self.kenc(torch.cat([(k1 - c) / sc, s1[:, None]], 1))
        for i, layer in enumerate(self.layers):
            if i % 2 == 0:
                x0, x1 = layer(x0, x0), layer(x1, x1)
            else:
                x0, x1 = layer(x0, x1), layer(x1, x0)
        m0, m1 = self.final(x0), self.final(x1)
        s = m0 @ m1.t() / m0.shape[1] ** 0.5
        return log_ot(s, self.bin, self.iters)


def log_ot(scores, alpha, iters):
    n, m = scores.shape
    bins0 = alpha.expand(n, 1)
    bins1 = alpha.expand(1, m)
    couplings = torch.cat([torch.cat([scores, bins0], 1), torch.cat([bins1, alpha.view(1, 1)], 1)], 0)
    norm = -torch.tensor(float(n + m)).log()
    log_mu = torch.cat([norm.expand(n), torch.tensor(float(m)).log()[None] + norm])
    log_nu = torch.cat([norm.expand(m), torch.tensor(float(n)).log()[None] + norm])
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v[None, :], dim=1)
        v = log_nu - torch.logsumexp(couplings + u[:, None], dim=0)
    return couplings + u[:, None] + v[None, :] - norm


def features(n, seed):
    g = torch.Generator().manual_seed(seed)
    k = torch.rand(n, 2, generator=g) * torch.tensor([1024.0, 768.0])
    s = torch.rand(n, generator=g)
    d = torch.nn.functional.normalize(torch.rand(n, 128, generator=g) * 2 - 1, dim=1)
    return k, s, d


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("--keypoints", type=int, default=2048)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--head", default="sinkhorn")
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = SuperGlueLike(iters=100).eval()
    k0, s0, d0 = features(a.keypoints, 1)
    k1, s1, d1 = features(a.keypoints, 2)
    times = {"torch": [], "ours-plain": [], "ours-fused": []}
    with torch.inference_mode():
        model(k0, s0, d0, k1, s1, d1, (1024, 768))  # warm-up
        for r in range(a.rounds):
            t = time.perf_counter()
            model(k0, s0, d0, k1, s1, d1, (1024, 768))
            times["torch"].append((time.perf_counter() - t) * 1e3)
            print(json.dumps({"round": r, "impl": "torch", "ms": times["torch"][-1]}), flush=True)
            for attention in ["plain", "fused"]:
                out = subprocess.run(
                    [a.binary, "dev", "bench-one", "--preset", "superglue", "--keypoints", str(a.keypoints),
                     "--repeats", "1", "--attention", attention, "--head", a.head],
                    env={"RAYON_NUM_THREADS": "1"}, capture_output=True, text=True, check=True)
                row = json.loads(out.stdout)
                times[f"ours-{attention}"].append(row["median_ms"])
                print(json.dumps({"round": r, "impl": f"ours-{attention}", "ms": row["median_ms"]}), flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(json.dumps({"keypoints": a.keypoints, "threads": 1, "median_ms": med,
                      "ours_plain_over_torch": med["ours-plain"] / med["torch"],
                      "ours_fused_over_torch": med["ours-fused"] / med["torch"]}))


if __name__ == "__main__":
    main()
