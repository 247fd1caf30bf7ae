#!/usr/bin/env python3
"""Retrieval quality on a collection: recall, at K neighbours per image, of the pairs that
exhaustive matching + geometric verification finds (>= 15 fundamental-matrix inliers, COLMAP's
rule), and COLMAP's mapper on retrieval pairs against exhaustive pairs (the same match files:
only the choice of pairs differs).

    target/release/clustergnn match-pairs --images IMAGES --exhaustive --matcher nn --ratio 0.8 \\
        --out EXH [--features disk]
    scripts/retrieval_eval.py IMAGES EXH OUT [--ks 5,10,20] [--colmap-ks 10] [--features sift]
        [--vocabulary FILE] [--skip-colmap]

Needs the Python package (pip install ./python) and, for the mapper rows, `colmap` (3.8).
Writes OUT/{exhaustive.db, retrieval-K/, *.log}; prints one table.
"""
import argparse
import os
import shutil
import sqlite3
import subprocess
import time
from pathlib import Path

import clustergnn
from clustergnn import _clustergnn

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target" / "release" / "clustergnn"


def pair_from_id(pid):
    # COLMAP: pair_id = 2147483647 * id1 + id2, id1 < id2.
    return divmod(pid, 2147483647)


def verified_pairs(db):
    con = sqlite3.connect(db)
    names = dict(con.execute("SELECT image_id, name FROM images"))
    out = set()
    for pid, rows in con.execute("SELECT pair_id, rows FROM two_view_geometries"):
        if rows >= 15:
            a, b = pair_from_id(pid)
            out.add(tuple(sorted((names[a], names[b]))))
    con.close()
    return out


def export(images, matches, db, features, log):
    cmd = [str(BIN), "export-colmap", "--images", str(images), "--matches", str(matches),
           "--database", str(db), "--two-view-geometries", "--estimator", "ransac",
           "--features", features, "--overwrite"]
    with open(log, "w") as f:
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT)


