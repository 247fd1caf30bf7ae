#!/usr/bin/env python3
"""Throughput of clustergnn.distributed.match_pairs with 1 and 2 Dask workers (one thread
each, RAYON_NUM_THREADS=1) against the same call in one process, and what the scheduler costs
per task. Runs alternate (single, 1 worker, 2 workers, repeated) on the same pairs; the
features are extracted once beforehand and copied into each run's folder, so the figures are
of matching.

    scripts/bench_dask.py IMAGES [--pairs sequential:4] [--matcher clustergnn-sift] [--repeats 2]

Needs the Python package and dask[distributed]; nothing else should run on the machine.
"""
import argparse
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

os.environ["RAYON_NUM_THREADS"] = "1"  # before the library starts its pool; workers inherit it

from dask.distributed import Client, LocalCluster  # noqa: E402

import clustergnn.distributed  # noqa: E402
from clustergnn import _clustergnn  # noqa: E402

BIN = Path(__file__).resolve().parents[1] / "target" / "release" / "clustergnn"


def noop(x):
    return x


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("images", type=Path)
    ap.add_argument("--pairs", default="sequential:4")
    ap.add_argument("--matcher", default="clustergnn-sift")
    ap.add_argument("--features", default="sift")
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--noop-tasks", type=int, default=2000)
    a = ap.parse_args()
    images = str(a.images.resolve())
    _clustergnn.tune_allocator()  # this process as the CLI and the workers run
    fopts = dict(features=a.features, max_keypoints=a.max_keypoints)
    work = Path(tempfile.mkdtemp(prefix="cgnn-bench-dask-"))
    base = work / "features-once"
    pairs = _clustergnn.collection_pairs(images, str(base), a.pairs, **fopts)
    names = sorted({n for p in pairs for n in p})
    t = time.time()
    _clustergnn.extract_collection(images, str(base), names, **fopts)
    print(f"{len(names)} images, {len(pairs)} pairs ({a.pairs}), {a.features} "
          f"{a.max_keypoints}, {a.matcher}; extraction once: {time.time() - t:.1f} s")

    def fresh(tag):
        d = work / tag
        shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(base, d)
        return d

    clusters = {w: LocalCluster(n_workers=w, threads_per_worker=1, processes=True,
                                dashboard_address=None) for w in (1, 2)}
    clients = {w: Client(c) for w, c in clusters.items()}
    for c in clients.values():  # warm: the workers load the matcher once
        clustergnn.distributed.match_pairs(c, images, pairs[:2], fresh("warm"),
                                           matcher=a.matcher, **fopts)
    m = _clustergnn.RawMatcher(a.matcher)
    times = {"single process": [], "CLI match-pairs": [], "1 worker": [], "2 workers": []}
    for r in range(a.repeats):
        d = fresh(f"single-{r}")
        (d / "pairs.txt").write_text("".join(f"{x} {y}\n" for x, y in pairs))
        t = time.time()
        _clustergnn.match_collection(images, str(d), m, pairs=str(d / "pairs.txt"), **fopts)
        times["single process"].append(time.time() - t)
        d = fresh(f"cli-{r}")
        (d / "pairs.txt").write_text("".join(f"{x} {y}\n" for x, y in pairs))
        t = time.time()
        subprocess.run([str(BIN), "match-pairs", "--images", images, "--pairs",
                        str(d / "pairs.txt"), "--matcher", a.matcher, "--features", a.features,
                        "--max-keypoints", str(a.max_keypoints), "--out", str(d)],
                       check=True, capture_output=True)
        times["CLI match-pairs"].append(time.time() - t)
        for w in (1, 2):
            d = fresh(f"w{w}-{r}")
            t = time.time()
            s = clustergnn.distributed.match_pairs(clients[w], images, pairs, d,
                                                   matcher=a.matcher, **fopts)
            times[f"{w} worker" + ("s" if w > 1 else "")].append(time.time() - t)
            assert s["matched"] == len(pairs) and s["extracted"] == 0, s
    print("| run | wall (median) | pairs / s | vs single process |")
    print("|---|---|---|---|")
    single = statistics.median(times["single process"])
    for k, v in times.items():
        med = statistics.median(v)
        print(f"| {k} | {med:.1f} s | {len(pairs) / med:.2f} | {single / med:.2f}x |")

    c = clients[2]
    for n in (100, a.noop_tasks):  # the first warms the scheduler
        t = time.time()
        c.gather(c.map(noop, range(n), pure=False))
        per = (time.time() - t) / n
    print(f"scheduler: {1000 * per:.2f} ms per no-op task ({a.noop_tasks} tasks, 2 workers)")
    # A shard task whose pairs are all done: the cost of one task of ours beyond matching.
    d = work / "w2-0"
    t = time.time()
    s = clustergnn.distributed.match_pairs(c, images, pairs, d, matcher=a.matcher, shards=16,
                                           **fopts)
    print(f"a resumed run (every pair done, 16 shards + extraction checks): "
          f"{time.time() - t:.2f} s, skipped {s['skipped']}")
    for x in list(clients.values()) + list(clusters.values()):
        x.close()
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
