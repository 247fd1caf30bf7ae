#!/usr/bin/env python3
"""Visual localization on the multi-view scenes at hand, the paper's third task on our data.

For a scene (the training photos whose names start with --scene): every 4th image (index 3,
7, ...) is a query, the others are references. The ground truth is one reconstruction of all
the images per scene, built once with --gt-pipeline (clustergnn.colmap.reconstruct: our
features and matches, pycolmap 4.2's verification and mapping) and shared by every pipeline;
a full model with a non-positive focal length is refused. Each pipeline builds its own
reference model from the references; the ground truth is aligned to it by a similarity
(Umeyama) fitted on the camera centres of the references registered in both, and the fit's
RMS is printed (a large one means the two models disagree, and that scene's figures mean
little). The queries are localized with clustergnn.localize (retrieval of up to 20
references), given the intrinsics of the ground-truth model (as Aachen's and InLoc's queries
come with theirs), their 2D-3D correspondences saved.

Units: the models' scale is arbitrary, so metres are scaled to the scene: each reference
model is scaled so that the median depth of its 3-D points in the reference images is 10 m.
Reported: the share of queries within (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg), and the
time per query by stage (from the log). Then the estimators on the same real correspondences:
ours (clustergnn.geometry.absolute_pose), PoseLib 2.0.5 (estimate_absolute_pose) and pycolmap
4.2 (estimate_and_refine_absolute_pose), all at 12 px, each with --estimator-seeds seeds per
query; shares averaged over seeds, standard errors over queries (paired for the differences).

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
# Finer levels for the estimators on the same correspondences (the coarse ones rarely separate).
EST_LEVELS = [(0.05, 0.5), (0.1, 1.0)] + LEVELS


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


def median_depth_metre(ref):
    """The factor that makes the median depth of the model's points in its images 10 m."""
    depths = []
    for im in ref.images.values():
        T = im.cam_from_world()
        for p in im.points2D:
            if p.has_point3D():
                depths.append((T * ref.points3D[p.point3D_id].xyz)[2])
    return 10.0 / np.median(depths)


def rotation_deg(R, Rt):
    return float(np.degrees(np.arccos(np.clip((np.trace(R.T @ Rt) - 1) / 2, -1, 1))))


def link_images(folder, names, images):
    folder.mkdir(parents=True)
    for n in names:
        (folder / n).symlink_to((images / n).resolve())


def ground_truth(args, scene, names):
    """The scene's full reconstruction, built once with the ground-truth pipeline and reused."""
    features, matcher = args.gt_pipeline.split(":")
    w = args.work / scene / f"gt-{features}-{matcher}-{args.gt_max_keypoints}"
    model = w / "model"
    if not (model / "images.bin").is_file():
        if w.exists():
            shutil.rmtree(w)
        link_images(w / "all", names, args.images)
        full = clustergnn.colmap.reconstruct(w / "all", w / "sfm", features=features,
                                             matcher=matcher,
                                             max_keypoints=args.gt_max_keypoints)
        if full is None:
            return None
        tmp = w / "model.tmp"
        tmp.mkdir()
        full.write_binary(str(tmp))
        tmp.rename(model)
    import pycolmap
    full = pycolmap.Reconstruction(str(model))
    broken = [c for c in full.cameras.values() if c.params[0] <= 0]
    if broken:
        print(f"{scene}: the ground-truth reconstruction has a camera of focal length "
              f"{broken[0].params[0]:.1f}; scene skipped")
        return None
    return full


def ours(p2, p3, camera, seed):
    import clustergnn.geometry as geometry
    r = geometry.absolute_pose(p2, p3, camera, threshold=12.0, seed=seed)
    return (None, None) if r is None else (r["R"], r["t"])


def poselib_pose(p2, p3, camera, seed):
    import poselib
    pose, _ = poselib.estimate_absolute_pose(
        p2, p3, camera, {"max_reproj_error": 12.0, "seed": seed}, {})
    return pose.R, pose.t


