#!/usr/bin/env python3
"""Visual localization on the multi-view scenes at hand, the paper's third task on our data.

For a scene (the training photos whose names start with --scene): every 4th image (index 3,
7, ...) is a query, the others are references. The reference model is built from the
references with our pipeline (clustergnn.colmap.reconstruct: our features and matches,
pycolmap 4.2's verification and mapping); the ground truth is a reconstruction of all the
images the same way, aligned to the reference model by a similarity (Umeyama) fitted on the
camera centres of the references registered in both. The queries are then localized with
clustergnn.localize (retrieval of up to 20 references), given the intrinsics of the full
reconstruction (as Aachen's and InLoc's queries come with theirs).

Units: the models' scale is arbitrary, so metres are scaled to the scene: the reference
model is scaled so that the median depth of its 3-D points in the reference images is 10 m.
Reported: the share of queries within (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg), and the
time per query by stage (from the log).

    python3 scripts/localization_eval.py --images ../shared/data/train-images \\
        --scene openmvg-sceaux --pipelines sift:nn sift:clustergnn-sift --work /tmp/loc
"""
import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

import clustergnn
import clustergnn.colmap

LEVELS = [(0.25, 2.0), (0.5, 5.0), (5.0, 10.0)]


def umeyama(src, dst):
    """s, R, t with dst ~ s R src + t."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    e = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2, 2] = -1
    R = u @ e @ vt
    s = np.trace(np.diag(d) @ e) / (a ** 2).sum(1).mean()
    return s, R, md - s * R @ ms


def centre(img):
    T = img.cam_from_world()
    R = T.rotation.matrix()
    return -R.T @ np.asarray(T.translation), R


def quat_to_r(q):
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--scene", nargs="+", required=True, help="file name prefixes")
    ap.add_argument("--pipelines", nargs="+", default=["sift:nn", "sift:clustergnn-sift"],
                    help="FEATURES:MATCHER")
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    args = ap.parse_args()
    rows = []
    for pipe in args.pipelines:
        features, matcher = pipe.split(":")
        for scene in args.scene:
            names = sorted(p.name for p in args.images.iterdir() if p.name.startswith(scene))
            queries = names[3::4]
            refs = [n for n in names if n not in queries]
            w = args.work / scene / pipe.replace(":", "-")
            if w.exists():
                shutil.rmtree(w)
            dirs = {k: w / k for k in ["refs", "all", "queries"]}
            for d in dirs.values():
                d.mkdir(parents=True)
            for n in names:
                (dirs["all"] / n).symlink_to((args.images / n).resolve())
                (dirs["queries" if n in queries else "refs"] / n).symlink_to(
                    (args.images / n).resolve())
            opts = dict(features=features, matcher=matcher, max_keypoints=args.max_keypoints)
            t0 = time.perf_counter()
            ref = clustergnn.colmap.reconstruct(dirs["refs"], w / "ref-sfm", **opts)
            full = clustergnn.colmap.reconstruct(dirs["all"], w / "all-sfm", **opts)
            build = time.perf_counter() - t0
            if ref is None or full is None:
                print(f"{scene} {pipe}: a reconstruction failed")
                continue
            # A ground truth with a camera of non-positive focal length is a broken (mirrored)
            # reconstruction: the scene is skipped, and said so.
            broken = [c for c in full.cameras.values() if min(c.params[:1]) <= 0]
            if broken:
                print(f"{scene} {pipe}: the full reconstruction has a camera of focal length "
                      f"{broken[0].params[0]:.1f}; no ground truth")
                continue
            model = w / "ref-model"
            model.mkdir()
            ref.write_binary(str(model))
            # The similarity full -> reference on the shared references.
            ref_by = {im.name: im for im in ref.images.values()}
            full_by = {im.name: im for im in full.images.values()}
            shared = [n for n in refs if n in ref_by and n in full_by]
            src = np.array([centre(full_by[n])[0] for n in shared])
            dst = np.array([centre(ref_by[n])[0] for n in shared])
            s, Ra, ta = umeyama(src, dst)
            # Metres: the median depth of the reference model's points is 10 m.
            depths = []
            for im in ref.images.values():
                T = im.cam_from_world()
                for p in im.points2D:
                    if p.has_point3D():
                        depths.append((T * ref.points3D[p.point3D_id].xyz)[2])
            metre = 10.0 / np.median(depths)
            # How well the similarity fits the shared centres (a mirrored or broken model
            # fits badly, and its "ground truth" means nothing).
            fit = np.linalg.norm((s * src @ Ra.T + ta) - dst, axis=1)
            align = float(np.sqrt((fit ** 2).mean()) * metre)
            # The query list: a path per line with the camera of the full reconstruction.
            lines = []
            for n in queries:
                if n in full_by:
                    c = full.cameras[full_by[n].camera_id]
                    lines.append(f"queries/{n} {c.model.name} {c.width} {c.height} "
                                 + " ".join(repr(float(v)) for v in c.params) + "\n")
            qlist = w / "queries.txt"
            qlist.write_text("".join(lines))
            out = w / "results.txt"
            summary = clustergnn.localize(model, dirs["refs"], qlist, out, matcher=matcher,
                                          features=features, retrieval=20,
                                          max_keypoints=args.max_keypoints)
            got = {}
            for line in out.read_text().splitlines():
                f = line.split()
                got[f[0].split("/", 1)[1]] = (quat_to_r([float(v) for v in f[1:5]]),
                                              np.array([float(v) for v in f[5:8]]))
            log = [json.loads(x) for x in (w / "results.txt.log.jsonl").read_text().splitlines()]
            for n in queries:
                if n not in full_by:
                    rows.append((pipe, scene, n, np.inf, np.inf, None))
                    continue
                cf, Rf = centre(full_by[n])
                c_true = s * Ra @ cf + ta
                R_true = Rf @ Ra.T
                if n not in got:
                    rows.append((pipe, scene, n, np.inf, np.inf, None))
                    continue
                R, t = got[n]
                c = -R.T @ t
                dp = np.linalg.norm(c - c_true) * metre
                da = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_true) - 1) / 2, -1, 1)))
                rec = next(r for r in log if r["name"].endswith(n))
                rows.append((pipe, scene, n, dp, da, rec["times_ms"]))
            print(f"{scene} {pipe}: {len(ref.images)}/{len(refs)} references, "
                  f"{len(full.images)}/{len(names)} in the full model, {len(shared)} shared "
                  f"(alignment RMS {align:.3f} m), "
                  f"{summary}, models built in {build:.0f} s")
    print("\n| pipeline | queries | " + " | ".join(f"({d} m, {a} deg)" for d, a in LEVELS)
          + " | median m / deg | ms retrieval / matching / pose |")
    print("|---|---|---|---|---|---|---|")
    for pipe in args.pipelines:
        r = [x for x in rows if x[0] == pipe]
        if not r:
            continue
        dp = np.array([x[3] for x in r])
        da = np.array([x[4] for x in r])
        shares = [100 * np.mean((dp < d) & (da < a)) for d, a in LEVELS]
        t = [x[5] for x in r if x[5]]
        ms = " / ".join(f"{np.mean([x[k] for x in t]):.0f}" for k in
                        ["retrieval", "matching", "pose"]) if t else "-"
        print(f"| {pipe} | {len(r)} | " + " | ".join(f"{v:.1f}" for v in shares)
              + f" | {np.median(dp):.3f} / {np.median(da):.2f} | {ms} |")


if __name__ == "__main__":
    main()
