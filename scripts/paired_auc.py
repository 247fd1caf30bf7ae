#!/usr/bin/env python3
"""Two `clustergnn eval` result folders of the same pairs, compared pair by pair: each one's AUC
at the thresholds, and the difference B - A with its standard error (a paired bootstrap over the
pairs, seeded), so that a difference is read against the spread of the set.

    python3 scripts/paired_auc.py runs/hw8-exact runs/hw8-reduced --thresholds 1 3 5 10

Reads each folder's summary.json (`per_pair[i].error`: pixels for homography sets, degrees for
pose sets).
"""
import argparse
import json
from pathlib import Path

import numpy as np


def auc(errors, t):
    """The area under the recall curve of the errors up to t, divided by t (as `clustergnn`)."""
    e = np.sort(np.asarray(errors, dtype=float))
    recall = (np.arange(len(e)) + 1) / len(e)
    e = np.concatenate([[0.0], e])
    r = np.concatenate([[0.0], recall])
    last = np.searchsorted(e, t)
    x = np.concatenate([e[:last], [t]])
    y = np.concatenate([r[:last], [r[last - 1]]])
    return float(np.trapezoid(y, x) / t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--thresholds", type=float, nargs="+", default=[1, 3, 5, 10])
    ap.add_argument("--bootstrap", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    x = ap.parse_args()
    ea, eb = ([p["error"] for p in json.load(open(Path(f) / "summary.json"))["per_pair"]] for f in (x.a, x.b))
    assert len(ea) == len(eb), "the folders hold different sets"
    ea, eb = np.array(ea, dtype=float), np.array(eb, dtype=float)
    rng = np.random.default_rng(x.seed)
    idx = rng.integers(0, len(ea), size=(x.bootstrap, len(ea)))
    print(f"{len(ea)} pairs; B better on {(eb < ea).sum()}, worse on {(eb > ea).sum()}")
    print("| threshold | AUC A | AUC B | B - A | standard error |")
    print("|---|---|---|---|---|")
    for t in x.thresholds:
        a, b = auc(ea, t), auc(eb, t)
        diffs = [auc(eb[i], t) - auc(ea[i], t) for i in idx]
        print(f"| {t:g} | {100 * a:.1f} | {100 * b:.1f} | {100 * (b - a):+.1f} | {100 * np.std(diffs):.1f} |")


if __name__ == "__main__":
    main()
