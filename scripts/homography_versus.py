#!/usr/bin/env python3
"""Our homography LO-RANSAC against PoseLib's and OpenCV's USAC_MAGSAC on the same
correspondences, on many pairs, with standard errors (issue 37):

    pip install opencv-python-headless==4.10.0.84 poselib==2.0.5 numpy
    # synthetic: seed s draws its own set of --pairs problems (scripts/homography_sets.py) and
    # is every estimator's RANSAC seed on it
    python3 scripts/homography_versus.py synthetic --pairs 200 --seeds 10
    # real matches: `clustergnn eval` result folders of a homography pairs file (the dev set,
    # or a `homography_sets.py warp` set); seeds are RANSAC seeds on the one set
    python3 scripts/homography_versus.py results --dataset runs/hwarp/pairs.txt --seeds 10 \\
        runs/hwarp/aliked-clustergnn-aliked runs/hwarp/sift-clustergnn-sift

Metric: the mean corner error of image 0's corners, AUC at 1/3/5/10 px (as `clustergnn eval`);
threshold 3 px on the transfer error for ours and PoseLib (`max_reproj_error`), 3 px for
OpenCV's USAC_MAGSAC (maxIters 10000, confidence 0.9999; its random state is fixed inside
OpenCV, so its seeds differ only where the sets do). Each cell is the mean over seeds +- the
standard error of that mean; `ours - poselib` is the paired difference per seed (the same
set and seed), mean +- its standard error. Ours runs through `clustergnn dev homography`
(`--set NAME=VALUE` passes a LO-RANSAC setting, for a variant; `--variant "NAME:SETTINGS"`
adds more rows); ms per pair is each estimator's own time per call.
"""
import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import poselib

sys.path.insert(0, str(Path(__file__).parent))
from homography_sets import problems  # noqa: E402

THRESHOLDS = [1, 3, 5, 10]


def auc(errors, thresholds=THRESHOLDS):
    errors = np.sort(np.array(errors, dtype=float))
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors, recall = np.r_[0.0, errors], np.r_[0.0, recall]
    out = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        out.append(100 * np.trapezoid(r, x=e) / t)
    return out


def corner_err(Hm, H_true, size):
    if Hm is None:
        return np.inf
    w, h = size
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=float)
    a, b = (np.asarray(Hm) @ c.T).T, (H_true @ c.T).T
    e = np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1).mean()
    return e if np.isfinite(e) else np.inf


def h_poselib(p0, p1, seed, threshold):
    Hm, info = poselib.estimate_homography(p0, p1, {"max_reproj_error": threshold, "seed": seed}, {})
    return Hm if info.get("num_inliers", 0) >= 4 else None


def h_magsac(p0, p1, seed, threshold):
    Hm, _ = cv2.findHomography(p0, p1, cv2.USAC_MAGSAC, threshold, maxIters=10000,
                               confidence=0.9999)
    return Hm


EXTERNAL = {"poselib": h_poselib, "opencv-magsac": h_magsac}


def run_external(fit, sets, threshold):
    """Per seed: (errors, seconds per pair)."""
    out = []
    for seed, set_ in enumerate(sets):
        errs, spent = [], 0.0
        for p in set_:
            start = time.perf_counter()
            Hm = fit(p["p0"], p["p1"], seed, threshold) if len(p["p0"]) >= 4 else None
            spent += time.perf_counter() - start
            errs.append(corner_err(Hm, p["H"], p["size"]))
        out.append((errs, spent / len(set_)))
    return out


def run_ours(sets, threshold, binary, settings, one_set):
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "problems.json"
        payload = ([{"p0": p["p0"].tolist(), "p1": p["p1"].tolist()} for p in sets[0]] if one_set
                   else [[{"p0": p["p0"].tolist(), "p1": p["p1"].tolist()} for p in s] for s in sets])
        src.write_text(json.dumps(payload))
        cmd = [binary, "dev", "homography", str(src), "--out", str(Path(tmp) / "out.json"),
               "--seeds", str(len(sets)), "--threshold", str(threshold)]
        for kv in settings:
            cmd += ["--set", kv]
        subprocess.run(cmd, check=True)
        rows = json.loads((Path(tmp) / "out.json").read_text())
    out = []
    for row, set_ in zip(rows, sets):
        errs = [corner_err(None if Hm is None else np.array(Hm), p["H"], p["size"])
                for Hm, p in zip(row["H"], set_)]
        out.append((errs, np.mean(row["us"]) / 1e6))
    return out


