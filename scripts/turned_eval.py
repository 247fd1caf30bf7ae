#!/usr/bin/env python3
"""A pipeline on turned copies of the dev sets: `clustergnn eval` at each angle, then the mean
and standard error over RANSAC seeds (`clustergnn score --ransac-seed`, LO-RANSAC as eval).

    python3 scripts/turned_pairs.py --pairs ../shared/data/dev/homography/pairs.txt \
        --angles 0 90 180 270 45 random --out runs/turned/homography
    python3 scripts/turned_pairs.py --pairs ../shared/data/dev/pose/pairs.txt \
        --angles 0 90 180 270 45 random --out runs/turned/pose
    python3 scripts/turned_eval.py --sets runs/turned --out runs/turned-eval/r4 --seeds 10 \
        -- --rotations 4

Everything after `--` goes to `clustergnn eval` (features, matcher, --rotations). Results are
in OUT/<set>-<angle>/ (eval resumes: a rerun only scores). Prints one markdown row per set:
homography AUC@5 px and pose AUC@10 degrees at each angle, mean +- standard error of the mean
over the seeds, and how many pairs' search chose each turn.
"""
import argparse
import json
import os
import shutil
import statistics
import subprocess
import tempfile
from collections import Counter
from pathlib import Path


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", required=True, help="the folder of turned_pairs.py's sets")
    ap.add_argument("--out", required=True)
    ap.add_argument("--angles", nargs="+", default=["0", "90", "180", "270", "45", "random"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("eval_args", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    extra = [x for x in a.eval_args if x != "--"]
    env = dict(os.environ, RAYON_NUM_THREADS=os.environ.get("RAYON_NUM_THREADS", "1"))
    for kind, column in (("homography", 2), ("pose", 1)):
        cells, turns = [], []
        for angle in a.angles:
            pairs = Path(a.sets) / kind / angle / "pairs.txt"
            out = Path(a.out) / f"{kind}-{angle}"
            subprocess.run([a.binary, "eval", "--dataset", str(pairs), "--out", str(out)] + extra,
                           check=True, capture_output=True, env=env)
            got = Counter()
            for f in out.glob("[0-9]*.json"):
                t = json.loads(f.read_text()).get("turn_degrees")
                got["-" if t is None else f"{t:g}"] += 1
            turns.append(" ".join(f"{k}:{v}" for k, v in sorted(got.items())))
            values = []
            with tempfile.TemporaryDirectory() as tmp:
                for f in out.glob("[0-9]*.json"):
                    shutil.copy(f, tmp)
                shutil.copy(out / "run.json", tmp)
                for seed in range(a.seeds):
                    subprocess.run([a.binary, "score", "--dataset", str(pairs), "--results", tmp,
                                    "--ransac-seed", str(seed), "--estimator", "lo-ransac"],
                                   check=True, capture_output=True)
                    s = json.loads((Path(tmp) / "summary.json").read_text())
                    values.append(100 * s["auc"][column][1])
            mean = statistics.mean(values)
            se = statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else 0.0
            cells.append(f"{mean:.1f} ± {se:.1f}")
        metric = "AUC@5 px" if kind == "homography" else "AUC@10"
        print(f"| {a.out} {kind} {metric} | " + " | ".join(cells) + " |")
        print(f"| turns chosen | " + " | ".join(turns) + " |")


if __name__ == "__main__":
    main()
