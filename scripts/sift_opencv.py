#!/usr/bin/env python3
"""SIFT extraction time, OpenCV next to ours, alternating, per image size and thread count.

    pip install opencv-python-headless==4.10.0.84
    python3 scripts/sift_opencv.py --image ../shared/data/train-images/<some photo>.jpg \
        --binary target/release/clustergnn --rounds 5 --sizes 640x480 1024x768 1600x1200 --threads 1 2

The photo is resized (INTER_AREA) to each size and written as a gray PNG, so both sides read the
same pixels. Ours is timed by `clustergnn dev sift-time` (in-process, decoding excluded, the
median of `--repeats` extractions after one untimed); OpenCV's the same way in this process.
Each round times OpenCV then ours, so drifts of the machine hit both. Both keep at most 2048
keypoints and upsample the first octave (OpenCV's default). (kornia-imgproc's SIFT, which ours
replaced, was timed with `--implementation kornia` at git ed4e958.)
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
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", nargs="+", default=["1024x768"])
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    a = ap.parse_args()
    src = cv2.imread(a.image, cv2.IMREAD_GRAYSCALE)
    for size in a.sizes:
        w, h = map(int, size.split("x"))
        img = cv2.resize(src, (w, h), interpolation=cv2.INTER_AREA)
        with tempfile.NamedTemporaryFile(suffix=".png") as f:
            cv2.imwrite(f.name, img)
            for threads in a.threads:
                cv2.setNumThreads(threads)
                sift = cv2.SIFT_create(nfeatures=2048)
                sift.detectAndCompute(img, None)
                times = {"opencv": [], "ours": []}
                for _ in range(a.rounds):
                    ts = []
                    for _ in range(a.repeats):
                        t = time.perf_counter()
                        kp, _ = sift.detectAndCompute(img, None)
                        ts.append((time.perf_counter() - t) * 1e3)
                    times["opencv"].append(statistics.median(ts))
                    out = subprocess.run([a.binary, "dev", "sift-time", f.name, "--max-keypoints", "2048",
                                          "--repeats", str(a.repeats)],
                                         env={"RAYON_NUM_THREADS": str(threads)}, capture_output=True, text=True,
                                         check=True)
                    row = json.loads(out.stdout)
                    times["ours"].append(row["ms"])
                med = {k: round(statistics.median(v), 1) for k, v in times.items()}
                print(json.dumps({"size": size, "threads": threads,
                                  "opencv_keypoints": len(kp), "ours_keypoints": row["keypoints"],
                                  "median_ms": med, "ours_over_opencv": round(med["ours"] / med["opencv"], 2)}),
                      flush=True)


if __name__ == "__main__":
    main()
