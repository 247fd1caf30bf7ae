#!/usr/bin/env python3
"""Many synthetic relative-pose problems, written as a SuperGlue pose pairs file and `clustergnn
eval`-style result folders, so that the robust estimators can be compared on hundreds of pairs
instead of the dev set's 11 (where one pair moves an AUC by a point or more):

    python3 scripts/pose_synthetic.py runs/syn-pose --pairs 300 --seed 0
    python3 scripts/ransac_seeds.py --dataset runs/syn-pose/pairs.txt --seeds 3 \
        --estimator lo-ransac runs/syn-pose/results
    python3 scripts/estimators.py --dataset runs/syn-pose/pairs.txt --seeds 3 runs/syn-pose/results

Each pair: a 1296 x 968 camera (focal length 900-1400 px, principal point at the center), 3-D
points seen by the first camera at depths 1-20 m, a second camera turned by 3-30 degrees about a
random axis and moved 0.05-1 m in a random direction; the points both cameras see within the
image are the true matches, with Gaussian noise of 0.5-1.5 px in both images; a share of 20-60 %
of the matches (100-1200 in all) are outliers, random pixel pairs. The match scores are random
(they carry no information). The images are not needed (`clustergnn score` reads only the
pairs file and the results).

`--hard` makes the problems of the dev set's worst pairs: 30-300 matches, 30-75 % outliers,
0.5-2 px noise, and in half of the pairs a dominant plane (a random plane 2-10 m in front of
the first camera) holding 60-90 % of the true matches (indoor scenes, facades), where the
5-point solutions of a plane's samples are ambiguous.
"""
import argparse
import json
from pathlib import Path

import numpy as np

W, H = 1296, 968


def rotation(axis, angle):
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def pair(rng, hard=False):
    f = rng.uniform(900, 1400)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    while True:
        R = rotation(rng.normal(size=3), np.radians(rng.uniform(3, 30)))
        t = rng.normal(size=3)
        t *= rng.uniform(0.05, 1.0) / np.linalg.norm(t)
        if hard:
            n = int(rng.integers(30, 301))
            outlier_share = rng.uniform(0.3, 0.75)
        else:
            n = int(rng.integers(100, 1201))
            outlier_share = rng.uniform(0.2, 0.6)
        n_in = max(int(round(n * (1 - outlier_share))), 8)
        # Points in front of camera 0, seen inside its image.
        m = 8 * n_in
        px = np.c_[rng.uniform(0, W, m), rng.uniform(0, H, m), np.ones(m)]
        rays = (np.linalg.inv(K) @ px.T).T
        depth = rng.uniform(1, 20, m)
        if hard and rng.uniform() < 0.5:
            # A plane n.X = d (normal within 60 degrees of the optical axis) holds a share of
            # the points: their depth is where their ray meets it.
            normal = np.array([0, 0, 1.0]) + rng.uniform(-1, 1, 3) * [1.7, 1.7, 0]
            normal /= np.linalg.norm(normal)
            on_plane = rng.uniform(size=m) < rng.uniform(0.6, 0.9)
            depth = np.where(on_plane, rng.uniform(2, 10) / (rays @ normal), depth)
        X0 = rays * depth[:, None]
        X1 = X0 @ R.T + t
        ok = (X0[:, 2] > 0.5) & (X0[:, 2] < 100) & (X1[:, 2] > 0.5)
        p1 = (K @ X1.T).T
        p1 = p1[:, :2] / p1[:, 2:]
        ok &= (p1[:, 0] >= 0) & (p1[:, 0] < W) & (p1[:, 1] >= 0) & (p1[:, 1] < H)
        if ok.sum() >= n_in:
            break
    idx = np.flatnonzero(ok)[:n_in]
    sigma = rng.uniform(0.5, 2.0) if hard else rng.uniform(0.5, 1.5)
    k0 = px[idx, :2] + rng.normal(0, sigma, (n_in, 2))
    k1 = p1[idx] + rng.normal(0, sigma, (n_in, 2))
    n_out = n - n_in
    o0 = np.c_[rng.uniform(0, W, n_out), rng.uniform(0, H, n_out)]
    o1 = np.c_[rng.uniform(0, W, n_out), rng.uniform(0, H, n_out)]
    k0, k1 = np.r_[k0, o0], np.r_[k1, o1]
    order = rng.permutation(len(k0))
    k0, k1 = k0[order], k1[order]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    rec = {
        "keypoints0": k0.tolist(),
        "keypoints1": k1.tolist(),
        "matches": [[i, i] for i in range(len(k0))],
        "scores": rng.uniform(0, 1, len(k0)).tolist(),
    }
    return K, T, rec, (n, n_in, sigma)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--pairs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hard", action="store_true", help="fewer matches, more outliers and noise, planes")
    a = ap.parse_args()
    out = Path(a.out)
    res = out / "results"
    res.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(a.seed)
    lines = []
    for i in range(a.pairs):
        K, T, rec, _ = pair(rng, a.hard)
        k = " ".join(f"{v:.10g}" for v in K.ravel())
        lines.append(f"s{i}_0.png s{i}_1.png 0 0 {k} {k} " + " ".join(f"{v:.12g}" for v in T.ravel()))
        (res / f"{i}.json").write_text(json.dumps(rec))
    (out / "pairs.txt").write_text("\n".join(lines) + "\n")
    print(f"{a.pairs} pairs in {out}")


if __name__ == "__main__":
    main()