def table(name, sets, rows, reference="poselib"):
    """Prints mean +- s.e. over seeds per estimator, and the paired difference to reference."""
    aucs = {k: np.array([auc(e) for e, _ in v]) for k, v in rows.items()}
    ms = {k: 1000 * np.mean([t for _, t in v]) for k, v in rows.items()}
    n = len(sets)

    def cell(a):
        m = a.mean(axis=0)
        se = a.std(axis=0, ddof=1) / np.sqrt(len(a)) if len(a) > 1 else np.zeros_like(m)
        return [f"{x:.1f} ± {s:.1f}" for x, s in zip(m, se)]

    print(f"\n{name}: {n} seeds x {len(sets[0])} pairs")
    print("| estimator | " + " | ".join(f"AUC@{t}px" for t in THRESHOLDS) + " | ms / pair |")
    print("|---|" + "---|" * (len(THRESHOLDS) + 1))
    for k, a in aucs.items():
        print(f"| {k} | " + " | ".join(cell(a)) + f" | {ms[k]:.2f} |")
    if reference in aucs:
        for k, a in aucs.items():
            if k != reference:
                print(f"| {k} - {reference} | " + " | ".join(cell(a - aucs[reference])) + " | |")
    sys.stdout.flush()


def read_results(dataset, folders):
    root = Path(dataset).parent
    lines = [l.split() for l in open(dataset) if l.strip() and not l.startswith("#")]
    sets = {}
    for folder in folders:
        set_ = []
        for i, f in enumerate(lines):
            r = json.load(open(f"{folder}/{i}.json"))
            m = np.array(r["matches"], dtype=np.int64).reshape(-1, 2)
            k0 = np.array(r["keypoints0"], dtype=float).reshape(-1, 2)
            k1 = np.array(r["keypoints1"], dtype=float).reshape(-1, 2)
            img = cv2.imread(str(root / f[0]), cv2.IMREAD_UNCHANGED)
            set_.append(dict(p0=k0[m[:, 0]], p1=k1[m[:, 1]],
                             H=np.array(f[2:11], dtype=float).reshape(3, 3),
                             size=(img.shape[1], img.shape[0])))
        sets[Path(folder).name] = set_
    return sets


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("kind", choices=["synthetic", "results"])
    ap.add_argument("folders", nargs="*")
    ap.add_argument("--dataset")
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--inliers", type=int, nargs=2, default=[15, 60], metavar=("LOW", "HIGH"),
                    help="synthetic: true matches per pair")
    ap.add_argument("--parallax", action="store_true",
                    help="synthetic: a second surface 3-12 px off the plane (homography_sets.problems)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--threshold", type=float, default=3.0)
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("--before", help="another clustergnn binary (e.g. the previous commit's): a row 'before'")
    ap.add_argument("--seed-base", type=int, default=1000,
                    help="synthetic: seed s draws its set from seed-base + s")
    ap.add_argument("--set", action="append", default=[], help="NAME=VALUE for ours")
    ap.add_argument("--variant", action="append", default=[],
                    help="another row of ours: NAME:K=V,K=V")
    ap.add_argument("--estimators", default="poselib,opencv-magsac")
    a = ap.parse_intermixed_args()
    if a.kind == "synthetic":
        name = f"synthetic, {a.inliers[0]}-{a.inliers[1]} inliers" + (", parallax" if a.parallax else "")
        groups = {name: [problems(a.pairs, a.seed_base + s, a.inliers, a.parallax) for s in range(a.seeds)]}
        one_set = False
    else:
        groups = {k: [v] * a.seeds for k, v in read_results(a.dataset, a.folders).items()}
        one_set = True
    for name, sets in groups.items():
        rows = {"ours": run_ours(sets, a.threshold, a.binary, a.set, one_set)}
        if a.before:
            rows["before"] = run_ours(sets, a.threshold, a.before, [], one_set)
        for v in a.variant:
            vname, kvs = v.split(":", 1)
            rows[vname] = run_ours(sets, a.threshold, a.binary, a.set + kvs.split(","), one_set)
        for e in a.estimators.split(","):
            if e:
                rows[e] = run_external(EXTERNAL[e], sets, a.threshold)
        table(name, sets, rows)


if __name__ == "__main__":
    main()
