"""How many correct correspondences do the features of each homography pair allow, and how many
does a matcher find? Reads `clustergnn eval --out DIR` result files (keypoints, matches) and the
dataset's ground-truth homographies.

    pip install numpy opencv-python
    python3 scripts/oracle_matches.py --dataset ../shared/data/dev/homography/pairs.txt DIR...

Oracle = mutual nearest reprojection within 3 px under H and H^-1 (the training label rule),
over distinct keypoint locations (the first result folder's keypoints); correct = a returned match
whose reprojection error under H is below 3 px. `err` columns: mean corner error (px) of the
least-squares homography on those correspondences alone, i.e. the best any robust estimator could
do with them (the pair counts as solved at 3 px when the error is below 3)."""
import argparse, json, os
import cv2
import numpy as np


def project(h, p):
    q = np.c_[p, np.ones(len(p))] @ h.T
    return q[:, :2] / q[:, 2:]


def corner_error(h_est, h_true, w, h):
    if h_est is None:
        return float("inf")
    c = np.array([[0, 0], [w, 0], [0, h], [w, h]], float)
    return float(np.linalg.norm(project(h_est, c) - project(h_true, c), axis=1).mean())


def lsq_error(a, b, h_true, w, h):
    return corner_error(cv2.findHomography(a, b, 0)[0] if len(a) >= 4 else None, h_true, w, h)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--px", type=float, default=3.0)
    ap.add_argument("dirs", nargs="+")
    a = ap.parse_args()
    root = os.path.dirname(a.dataset)
    pairs = [l.split() for l in open(a.dataset) if l.strip() and not l.startswith("#")]
    names = [os.path.basename(d.rstrip("/"))[:18] for d in a.dirs]
    print(f"{'pair':34} {'kpts0':>5} {'kpts1':>5} {'oracle':>6} {'err':>7}", *[f"{n:>24}" for n in names])
    print(f"{'':34} {'':>5} {'':>5} {'':>6} {'':>7}", *[f"{'correct/matches   err':>24}" for _ in names])
    for i, p in enumerate(pairs):
        h = np.array(p[2:11], float).reshape(3, 3)
        hh, ww = cv2.imread(os.path.join(root, p[0]), cv2.IMREAD_GRAYSCALE).shape
        row = []
        for k, d in enumerate(a.dirs):
            r = json.load(open(os.path.join(d, f"{i}.json")))
            k0 = np.array(r["keypoints0"], float).reshape(-1, 2)
            k1 = np.array(r["keypoints1"], float).reshape(-1, 2)
            if k == 0:
                u0, u1 = np.unique(k0, axis=0), np.unique(k1, axis=0)
                d01 = np.linalg.norm(project(h, u0)[:, None] - u1[None], axis=2)
                d10 = np.linalg.norm(project(np.linalg.inv(h), u1)[:, None] - u0[None], axis=2)
                a0, a1 = d01.argmin(1), d10.argmin(1)
                ok = (a1[a0] == np.arange(len(u0))) & (d01[np.arange(len(u0)), a0] < a.px)
                e = lsq_error(u0[ok], u1[a0[ok]], h, ww, hh)
                head = f"{(p[0] + ' ' + os.path.basename(p[1]))[:34]:34} {len(u0):5} {len(u1):5} {int(ok.sum()):6} {e:7.1f}"
            m = np.array(r["matches"], int).reshape(-1, 2)
            good = np.zeros(0, bool)
            if len(m):
                good = np.linalg.norm(project(h, k0[m[:, 0]]) - k1[m[:, 1]], axis=1) < a.px
            e = lsq_error(k0[m[good, 0]], k1[m[good, 1]], h, ww, hh) if good.any() else float("inf")
            row.append(f"{int(good.sum()):5}/{len(m):<5} {e:8.1f}".rjust(24))
        print(head, *row)


if __name__ == "__main__":
    main()
