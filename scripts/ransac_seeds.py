#!/usr/bin/env python3
"""How much of a dev-set score is RANSAC's luck: re-scores eval result folders with RANSAC
seeds 0..N-1 (`clustergnn score --ransac-seed`) and prints the mean and spread of the AUCs.

    python3 scripts/ransac_seeds.py --dataset ../shared/data/dev/pose/pairs.txt --seeds 10 \
        results/p-dense results/p-cluster

Each folder holds eval's `<i>.json` pair results; they are copied to a temporary folder so
that the folder's own summary (seed 0, as eval wrote it) is left as it is.
"""
import argparse
import json
import shutil
import statistics
import subprocess
import tempfile
from pathlib import Path


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("--estimator", default="ransac", help="ransac | lo-ransac | prosac (pose and homography)")
    ap.add_argument("--also-first", type=int, default=0,
                    help="also print the means over the first N seeds (the same runs)")
    a = ap.parse_args()
    for folder in a.folders:
        with tempfile.TemporaryDirectory() as tmp:
            for f in Path(folder).glob("[0-9]*.json"):
                shutil.copy(f, tmp)
            runs = []
            for seed in range(a.seeds):
                subprocess.run([a.binary, "score", "--dataset", a.dataset, "--results", tmp,
                                "--ransac-seed", str(seed), "--estimator", a.estimator],
                               check=True, capture_output=True)
                runs.append(json.loads((Path(tmp) / "summary.json").read_text()))
        thresholds = [t for t, _ in runs[0]["auc"]]
        for part in ([runs[:a.also_first]] if 0 < a.also_first < len(runs) else []) + [runs]:
            cells = []
            for k, t in enumerate(thresholds):
                v = [100 * r["auc"][k][1] for r in part]
                cells.append(f"AUC@{t:g} {statistics.mean(v):.1f} ± {statistics.pstdev(v):.1f}")
            print(f"{folder}: " + ", ".join(cells) + f" ({len(part)} seeds, {a.estimator})")


if __name__ == "__main__":
    main()
