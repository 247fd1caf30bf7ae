#!/usr/bin/env python3
"""SIFT extraction time, OpenCV next to ours, alternating, on one image resized to 1024 x 768.

    pip install opencv-python-headless
    python3 scripts/sift_opencv.py --image ../shared/data/train-images/<some photo>.jpg \
        --binary target/release/clustergnn --rounds 5

Ours is timed by `clustergnn dev sift-time` (one extraction after loading, in-process timing), so
neither side counts image decoding. Both keep at most 2048 keypoints and upsample the first
octave (OpenCV's default).
"""
import argparse
import json
import statistics
import subprocess
import tempfile
import time

import cv2


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--image", required=True)
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    cv2.setNumThreads(a.threads)
    img = cv2.resize(cv2.imread(a.image, cv2.IMREAD_GRAYSCALE), (1024, 768), interpolation=cv2.INTER_AREA)
    with tempfile.NamedTemporaryFile(suffix=".png") as f:
        cv2.imwrite(f.name, img)
        sift = cv2.SIFT_create(nfeatures=2048)
        sift.detectAndCompute(img, None)
        times = {"opencv": [], "ours": []}
        for _ in range(a.rounds):
            t = time.perf_counter()
            kp, _ = sift.detectAndCompute(img, None)
            times["opencv"].append((time.perf_counter() - t) * 1e3)
            out = subprocess.run([a.binary, "dev", "sift-time", f.name, "--max-keypoints", "2048"],
                                 env={"RAYON_NUM_THREADS": str(a.threads)}, capture_output=True, text=True, check=True)
            row = json.loads(out.stdout)
            times["ours"].append(row["ms"])
        med = {k: statistics.median(v) for k, v in times.items()}
        print(json.dumps({"image": a.image, "size": [1024, 768], "threads": a.threads, "opencv_keypoints": len(kp),
                          "ours_keypoints": row["keypoints"], "median_ms": med, "ours_over_opencv": med["ours"] / med["opencv"]}))


if __name__ == "__main__":
    main()
