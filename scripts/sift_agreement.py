#!/usr/bin/env python3
"""Our SIFT against OpenCV 4's on images: keypoints found, orientation, descriptors, counts.

    pip install opencv-python-headless==4.10.0.84 numpy
    cargo build --release
    python3 scripts/sift_agreement.py IMAGE [IMAGE ...] [--max-keypoints 0] [--fixture DIR]

For each OpenCV keypoint: the nearest of ours (position) within 0.5 px whose orientation is
within 2 degrees (among ours within 0.5 px). Printed per image and pooled: the fraction found,
the fraction of found ones with descriptor cosine above 0.99, the keypoint counts. With
`--fixture DIR`, OpenCV's keypoints and descriptors of each image are written to
DIR/<stem>.opencv.json (what tests/sift.rs compares with), with the keypoint counts OpenCV
returns for nfeatures 100 and 300 (its cut keeps ties) and for contrastThreshold 0.02 and 0.08:

    cargo run --release --example fixture_images -- /tmp/fixture-images
    python3 scripts/sift_agreement.py /tmp/fixture-images/pair0_1.png --fixture tests/fixtures/sift
"""
import argparse
import base64
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np


def opencv_sift(path, n, contrast=0.04):
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        sys.exit(f"cannot read {path}")
    kp, desc = cv2.SIFT_create(nfeatures=n, contrastThreshold=contrast).detectAndCompute(img, None)
    k = np.array([[p.pt[0], p.pt[1], p.size, p.angle, p.response, p.octave] for p in kp], np.float64)
    return k.reshape(-1, 6), (desc if desc is not None else np.zeros((0, 128), np.float32))


def ours(binary, path, n):
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "s.json"
        subprocess.run([binary, "dev", "sift-dump", str(path), "--max-keypoints", str(n), "--out", str(out)], check=True)
        j = json.loads(out.read_text())
    k = np.array(j["keypoints"], np.float64).reshape(-1, 6)
    return k, np.array(j["descriptors"], np.float32).reshape(-1, 128)


def angle_diff(a, b):
    return np.abs((a - b + 180.0) % 360.0 - 180.0)


def compare(ko, do, kr, dr):
    """Per OpenCV keypoint: index of the matching one of ours, or -1."""
    match = np.full(len(ko), -1)
    if len(kr) == 0:
        return match
    order = np.argsort(kr[:, 0])
    xs = kr[order, 0]
    for i, k in enumerate(ko):
        lo, hi = np.searchsorted(xs, k[0] - 0.5), np.searchsorted(xs, k[0] + 0.5)
        cand = order[lo:hi]
        if len(cand) == 0:
            continue
        d = np.hypot(kr[cand, 0] - k[0], kr[cand, 1] - k[1])
        ok = (d <= 0.5) & (angle_diff(kr[cand, 3], k[3]) <= 2.0)
        if ok.any():
            c = cand[ok]
            match[i] = c[np.argmin(d[ok])]
    return match


def cosine(a, b):
    return (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("images", nargs="+")
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("--max-keypoints", type=int, default=0)
    ap.add_argument("--fixture")
    ap.add_argument("--same-gray", action="store_true",
                    help="give both OpenCV's grayscale decoding (a temporary PNG), to compare SIFT alone")
    a = ap.parse_args()
    tmp = tempfile.TemporaryDirectory()
    tot = {"opencv": 0, "ours": 0, "found": 0, "cos99": 0}
    for p in a.images:
        if a.same_gray:
            q = Path(tmp.name) / (Path(p).stem + ".png")
            cv2.imwrite(str(q), cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
            p = q
        ko, do = opencv_sift(p, a.max_keypoints)
        kr, dr = ours(a.binary, p, a.max_keypoints)
        m = compare(ko, do, kr, dr)
        found = m >= 0
        cos = cosine(do[found], dr[m[found]]) if found.any() else np.zeros(0)
        row = {"image": str(p), "opencv": len(ko), "ours": len(kr), "found": float(found.mean()) if len(ko) else 1.0,
               "cos>0.99": float((cos > 0.99).mean()) if len(cos) else 0.0,
               "median_cos": float(np.median(cos)) if len(cos) else 0.0}
        print(json.dumps(row))
        tot["opencv"] += len(ko)
        tot["ours"] += len(kr)
        tot["found"] += int(found.sum())
        tot["cos99"] += int((cos > 0.99).sum())
        if a.fixture:
            Path(a.fixture).mkdir(parents=True, exist_ok=True)
            out = Path(a.fixture) / (Path(p).stem + ".opencv.json")
            cut = {n: len(opencv_sift(p, n)[0]) for n in (100, 300)}
            contrast = {c: len(opencv_sift(p, 0, float(c))[0]) for c in ("0.02", "0.08")}
            out.write_text(json.dumps({"opencv": cv2.__version__, "max_keypoints": a.max_keypoints,
                                       "keypoints": [[round(float(v), 5) for v in k[:5]] + [int(k[5])] for k in ko],
                                       "descriptors": base64.b64encode(do.astype(np.uint8).tobytes()).decode(),
                                       "counts_at_nfeatures": cut,
                                       "counts_at_contrast_threshold": contrast}))
    print(json.dumps({"pooled": True, "opencv": tot["opencv"], "ours": tot["ours"],
                      "count_ratio": tot["ours"] / max(tot["opencv"], 1),
                      "found": tot["found"] / max(tot["opencv"], 1),
                      "cos>0.99_of_found": tot["cos99"] / max(tot["found"], 1)}))


if __name__ == "__main__":
    main()
