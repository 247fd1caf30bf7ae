#!/usr/bin/env python3
"""The Python package's overhead on one matcher call: the same pair, the same features (SIFT,
2048 keypoints) and the same matcher, timed in Rust (`examples/match_timing.rs`) and through
`clustergnn.Matcher` from Python, alternating ROUNDS times in one run; prints the medians and
their ratio.

    pip install ./python && cargo build --release --example match_timing
    RAYON_NUM_THREADS=1 python3 scripts/bench_python.py IMG0 IMG1 [--matcher clustergnn-sift]
"""
import argparse
import json
import statistics
import subprocess
import time

import clustergnn


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("image0")
    ap.add_argument("image1")
    ap.add_argument("--matcher", default="clustergnn-sift")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--keypoints", type=int, default=2048)
    ap.add_argument("--example", default="target/release/examples/match_timing")
    a = ap.parse_args()
    f0 = clustergnn.extract(a.image0, max_keypoints=a.keypoints)
    f1 = clustergnn.extract(a.image1, max_keypoints=a.keypoints)
    m = clustergnn.Matcher(a.matcher)
    m(f0, f1)  # warm-up
    rust, py = [], []
    for _ in range(a.rounds):
        out = subprocess.run([a.example, a.image0, a.image1, a.matcher, str(a.repeats),
                              str(a.keypoints)], check=True, capture_output=True, text=True)
        r = json.loads(out.stdout)
        assert (r["n0"], r["n1"]) == (len(f0["keypoints"]), len(f1["keypoints"]))
        rust += r["seconds"][1:]  # the first call of a process warms its caches
        for _ in range(a.repeats):
            t = time.perf_counter()
            m(f0, f1)
            py.append(time.perf_counter() - t)
    mr, mp = statistics.median(rust), statistics.median(py)
    print(json.dumps({"keypoints": [len(f0["keypoints"]), len(f1["keypoints"])],
                      "matcher": a.matcher, "rust_median_s": round(mr, 4),
                      "python_median_s": round(mp, 4), "python_over_rust": round(mp / mr, 4)}))


if __name__ == "__main__":
    main()
