#!/usr/bin/env python3
"""Compare two `clustergnn match --out` results of one image pair: how far the keypoints moved,
how many matches are shared, how much their scores differ.

    python3 scripts/compare_pair_results.py before.json after.json
"""
import json
import sys

import numpy as np


def main(a_path, b_path):
    a, b = (json.load(open(p)) for p in (a_path, b_path))
    for k in ("keypoints0", "keypoints1"):
        ka, kb = np.asarray(a[k], float), np.asarray(b[k], float)
        if ka.shape != kb.shape:
            print(f"{k}: {len(ka)} vs {len(kb)} keypoints")
            continue
        d = np.abs(ka - kb).max(axis=1)
        # Keypoints that swapped places in the order: the nearest of the other set.
        near = np.array([np.abs(kb - p).max(axis=1).min() for p in ka[d > 1e-3]])
        print(f"{k}: {len(ka)}, max shift {d.max():.2e} px, {(d > 1e-3).sum()} moved "
              f"> 1e-3 px, of which {(near > 1e-3).sum()} have no keypoint within 1e-3 px "
              f"(farthest {near.max() if len(near) else 0:.2e} px)")
    ma = {(int(i), int(j)): s for (i, j), s in zip(a["matches"], a["scores"])}
    mb = {(int(i), int(j)): s for (i, j), s in zip(b["matches"], b["scores"])}
    shared = ma.keys() & mb.keys()
    ds = max((abs(ma[p] - mb[p]) for p in shared), default=0.0)
    print(f"matches: {len(ma)} vs {len(mb)}, {len(shared)} shared, "
          f"max score difference {ds:.2e}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(*sys.argv[1:])
