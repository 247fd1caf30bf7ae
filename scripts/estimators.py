#!/usr/bin/env python3
"""The same matches through other robust estimators: re-scores `clustergnn eval` result folders
(RESULTS/<i>.json: keypoints and matches per pair) with OpenCV's RANSAC, PoseLib's LO-RANSAC and
pycolmap's (COLMAP's) LO-RANSAC, over RANSAC seeds 0..N-1, and prints the mean AUCs and the mean
time per pair of each, with the metrics of `clustergnn score`:

- pose (SuperGlue pairs file): the max of the rotation and translation-direction errors, AUC at
  5/10/20 degrees; threshold 1 px on the epipolar (Sampson) error in pixels;
- homography (`IMG0 IMG1 h11..h33`): the mean corner error of image 0's corners, AUC at
  1/3/5/10 px; threshold 3 px on the reprojection error.

    pip install opencv-python-headless==4.10.0.84 poselib==2.0.5 pycolmap==4.2.0 numpy
    python3 scripts/estimators.py --dataset ../shared/data/dev/pose/pairs.txt --seeds 20 \
        runs/eval/pose-shipped runs/eval/pose-lgd

Our own estimators are scored by `scripts/ransac_seeds.py --estimator ransac|lo-ransac` on the
same folders; `--ours` adds them to this table (through `clustergnn score`, whose time is the
whole command's over the pairs). In-process, through the Python package (`pip install
./python`), they are `--estimators clustergnn:lo-ransac,clustergnn:prosac,clustergnn:ransac`
(time per call, as for the others). `--stderr` prints each mean with its standard error over
the seeds: whether a difference between two estimators on these matches is more than their
sampling.
"""
import argparse
import json
import subprocess
import tempfile
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import poselib
import pycolmap


def auc(errors, thresholds):
    """SuperGlue's pose_auc (and `clustergnn`'s geometry::auc)."""
    errors = np.sort(np.array(errors, dtype=float))
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    out = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        out.append(np.trapezoid(r, x=e) / t)
    return out


def read_pairs(path):
    root = Path(path).parent
    lines = [l.split() for l in open(path) if l.strip() and not l.startswith("#")]
    pose = len(lines[0]) > 11
    pairs = []
    for f in lines:
        if pose:
            v = np.array(f[4:], dtype=float)
            pairs.append(dict(k0=v[:9].reshape(3, 3), k1=v[9:18].reshape(3, 3),
                              T=v[18:34].reshape(4, 4)))
        else:
            img = cv2.imread(str(root / f[0]), cv2.IMREAD_UNCHANGED)
            pairs.append(dict(H=np.array(f[2:11], dtype=float).reshape(3, 3),
                              size=(img.shape[1], img.shape[0])))
    return pose, pairs


def matched(result, by_confidence=False):
    """The matched keypoints; most confident first with `by_confidence` (PROSAC draws its
    samples in that order, as `clustergnn score` orders them for it)."""
    m = np.array(result["matches"], dtype=np.int64).reshape(-1, 2)
    if by_confidence:
        m = m[np.argsort(-np.asarray(result["scores"], dtype=float), kind="stable")]
    p0 = np.array(result["keypoints0"], dtype=float).reshape(-1, 2)[m[:, 0]]
    p1 = np.array(result["keypoints1"], dtype=float).reshape(-1, 2)[m[:, 1]]
    return p0, p1


def rot_err(R, R_true):
    return np.degrees(np.arccos(np.clip((np.trace(R_true.T @ R) - 1) / 2, -1, 1)))


def t_err(t, t_true):
    n = np.linalg.norm(t) * np.linalg.norm(t_true)
    if n < 1e-15:
        return 90.0
    e = np.degrees(np.arccos(np.clip(np.dot(t, t_true) / n, -1, 1)))
    return min(e, 180 - e)


def pose_err(R, t, T):
    return max(rot_err(R, T[:3, :3]), t_err(np.ravel(t), T[:3, 3]))


def corner_err(H, H_true, size):
    w, h = size
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=float)
    a = (H @ c.T).T
    b = (H_true @ c.T).T
    d = np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1)
    e = d.mean()
    return e if np.isfinite(e) else np.inf


# --- pose estimators: (p0, p1, K0, K1, seed) -> (R, t) or None ---

def pose_opencv(p0, p1, k0, k1, seed):
    cv2.setRNGSeed(seed)
    n0 = cv2.undistortPoints(p0.reshape(-1, 1, 2), k0, None).reshape(-1, 2)
    n1 = cv2.undistortPoints(p1.reshape(-1, 1, 2), k1, None).reshape(-1, 2)
    thr = 1.0 / np.mean([k0[0, 0], k1[1, 1], k0[1, 1], k1[0, 0]])
    E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=thr, prob=0.99999,
                                   method=cv2.RANSAC)
    if E is None:
        return None
    best = None
    for e in np.split(E, len(E) // 3):
        n, R, t, _ = cv2.recoverPose(e, n0, n1, np.eye(3), 1e9, mask=mask)
        if best is None or n > best[0]:
            best = (n, R, t[:, 0])
    return best[1], best[2]


def camera(k):
    return {"model": "PINHOLE", "width": int(2 * k[0, 2]), "height": int(2 * k[1, 2]),
            "params": [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]}


def pose_poselib(p0, p1, k0, k1, seed):
    pose, info = poselib.estimate_relative_pose(
        p0, p1, camera(k0), camera(k1), {"max_epipolar_error": 1.0, "seed": seed}, {})
    if info.get("num_inliers", 0) < 5:
        return None
    return pose.R, pose.t


def pose_pycolmap(p0, p1, k0, k1, seed):
    cams = [pycolmap.Camera(model="PINHOLE", width=int(2 * k[0, 2]), height=int(2 * k[1, 2]),
                            params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]]) for k in (k0, k1)]
    opt = pycolmap.RANSACOptions()
    opt.max_error = 1.0
    opt.random_seed = seed
    r = pycolmap.estimate_essential_matrix(p0, p1, cams[0], cams[1], opt)
    if r is None:
        return None
    g = r["cam2_from_cam1"]
    return g.rotation.matrix(), np.array(g.translation)