def pycolmap_pose(p2, p3, camera, seed):
    import pycolmap
    cam = pycolmap.Camera(model=camera["model"], width=camera["width"],
                          height=camera["height"], params=camera["params"])
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = 12.0
    opts.ransac.random_seed = seed
    r = pycolmap.estimate_and_refine_absolute_pose(p2, p3, cam, estimation_options=opts)
    if r is None:
        return None, None
    T = r["cam_from_world"]
    return T.rotation.matrix(), np.asarray(T.translation)


ESTIMATORS = {"ours": ours, "poselib": poselib_pose, "pycolmap": pycolmap_pose}


def share_cells(within):
    """'mean +- se' (%) per level of a (queries, levels) array of per-query shares."""
    n = len(within)
    return [f"{100 * c.mean():.1f} +- {100 * c.std(ddof=1) / np.sqrt(n) if n > 1 else 0:.1f}"
            for c in within.T]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--scene", nargs="+", required=True, help="file name prefixes")
    ap.add_argument("--pipelines", nargs="+", default=["sift:nn", "sift:clustergnn-sift"],
                    help="FEATURES:MATCHER")
    ap.add_argument("--gt-pipeline", default="aliked:lightglue-aliked",
                    help="FEATURES:MATCHER of the ground-truth reconstructions")
    ap.add_argument("--gt-max-keypoints", type=int, default=2048)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--estimator-seeds", type=int, default=5)
    args = ap.parse_args()
    rows = []  # (pipeline, scene, query, metres, degrees, times)
    est_rows = []  # (pipeline, scene, query, estimator, [within per level] averaged, ms)
    for scene in args.scene:
        names = sorted(p.name for p in args.images.iterdir() if p.name.startswith(scene))
        queries = names[3::4]
        refs = [n for n in names if n not in queries]
        t0 = time.perf_counter()
        full = ground_truth(args, scene, names)
        if full is None:
            continue
        full_by = {im.name: im for im in full.images.values()}
        print(f"{scene}: ground truth {len(full.images)}/{len(names)} images "
              f"({args.gt_pipeline}, {time.perf_counter() - t0:.0f} s)")
        for pipe in args.pipelines:
            features, matcher = pipe.split(":")
            w = args.work / scene / pipe.replace(":", "-")
            if w.exists():
                shutil.rmtree(w)
            link_images(w / "refs", refs, args.images)
            link_images(w / "queries", queries, args.images)
            opts = dict(features=features, matcher=matcher, max_keypoints=args.max_keypoints)
            t0 = time.perf_counter()
            ref = clustergnn.colmap.reconstruct(w / "refs", w / "ref-sfm", **opts)
            build = time.perf_counter() - t0
            if ref is None:
                print(f"{scene} {pipe}: the reference reconstruction failed")
                continue
            model = w / "ref-model"
            model.mkdir()
            ref.write_binary(str(model))
            # The similarity ground truth -> reference on the shared references.
            ref_by = {im.name: im for im in ref.images.values()}
            shared = [n for n in refs if n in ref_by and n in full_by]
            if len(shared) < 3:
                print(f"{scene} {pipe}: {len(shared)} references shared with the ground "
                      "truth, too few to align")
                continue
            src = np.array([centre(full_by[n])[0] for n in shared])
            dst = np.array([centre(ref_by[n])[0] for n in shared])
            s, Ra, ta = umeyama(src, dst)
            metre = median_depth_metre(ref)
            fit = np.linalg.norm((s * src @ Ra.T + ta) - dst, axis=1)
            align = float(np.sqrt((fit ** 2).mean()) * metre)
            # The query list: a path per line with the camera of the ground truth.
            lines = []
            for n in queries:
                if n in full_by:
                    c = full.cameras[full_by[n].camera_id]
                    lines.append(f"queries/{n} {c.model.name} {c.width} {c.height} "
                                 + " ".join(repr(float(v)) for v in c.params) + "\n")
            qlist = w / "queries.txt"
            qlist.write_text("".join(lines))
            out = w / "results.txt"
            summary = clustergnn.localize(model, w / "refs", qlist, out, matcher=matcher,
                                          features=features, retrieval=20,
                                          max_keypoints=args.max_keypoints,
                                          save_correspondences=True)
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
                rec = next(r for r in log if r["name"].endswith(n))
                if n in got:
                    R, t = got[n]
                    rows.append((pipe, scene, n, np.linalg.norm(-R.T @ t - c_true) * metre,
                                 rotation_deg(R, R_true), rec["times_ms"]))
                else:
                    rows.append((pipe, scene, n, np.inf, np.inf, rec["times_ms"]))
                # The estimators on this query's saved 2D-3D.
                cf_ = json.loads((w / "results.txt.work" / "correspondences" /
                                  f"{rec['name'].replace('/', '%')}.json").read_text())
                if len(cf_["points2d"]) < 4:
                    continue
                p2, p3 = np.array(cf_["points2d"]), np.array(cf_["points3d"])
                camera = {"model": cf_["camera_model"], "width": cf_["width"],
                          "height": cf_["height"], "params": cf_["camera_params"]}
                for e, fn in ESTIMATORS.items():
                    hits, ms = [], []
                    for seed in range(args.estimator_seeds):
                        t1 = time.perf_counter()
                        R, t = fn(p2, p3, camera, seed)
                        ms.append(1e3 * (time.perf_counter() - t1))
                        if R is None:
                            hits.append([False] * len(EST_LEVELS))
                            continue
                        dp = np.linalg.norm(-R.T @ t - c_true) * metre
                        da = rotation_deg(R, R_true)
                        hits.append([(dp < d) and (da < a) for d, a in EST_LEVELS])
                    est_rows.append((pipe, scene, n, e, np.mean(hits, 0), np.mean(ms),
                                     len(p2)))
            print(f"{scene} {pipe}: {len(ref.images)}/{len(refs)} references, {len(shared)} "
                  f"shared with the ground truth (alignment RMS {align:.3f} m), "
                  f"{summary}, reference model built in {build:.0f} s")
    print("\n| pipeline | queries | " + " | ".join(f"({d} m, {a} deg)" for d, a in LEVELS)
          + " | median m / deg | ms features / retrieval / matching / pose |")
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
                        ["features", "retrieval", "matching", "pose"]) if t else "-"
        print(f"| {pipe} | {len(r)} | " + " | ".join(f"{v:.1f}" for v in shares)
              + f" | {np.median(dp):.3f} / {np.median(da):.2f} | {ms} |")
    if not est_rows:
        return
    print(f"\nEstimators on the queries' saved 2D-3D ({args.estimator_seeds} seeds per query, "
          "12 px; all pipelines pooled)\n")
    print("| estimator | query sets | " + " | ".join(f"({d} m, {a} deg)" for d, a in EST_LEVELS)
          + " | ms per query |")
    print("|---|---|" + "---|" * len(EST_LEVELS) + "---|")
    keys = sorted({(x[0], x[1], x[2]) for x in est_rows})
    by = {(x[0], x[1], x[2], x[3]): x for x in est_rows}
    within = {e: np.array([by[k + (e,)][4] for k in keys]) for e in ESTIMATORS}
    for e in ESTIMATORS:
        ms = np.mean([by[k + (e,)][5] for k in keys])
        print(f"| {e} | {len(keys)} | " + " | ".join(share_cells(within[e])) + f" | {ms:.1f} |")
    for other in ["poselib", "pycolmap"]:
        diff = (within["ours"] - within[other]).T
        print(f"| ours - {other} | {len(keys)} | " + " | ".join(
            f"{100 * d.mean():+.1f} +- {100 * d.std(ddof=1) / np.sqrt(len(d)):.1f}"
            for d in diff) + " | |")
    print(f"\n2D-3D per query: median {int(np.median([x[6] for x in est_rows]))}")


if __name__ == "__main__":
    main()
