#!/usr/bin/env python3
"""Our absolute pose (clustergnn.geometry.absolute_pose) against PoseLib 2.0.5
(estimate_absolute_pose) and pycolmap 4.2 (estimate_and_refine_absolute_pose) on the same
synthetic 2D-3D correspondences: a random camera, points 3-10 units in front of it, Gaussian
pixel noise, a share of outliers (random pixels), every combination of --outliers and --noise.

For each estimator: the share of problems whose pose is within (0.005 units, 0.05 deg), (0.02,
0.2), (0.25, 2) of the truth, the median errors, and the time per problem; each share with its
standard error over problems, and ours minus each other's with the standard error of the paired
difference. Every estimator sees the same correspondences; all at the same threshold (px).

    python3 scripts/absolute_pose_versus.py --problems 200 --seed 0
"""
import argparse
import time

import numpy as np

import clustergnn.geometry as geometry

LEVELS = [(0.005, 0.05), (0.02, 0.2), (0.25, 2.0)]


def rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def problem(rng, n, outliers, noise, f=800.0, w=1024, h=768):
    R, t = rotation(rng), rng.uniform(-3, 3, 3)
    px = np.stack([rng.uniform(0, w, n), rng.uniform(0, h, n)], 1)
    depth = rng.uniform(3, 10, n)
    cam = np.stack([(px[:, 0] - w / 2) / f * depth, (px[:, 1] - h / 2) / f * depth, depth], 1)
    world = (cam - t) @ R
    obs = px + rng.normal(0, noise, px.shape)
    bad = rng.random(n) < outliers
    obs[bad] = np.stack([rng.uniform(0, w, bad.sum()), rng.uniform(0, h, bad.sum())], 1)
    camera = {"model": "SIMPLE_PINHOLE", "width": w, "height": h, "params": [f, w / 2, h / 2]}
    return obs, world, camera, R, t


def errors(R, t, Rt, tt):
    if R is None:
        return np.inf, np.inf
    c, ct = -R.T @ t, -Rt.T @ tt
    a = np.degrees(np.arccos(np.clip((np.trace(R.T @ Rt) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(c - ct)), float(a)


def ours(p2, p3, camera, threshold, seed):
    r = geometry.absolute_pose(p2, p3, camera, threshold=threshold, seed=seed)
    return (None, None) if r is None else (r["R"], r["t"])


def poselib_pose(p2, p3, camera, threshold, seed):
    import poselib
    pose, _ = poselib.estimate_absolute_pose(
        p2, p3, camera, {"max_reproj_error": threshold, "seed": seed}, {})
    return pose.R, pose.t


def pycolmap_pose(p2, p3, camera, threshold, seed):
    import pycolmap
    cam = pycolmap.Camera(model=camera["model"], width=camera["width"],
                          height=camera["height"], params=camera["params"])
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = threshold
    opts.ransac.random_seed = seed
    r = pycolmap.estimate_and_refine_absolute_pose(p2, p3, cam, estimation_options=opts)
    if r is None:
        return None, None
    T = r["cam_from_world"]
    return T.rotation.matrix(), np.asarray(T.translation)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", type=int, default=100, help="problems per (outliers, noise)")
    ap.add_argument("--points", type=int, nargs=2, default=[30, 500], help="min and max points")
    ap.add_argument("--outliers", type=float, nargs="+", default=[0.0, 0.2, 0.4, 0.6, 0.8])
    ap.add_argument("--noise", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--threshold", type=float, default=12.0, help="px, hloc's 12 by default")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    estimators = {"ours": ours, "poselib": poselib_pose, "pycolmap": pycolmap_pose}
    rng = np.random.default_rng(args.seed)
    rows = []  # (outliers, noise, estimator, pos err, rot err, seconds)
    for out in args.outliers:
        for noise in args.noise:
            for k in range(args.problems):
                n = int(rng.integers(args.points[0], args.points[1] + 1))
                p2, p3, camera, R, t = problem(rng, n, out, noise)
                for name, fn in estimators.items():
                    s = time.perf_counter()
                    Re, te = fn(p2, p3, camera, args.threshold, args.seed + k)
                    dt = time.perf_counter() - s
                    rows.append((out, noise, name, *errors(Re, te, R, t), dt))
    rows = np.array(rows, dtype=object)
    head = "| outliers | estimator | " + " | ".join(
        f"({d} u, {a} deg)" for d, a in LEVELS) + " | median pos / rot | ms |"
    print(f"{args.problems} problems per cell, noise {args.noise} px pooled, threshold "
          f"{args.threshold} px, {args.points[0]}-{args.points[1]} points, seed {args.seed}\n")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for out in args.outliers + ["all"]:
        sel = rows[:, 0] == out if out != "all" else np.ones(len(rows), bool)
        within = {}
        for name in estimators:
            r = rows[sel & (rows[:, 2] == name)]
            pos, rot, sec = r[:, 3].astype(float), r[:, 4].astype(float), r[:, 5].astype(float)
            within[name] = [(pos < d) & (rot < a) for d, a in LEVELS]
            cells = []
            for w in within[name]:
                m = 100 * w.mean()
                se = 100 * w.std(ddof=1) / np.sqrt(len(w)) if len(w) > 1 else 0.0
                cells.append(f"{m:.1f} +- {se:.1f}")
            print(f"| {out} | {name} | " + " | ".join(cells) +
                  f" | {np.median(pos):.4f} / {np.median(rot):.3f} | {1e3 * sec.mean():.1f} |")
        for other in ["poselib", "pycolmap"]:
            cells = []
            for a, b in zip(within["ours"], within[other]):
                d = a.astype(float) - b.astype(float)
                se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0
                cells.append(f"{100 * d.mean():+.1f} +- {100 * se:.1f}")
            print(f"| {out} | ours - {other} | " + " | ".join(cells) + " | | |")


if __name__ == "__main__":
    main()
