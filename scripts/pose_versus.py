#!/usr/bin/env python3
"""Our pose LO-RANSAC (in-process, `clustergnn.geometry.find_essential`) against PoseLib's on the
same matches, run by run: whether a difference in AUC is more than the sampling of pairs and
seeds, and whether it is a search difference (who ends on the lower cost).

    pip install ./python poselib==2.0.5 opencv-python-headless==4.10.0.84 pycolmap==4.2.0
    python3 scripts/pose_synthetic.py /tmp/syn-hard --pairs 300 --seed 1 --hard
    python3 scripts/pose_versus.py /tmp/syn-hard/pairs.txt /tmp/syn-hard/results --seeds 3

For each pair and seed: both estimates' MSAC cost under our objective (`sum min(e^2, 1)` of the
Sampson error in pixels at a 1 px threshold, a correspondence under it counting only if it
triangulates in front of both cameras; PoseLib's pose is its final one, after its Cauchy
refinement, which need not lower this cost) and their pose errors. Prints the AUC of both
(the mean over seeds, as `scripts/estimators.py`), the difference with its standard error from
a bootstrap over pairs (resampled with their seeds), the share of runs where each ends on the
lower cost, how often the lower cost is the lower error, and, for one pair, the mean costs and the errors of each
estimator's lowest-cost runs. `--pairs 6` looks at one pair of the file (0-based line numbers):

    python3 scripts/pose_versus.py ../shared/data/dev/pose/pairs.txt runs/jpeg/pose-nn \
        --seeds 60 --pairs 6
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import estimators as E  # noqa: E402


def msac_cost(p0, p1, k0, k1, R, t):
    t = np.ravel(t)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(k1).T @ tx @ R @ np.linalg.inv(k0)
    x0 = np.c_[p0, np.ones(len(p0))]
    x1 = np.c_[p1, np.ones(len(p1))]
    fx0, ftx1 = x0 @ F.T, x1 @ F
    num = np.sum(x1 * fx0, 1)
    den = fx0[:, 0] ** 2 + fx0[:, 1] ** 2 + ftx1[:, 0] ** 2 + ftx1[:, 1] ** 2
    e2 = num ** 2 / den
    # In front of both cameras: the two depths of the rays' closest points (PoseLib's test).
    n0 = x0 @ np.linalg.inv(k0).T
    n1 = x1 @ np.linalg.inv(k1).T
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    rx = n0 @ R.T
    a = -np.sum(rx * n1, 1)
    b1, b2 = -rx @ t, n1 @ t
    front = (b1 - a * b2 > 0) & (-a * b1 + b2 > 0)
    return float(np.sum(np.where((e2 < 1) & front, e2, 1.0)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("results")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--boot", type=int, default=300, help="bootstrap resamplings")
    ap.add_argument("--pairs", help="only these pairs, comma-separated 0-based indices")
    a = ap.parse_args()

    pose, pairs = E.read_pairs(a.dataset)
    if not pose:
        sys.exit("a pose pairs file is needed")
    chosen = range(len(pairs)) if a.pairs is None else [int(v) for v in a.pairs.split(",")]
    ours_fit, poselib_fit = E.POSE["clustergnn:lo-ransac"], E.POSE["poselib"]
    runs = []  # pair, seed, cost ours, cost PoseLib, error ours, error PoseLib
    for i in chosen:
        p = pairs[i]
        p0, p1 = E.matched(json.load(open(Path(a.results) / f"{i}.json")))
        for s in range(a.seeds):
            ours = poselib = None
            if len(p0) >= 5:
                ours = ours_fit(p0, p1, p["k0"], p["k1"], s)
                poselib = poselib_fit(p0, p1, p["k0"], p["k1"], s)
            row = [i, s]
            for est in (ours, poselib):
                row.append(np.inf if est is None else msac_cost(p0, p1, p["k0"], p["k1"], *est))
            for est in (ours, poselib):
                row.append(np.inf if est is None else E.pose_err(est[0], est[1], p["T"]))
            runs.append(row)
    r = np.array(runs)
    by_pair = [r[r[:, 0] == i] for i in np.unique(r[:, 0])]
    rng = np.random.default_rng(0)

    def mean_auc(rows, column, th):
        """The mean over seeds of each seed's AUC over the pairs (as estimators.py)."""
        return 100 * np.mean([E.auc(rows[rows[:, 1] == s, column], [th])[0]
                              for s in range(a.seeds)])

    print(f"{len(by_pair)} pairs x {a.seeds} seeds")
    for th in (5, 10, 20):
        ours, pl = (mean_auc(r, c, th) for c in (4, 5))
        boot = []
        for _ in range(a.boot):
            b = np.concatenate([by_pair[k] for k in rng.integers(0, len(by_pair), len(by_pair))])
            boot.append(mean_auc(b, 4, th) - mean_auc(b, 5, th))
        se = f"{np.std(boot):.2f}" if len(by_pair) > 1 else "n/a with one pair"
        print(f"AUC@{th}: ours {ours:.1f}, PoseLib {pl:.1f}, difference {ours - pl:+.2f} "
              f"(bootstrap standard error {se})")
    both = np.isfinite(r[:, 2]) & np.isfinite(r[:, 3])
    d = r[both, 2] - r[both, 3]
    lower, higher = d < -1e-9, d > 1e-9
    print(f"lower cost: ours {lower.mean():.3f}, PoseLib {higher.mean():.3f} of {both.sum()} runs;"
          f" mean cost difference {d.mean():+.4f}")
    e = r[both]
    def share(m):
        return f"{m.mean():.2f}" if m.size else "n/a (no such run)"

    print(f"the lower cost is the lower error: ours {share(e[lower, 4] < e[lower, 5])},"
          f" PoseLib {share(e[higher, 5] < e[higher, 4])}")
    if len(by_pair) > 1:
        return  # costs compare within a pair only
    print(f"mean cost: ours {e[:, 2].mean():.2f}, PoseLib {e[:, 3].mean():.2f}")
    for name, cost, err in (("ours", 2, 4), ("PoseLib", 3, 5)):
        low = e[np.argsort(e[:, cost])[:10]]
        print(f"{name}'s 10 lowest-cost runs: errors (degrees) "
              + " ".join(f"{v:.1f}" for v in low[:, err]))


if __name__ == "__main__":
    main()
