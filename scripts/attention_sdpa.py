#!/usr/bin/env python3
"""One self-attention layer with its MLP (d = 256, 4 heads), ours (fused kernel) next to
PyTorch's F.scaled_dot_product_attention, alternating, at 1 and 2 threads.

    pip install torch numpy
    python3 scripts/attention_sdpa.py --binary target/release/clustergnn

Forward at 1024, 2048, 4096, 8192 tokens; forward + backward at 1024 and 2048. Ours runs in a
child process per measurement (`clustergnn dev bench-layer`, median of --repeats after a warm-up,
peak RSS minus RSS before); PyTorch in this process, median of the same number of repeats.
Each case alternates the two --rounds times; a row gives the median over rounds of each side,
their ratio, and every round's ratio (the machine is noisy).
"""
import argparse
import json
import statistics
import subprocess
import time

import torch
import torch.nn.functional as F
from torch import nn


class Layer(nn.Module):
    def __init__(self, d=256, h=4):
        super().__init__()
        self.h = h
        self.q, self.k, self.v, self.merge = (nn.Linear(d, d) for _ in range(4))
        self.mlp = nn.Sequential(nn.Linear(2 * d, 2 * d), nn.LayerNorm(2 * d), nn.ReLU(), nn.Linear(2 * d, d))

    def forward(self, x):
        n, d = x.shape
        split = lambda t: t.view(n, self.h, d // self.h).transpose(0, 1)[None]
        o = F.scaled_dot_product_attention(split(self.q(x)), split(self.k(x)), split(self.v(x)))
        o = o[0].transpose(0, 1).reshape(n, d)
        return x + self.mlp(torch.cat([x, self.merge(o)], 1))


def time_torch(n, backward, repeats):
    layer = Layer()
    x = torch.randn(n, 256, requires_grad=backward)
    def run():
        if backward:
            layer(x).sum().backward()
        else:
            with torch.inference_mode():
                layer(x)
    run()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        run()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--rounds", type=int, default=1)
    a = ap.parse_args()
    rows = []
    for threads in [int(t) for t in a.threads.split(",")]:
        torch.set_num_threads(threads)
        cases = [(n, False) for n in (1024, 2048, 4096, 8192)] + [(n, True) for n in (1024, 2048)]
        for n, backward in cases:
            cmd = [a.binary, "dev", "bench-layer", "--tokens", str(n), "--repeats", str(a.repeats)]
            if backward:
                cmd.append("--backward")
            t_torch, t_ours, peaks = [], [], []
            for _ in range(a.rounds):
                t_torch.append(time_torch(n, backward, a.repeats))
                out = subprocess.run(cmd, env={"RAYON_NUM_THREADS": str(threads)}, capture_output=True, text=True, check=True)
                ours = json.loads(out.stdout)
                t_ours.append(ours["median_ms"])
                peaks.append(ours["peak_mb"])
            tt, to = statistics.median(t_torch), statistics.median(t_ours)
            row = {"threads": threads, "tokens": n, "backward": backward, "torch_sdpa_ms": tt,
                   "ours_ms": to, "ours_peak_mb": max(peaks), "ours_over_torch": to / tt,
                   "round_ratios": [round(o / t, 3) for o, t in zip(t_ours, t_torch)]}
            rows.append(row)
            print(json.dumps(row), flush=True)

if __name__ == "__main__":
    main()
