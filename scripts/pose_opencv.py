#!/usr/bin/env python3
"""Re-scores `clustergnn eval` pose results with OpenCV's estimator, to tell matcher differences
from estimator differences: reads RESULTS/<i>.json (our matches) and the pairs file, estimates
E with cv2.findEssentialMat (RANSAC, threshold 1 px / mean focal in normalized coordinates, as
SuperGlue) and recoverPose, and prints the pose AUC at 5/10/20 degrees.

    pip install opencv-python-headless numpy
    python3 scripts/pose_opencv.py ../shared/data/dev/pose/pairs.txt RESULTS_DIR
"""
import json
import sys

import cv2
import numpy as np

from estimators import auc  # noqa: E402 (scripts/ is the script's folder)


def angle(a, b):
    c = np.clip(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1)
    return np.degrees(np.arccos(c))


def main():
    pairs, results = sys.argv[1], sys.argv[2]
    lines = [l.split() for l in open(pairs) if l.strip() and not l.startswith("#")]
    errs = []
    for i, f in enumerate(lines):
        v = np.array(f[4:], dtype=float)
        k0, k1, T = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:].reshape(4, 4)
        r = json.load(open(f"{results}/{i}.json"))
        m = np.array(r["matches"]).reshape(-1, 2)
        if len(m) < 5:
            errs.append(np.inf)
            continue
        p0 = np.array(r["keypoints0"])[m[:, 0]]
        p1 = np.array(r["keypoints1"])[m[:, 1]]
        n0 = (p0 - k0[[0, 1], [2, 2]]) / k0[[0, 1], [0, 1]]
        n1 = (p1 - k1[[0, 1], [2, 2]]) / k1[[0, 1], [0, 1]]
        thr = 1.0 / np.mean([k0[0, 0], k1[1, 1], k0[1, 1], k1[0, 0]])
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=thr, prob=0.99999, method=cv2.RANSAC)
        if E is None:
            errs.append(np.inf)
            continue
        best = None
        for e in np.split(E, len(E) // 3):
            n, R, t, _ = cv2.recoverPose(e, n0, n1, np.eye(3), 1e9, mask=mask)
            if best is None or n > best[0]:
                best = (n, R, t[:, 0])
        _, R, t = best
        r_err = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ R) - 1) / 2, -1, 1)))
        t_err = angle(t, T[:3, 3])
        t_err = min(t_err, 180 - t_err)
        errs.append(max(r_err, t_err))
    a = auc(errs, [5, 10, 20])
    print(json.dumps({"per_pair_error_deg": [None if not np.isfinite(e) else round(e, 2) for e in errs],
                      "auc": [round(100 * x, 1) for x in a]}))


if __name__ == "__main__":
    main()