# --- homography estimators: (p0, p1, seed) -> H or None ---

def h_opencv(p0, p1, seed):
    cv2.setRNGSeed(seed)
    H, _ = cv2.findHomography(p0, p1, cv2.RANSAC, 3.0, maxIters=10000, confidence=0.9999)
    return H


def h_poselib(p0, p1, seed):
    H, info = poselib.estimate_homography(p0, p1, {"max_reproj_error": 3.0, "seed": seed}, {})
    if info.get("num_inliers", 0) < 4:
        return None
    return H


def h_pycolmap(p0, p1, seed):
    opt = pycolmap.RANSACOptions()
    opt.max_error = 3.0
    opt.random_seed = seed
    r = pycolmap.estimate_homography_matrix(p0, p1, opt)
    return None if r is None else r["H"]


# --- ours through the Python package: "clustergnn:ESTIMATOR" ---

def pose_ours(estimator):
    def fit(p0, p1, k0, k1, seed):
        import clustergnn
        out = clustergnn.geometry.find_essential(p0, p1, k0, k1, threshold=1.0, seed=seed,
                                                 estimator=estimator)
        return None if out is None else (out[1], out[2])
    return fit


def h_ours(estimator):
    def fit(p0, p1, seed):
        import clustergnn
        out = clustergnn.geometry.find_homography(p0, p1, threshold=3.0, seed=seed, estimator=estimator)
        return None if out is None else out[0]
    return fit


POSE = {"opencv": pose_opencv, "poselib": pose_poselib, "pycolmap": pose_pycolmap}
HOMOGRAPHY = {"opencv": h_opencv, "poselib": h_poselib, "pycolmap": h_pycolmap}
for _name in ["lo-ransac", "prosac", "ransac"]:
    POSE[f"clustergnn:{_name}"] = pose_ours(_name)
    HOMOGRAPHY[f"clustergnn:{_name}"] = h_ours(_name)


def run_external(pose, pairs, results, name, seed):
    errs, spent = [], 0.0
    for pair, r in zip(pairs, results):
        p0, p1 = matched(r, by_confidence=name.endswith(":prosac"))
        start = time.perf_counter()
        if pose:
            out = POSE[name](p0, p1, pair["k0"], pair["k1"], seed) if len(p0) >= 5 else None
        else:
            out = HOMOGRAPHY[name](p0, p1, seed) if len(p0) >= 4 else None
        spent += time.perf_counter() - start
        if out is None:
            errs.append(np.inf)
        elif pose:
            errs.append(pose_err(out[0], out[1], pair["T"]))
        else:
            errs.append(corner_err(out, pair["H"], pair["size"]))
    return errs, spent / len(pairs)


def run_ours(dataset, folder, estimator, seed, binary):
    with tempfile.TemporaryDirectory() as tmp:
        for f in Path(folder).glob("[0-9]*.json"):
            shutil.copy(f, tmp)
        start = time.perf_counter()
        subprocess.run([binary, "score", "--dataset", dataset, "--results", tmp,
                        "--ransac-seed", str(seed), "--estimator", estimator],
                       check=True, capture_output=True)
        spent = time.perf_counter() - start
        s = json.loads((Path(tmp) / "summary.json").read_text())
    return [100 * v for _, v in s["auc"]], spent / s["pairs"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--estimators", default="opencv,poselib,pycolmap")
    ap.add_argument("--ours", action="store_true", help="also clustergnn score ransac, lo-ransac, prosac")
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("--stderr", action="store_true",
                    help="each mean with its standard error over the seeds (mean +- s / sqrt(seeds))")
    a = ap.parse_args()
    pose, pairs = read_pairs(a.dataset)
    thresholds = [5, 10, 20] if pose else [1, 3, 5, 10]
    unit = "deg" if pose else "px"
    print(f"| matches | estimator | " + " | ".join(f"AUC@{t}{unit}" for t in thresholds)
          + " | ms / pair |")
    print("|---|---|" + "---|" * len(thresholds) + "---|")
    for folder in a.folders:
        results = [json.load(open(f"{folder}/{i}.json")) for i in range(len(pairs))]
        rows = []
        if a.ours:
            for est in ["ransac", "lo-ransac", "prosac"]:
                runs = [run_ours(a.dataset, folder, est, s, a.binary) for s in range(a.seeds)]
                rows.append((f"ours {est}", np.array([r[0] for r in runs]),
                             np.mean([r[1] for r in runs])))
        for name in a.estimators.split(","):
            aucs, times = [], []
            for s in range(a.seeds):
                errs, t = run_external(pose, pairs, results, name, s)
                aucs.append([100 * v for v in auc(errs, thresholds)])
                times.append(t)
            rows.append((name, np.array(aucs), np.mean(times)))
        for name, per_seed, t in rows:
            mean = per_seed.mean(axis=0)
            if a.stderr and len(per_seed) > 1:
                se = per_seed.std(axis=0, ddof=1) / np.sqrt(len(per_seed))
                cells = [f"{m:.1f} ± {e:.2f}" for m, e in zip(mean, se)]
            else:
                cells = [f"{m:.1f}" for m in mean]
            print(f"| {Path(folder).name} | {name} | " + " | ".join(cells)
                  + f" | {1000 * t:.1f} |")


if __name__ == "__main__":
    main()