def mapper(images, db, out, log):
    """COLMAP's mapper; returns (models, registered images over all models, points, largest
    model's registered images)."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    t = time.time()
    with open(log, "w") as f:
        subprocess.run(["colmap", "mapper", "--database_path", str(db), "--image_path",
                        str(images), "--output_path", str(out), "--Mapper.num_threads", "1"],
                       check=True, stdout=f, stderr=subprocess.STDOUT, env=env)
    wall = time.time() - t
    regs, pts = [], 0
    for m in sorted(p for p in out.iterdir() if p.is_dir()):
        a = subprocess.run(["colmap", "model_analyzer", "--path", str(m)], capture_output=True,
                           text=True, env=env)
        text = a.stdout + a.stderr
        get = lambda key: int(next(l.split(":")[-1] for l in text.splitlines()  # noqa: E731
                                   if key in l).strip())
        regs.append(get("Registered images"))
        pts += get("Points")
    return len(regs), sum(regs), pts, max(regs, default=0), wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("images", type=Path)
    ap.add_argument("exhaustive", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--ks", default="5,10,20")
    ap.add_argument("--colmap-ks", default="10")
    ap.add_argument("--features", default="sift")
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--skip-colmap", action="store_true")
    ap.add_argument("--vocabulary", type=Path, help="a vocabulary file instead of the shipped")
    ap.add_argument("--retrieval-out", type=Path,
                    help="the folder retrieval extracts its features into (default: EXH; "
                         "another one when --features differ from the exhaustive run's)")
    ap.add_argument("--vocabulary-images", type=Path,
                    help="the photos the vocabulary was fitted on: recall is also given over "
                         "the verified pairs of the other photos")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    fopts = dict(features=a.features, max_keypoints=a.max_keypoints)
    names = _clustergnn.list_images(str(a.images))
    n = len(names)

    db = a.out / "exhaustive.db"
    if not db.exists():
        t = time.time()
        export(a.images, a.exhaustive, db, a.features, a.out / "export-exhaustive.log")
        print(f"exhaustive verification: {time.time() - t:.0f} s")
    truth = verified_pairs(db)
    seen = set(os.listdir(a.vocabulary_images)) if a.vocabulary_images else set()
    unseen = {p for p in truth if not (set(p) & seen)}
    print(f"{n} images, {n * (n - 1) // 2} pairs, {len(truth)} verified (>= 15 inliers)")

    # Global descriptors from the cached features: the first call describes every image.
    rdir = a.retrieval_out or a.exhaustive
    store = rdir / "retrieval.safetensors"
    if store.exists():
        store.unlink()
    rows = []
    times = []
    for k in [int(x) for x in a.ks.split(",")]:
        t = time.time()
        pairs = _clustergnn.collection_pairs(
            str(a.images), str(rdir), f"retrieval:{k}",
            vocabulary=None if a.vocabulary is None else str(a.vocabulary), **fopts)
        times.append(time.time() - t)
        shutil.copy(rdir / "pairs-retrieval.txt", a.out / f"pairs-retrieval-{k}.txt")
        chosen = {tuple(sorted(p)) for p in pairs}
        found = len(truth & chosen)
        rows.append((k, len(chosen), found, found / max(len(truth), 1),
                     len(unseen & chosen), len(unseen)))
    print(f"describe (VLAD of cached features) + search, first K: {times[0]:.2f} s "
          f"({1000 * times[0] / n:.1f} ms per image); later K (descriptors reused, images "
          f"hashed) {1000 * sum(times[1:]) / max(len(times) - 1, 1) / n:.2f} ms per image")
    extra = " recall on photos the vocabulary did not see |" if seen else ""
    print("| K | pairs | share of exhaustive | verified pairs found | recall |" + extra)
    print("|---|---|---|---|---|" + ("---|" if seen else ""))
    for k, m, f, r, fu, nu in rows:
        col = f" {fu} / {nu} = {100 * fu / max(nu, 1):.1f} % |" if seen else ""
        print(f"| {k} | {m} | {100 * m / (n * (n - 1) / 2):.1f} % | {f} / {len(truth)} | "
              f"{100 * r:.1f} % |" + col)
    if a.skip_colmap:
        return

    results = [("exhaustive", n * (n - 1) // 2, len(truth)) +
               mapper(a.images, db, a.out / "sparse-exhaustive", a.out / "mapper-exhaustive.log")]
    for k in [int(x) for x in a.colmap_ks.split(",")]:
        sub = a.out / f"retrieval-{k}"
        shutil.rmtree(sub, ignore_errors=True)
        (sub / "matches").mkdir(parents=True)
        os.symlink((a.exhaustive / "features").resolve(), sub / "features")
        shutil.copy(a.exhaustive / "features.json", sub / "features.json")
        chosen = [tuple(line.split()) for line in
                  (a.out / f"pairs-retrieval-{k}.txt").read_text().splitlines()]
        for x, y in chosen:
            f = f"{x}__{y}.json"
            os.symlink((a.exhaustive / "matches" / f).resolve(), sub / "matches" / f)
        kdb = a.out / f"retrieval-{k}.db"
        export(a.images, sub, kdb, a.features, a.out / f"export-retrieval-{k}.log")
        results.append((f"retrieval K={k}", len(chosen), len(verified_pairs(kdb))) +
                       mapper(a.images, kdb, a.out / f"sparse-retrieval-{k}",
                              a.out / f"mapper-retrieval-{k}.log"))
    print("| pairs | matched | verified | models | registered (all models) | 3-D points | "
          "largest model | mapper wall |")
    print("|---|---|---|---|---|---|---|---|")
    for name, m, v, models, reg, pts, big, wall in results:
        print(f"| {name} | {m} | {v} | {models} | {reg} | {pts} | {big} | {wall:.0f} s |")


if __name__ == "__main__":
    main()
