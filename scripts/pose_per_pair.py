#!/usr/bin/env python3
"""Per-pair pose errors of our LO-RANSAC (`clustergnn score --estimator lo-ransac`) and of
PoseLib's on the same `clustergnn eval` result folder, over RANSAC seeds 0..N-1: which pairs a
difference in AUC comes from.

    python3 scripts/pose_per_pair.py ../shared/data/dev/pose/pairs.txt runs/eval/pose-shipped 10

Prints, per pair, the median error (degrees) of each and the share of seeds within 5, 10 and 20
degrees. Needs what scripts/estimators.py needs.
"""
import sys, json, subprocess, tempfile, shutil
from pathlib import Path
import numpy as np
sys.path.insert(0, str(Path(__file__).parent))
import estimators as E
ds, folder, seeds = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
binary = sys.argv[4] if len(sys.argv) > 4 else 'target/release/clustergnn'
_, pairs = E.read_pairs(ds)
n = len(pairs)
ours = np.zeros((seeds, n)); pl = np.zeros((seeds, n))
for s in range(seeds):
    with tempfile.TemporaryDirectory() as t:
        for i in range(n): shutil.copy(folder / f"{i}.json", Path(t) / f"{i}.json")
        subprocess.run([binary, 'score', '--dataset', ds, '--results', t, '--ransac-seed', str(s), '--estimator', 'lo-ransac'], check=True, capture_output=True)
        d = json.load(open(Path(t) / 'summary.json'))
        ours[s] = [p['error'] for p in d['per_pair']]
    for i, p in enumerate(pairs):
        r = json.load(open(folder / f"{i}.json"))
        p0, p1 = E.matched(r)
        if len(p0) < 5: pl[s, i] = 180; continue
        out = E.pose_poselib(p0, p1, p['k0'], p['k1'], s)
        pl[s, i] = 180 if out is None else E.pose_err(out[0], out[1], p['T'])
np.set_printoptions(precision=2, suppress=True, linewidth=200)
print('ours median per pair   ', np.median(ours, 0))
print('poselib median per pair', np.median(pl, 0))
for th in (5, 10, 20):
    print(th, 'share below: ours', (ours < th).mean(0), '\n   poselib', (pl < th).mean(0))
