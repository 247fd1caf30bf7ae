#!/usr/bin/env python3
"""End to end with pycolmap 4.2 (PyPI) on the 11 openmvg-sceaux photos: our pipelines through
`clustergnn.colmap.reconstruct` (SIFT + clustergnn-sift, DISK + LightGlue-DISK, ALIKED + LightGlue-ALIKED; COLMAP's
geometric verification and incremental mapping) against pycolmap's own (`extract_features` +
`match_exhaustive` + `incremental_mapping`, CPU). Prints one table: registered images, 3-D
points, mean track length, mean reprojection error, and the wall time of each stage.

    pip install ./python pycolmap==4.2.0 && scripts/fetch-weights.sh
    python3 scripts/pycolmap_e2e.py [--images ../shared/data/train-images] [--work /tmp/pycolmap-e2e]
        [--runs sift,disk,aliked,pycolmap] [--max-keypoints 2048]
        [--contrast-threshold 0.02]
"""
import argparse
import os
import shutil
import time
from pathlib import Path

import pycolmap

import clustergnn.colmap


def stats(rec):
    if rec is None:
        return [0, 0, 0.0, float("nan")]
    return [rec.num_reg_images(), rec.num_points3D(), rec.compute_mean_track_length(),
            rec.compute_mean_reprojection_error()]


def theirs(images, work):
    work.mkdir(parents=True)
    db = work / "database.db"
    t = {}
    start = time.perf_counter()
    pycolmap.extract_features(db, images, device=pycolmap.Device.cpu)
    t["extract"] = time.perf_counter() - start
    start = time.perf_counter()
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    t["match"] = time.perf_counter() - start
    t["database"] = 0.0
    start = time.perf_counter()
    (work / "sparse").mkdir()
    recs = pycolmap.incremental_mapping(db, images, work / "sparse")
    t["mapping"] = time.perf_counter() - start
    rec = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
    return rec, t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", default="../shared/data/train-images")
    ap.add_argument("--prefix", default="openmvg-sceaux__")
    ap.add_argument("--work", default="/tmp/pycolmap-e2e")
    ap.add_argument("--runs", default="sift,disk,pycolmap")
    ap.add_argument("--max-keypoints", type=int, default=2048, help="ours (pycolmap: 8192)")
    ap.add_argument("--contrast-threshold", type=float, default=None,
                    help="our SIFT's (default OpenCV's 0.04; 0.02 is COLMAP's peak threshold)")
    a = ap.parse_args()
    work = Path(a.work)
    if work.exists():
        shutil.rmtree(work)
    images = work / "images"
    images.mkdir(parents=True)
    for p in sorted(Path(a.images).iterdir()):
        if p.name.startswith(a.prefix):
            os.symlink(p.resolve(), images / p.name)
    rows = []
    for run in a.runs.split(","):
        if run == "pycolmap":
            rec, t = theirs(images, work / run)
            label = "pycolmap SIFT + exhaustive"
        else:
            matcher = {"sift": "clustergnn-sift", "disk": "lightglue-disk",
                       "aliked": "lightglue-aliked"}[run]
            t = {}
            rec = clustergnn.colmap.reconstruct(images, work / run, features=run,
                                                matcher=matcher, timings=t,
                                                max_keypoints=a.max_keypoints,
                                                contrast_threshold=(a.contrast_threshold
                                                                    if run == "sift" else None))
            label = f"ours {run.upper()} {a.max_keypoints} + {matcher}"
            if run == "sift" and a.contrast_threshold is not None:
                label += f" (contrast {a.contrast_threshold})"
        rows.append((label, stats(rec), t))
    print("| pipeline | registered | points | mean track | reproj. error px | extract s | "
          "match s | database s | mapping s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, s, t in rows:
        print(f"| {label} | {s[0]} | {s[1]} | {s[2]:.2f} | {s[3]:.3f} | {t['extract']:.1f} | "
              f"{t['match']:.1f} | {t['database']:.1f} | {t['mapping']:.1f} |")


if __name__ == "__main__":
    main()
