#!/usr/bin/env python3
"""When is a localization a localization? Inlier counts and ratios of true and unrelated queries.

For each scene (the training photos whose names start with --scene), a reference model is built
from all but every 4th image (clustergnn.colmap.reconstruct: our features and matches, pycolmap
4.2's verification and mapping). Three kinds of queries are then localized against it, each
matched with every registered reference (a pairs file, so that retrieval cannot hide an
unrelated photo), with no intrinsics given (EXIF or the 1.2 x guess, as a new user has them):

- held-out: the scene's every 4th image, not in the model;
- leave-one-out: each registered reference, matched with the other references only; its pose
  in the model is its ground truth (positions in units where the model's median point depth is
  10, rotations in degrees);
- unrelated: --unrelated photos of other places (a seeded sample of the photos of no scene
  given), which must never get a pose.

Localization runs with its gate off (``min_inliers=0, min_inlier_ratio=0``) so that every pose
the estimator finds is seen. Printed: each kind's distribution of inliers and of the inlier
ratio (inliers / 2D-3D correspondences), the leave-one-out pose errors, and for a grid of gates
(minimum inliers, minimum ratio) the share of each kind that the gate would let through.

    pip install ./python pycolmap==4.2.0
    python3 scripts/localization_gate.py --images ../shared/data/train-images \\
        --scene openmvg-sceaux vggsfm-british_museum vggsfm-statue --unrelated 12 --work runs/gate
"""
import argparse
import inspect
import json
import random
from pathlib import Path

import numpy as np

import clustergnn
import clustergnn.colmap
import pycolmap

from localization_eval import quat_to_r

SCENE_SEP = "__"
GATES_INLIERS = [0, 12, 20, 30, 50, 100]
GATES_RATIO = [0.0, 0.1, 0.25, 0.4]


def link(folder, names, images):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        p = folder / n
        if not p.exists():
            p.symlink_to((images / n).resolve())


def quantiles(v):
    if not v:
        return "-"
    q = np.percentile(v, [0, 5, 50, 95, 100])
    return " / ".join(f"{x:.3g}" for x in q)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--scene", nargs="+", required=True, help="file name prefixes")
    ap.add_argument("--unrelated", type=int, default=12, help="unrelated photos per scene")
    ap.add_argument("--features", default=clustergnn.DEFAULT_FEATURES)
    ap.add_argument("--matcher", default=None, help="default: the features' default")
    ap.add_argument("--max-keypoints", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, required=True)
    args = ap.parse_args()
    matcher = args.matcher or clustergnn.default_matcher(args.features)
    gate_off = {}
    sig = inspect.signature(clustergnn.localize).parameters
    if "min_inliers" in sig:
        gate_off = dict(min_inliers=0, min_inlier_ratio=0.0)
    all_names = sorted(p.name for p in args.images.iterdir() if p.suffix.lower() == ".jpg")
    others = [n for n in all_names if not any(n.startswith(s) for s in args.scene)]
    rng = random.Random(args.seed)
    rows = []  # (kind, scene, name, inliers, correspondences, localized, pos err, rot err)
    for scene in args.scene:
        names = [n for n in all_names if n.startswith(scene)]
        held = names[3::4]
        refs = [n for n in names if n not in held]
        w = args.work / scene
        link(w / "refs", refs, args.images)
        model = w / "ref-model"
        if not (model / "images.bin").exists():
            rec = clustergnn.colmap.reconstruct(w / "refs", w / "ref-sfm", features=args.features,
                                                matcher=matcher, max_keypoints=args.max_keypoints)
            if rec is None:
                print(f"{scene}: the reference reconstruction failed")
                continue
            model.mkdir(exist_ok=True)
            rec.write_binary(str(model))
        rec = pycolmap.Reconstruction(str(model))
        registered = sorted(im.name for im in rec.images.values())
        by = {im.name: im for im in rec.images.values()}
        depths = [(by[n].cam_from_world() * rec.points3D[p.point3D_id].xyz)[2]
                  for n in registered for p in by[n].points2D if p.has_point3D()]
        unit = 10.0 / np.median(depths)
        unrelated = rng.sample(others, min(args.unrelated, len(others)))
        link(w / "held", held, args.images)
        link(w / "unrelated", unrelated, args.images)
        queries = ([("held-out", f"held/{n}") for n in held]
                   + [("leave-one-out", f"refs/{n}") for n in registered]
                   + [("unrelated", f"unrelated/{n}") for n in unrelated])
        (w / "queries.txt").write_text("".join(q + "\n" for _, q in queries))
        pairs = []
        for kind, q in queries:
            own = q.split("/", 1)[1]
            pairs += [f"{q} {r}\n" for r in registered if not (kind == "leave-one-out" and r == own)]
        (w / "pairs.txt").write_text("".join(pairs))
        out = w / "results.txt"
        clustergnn.localize(model, w / "refs", w / "queries.txt", out, matcher=matcher,
                            features=args.features, pairs=w / "pairs.txt",
                            max_keypoints=args.max_keypoints, **gate_off)
        log = {r["name"]: r for r in map(json.loads, Path(f"{out}.log.jsonl").read_text()
                                           .splitlines())}
        for kind, q in queries:
            r = log[q]
            pos = rot = np.nan
            if kind == "leave-one-out" and r["localized"]:
                own = by[q.split("/", 1)[1]].cam_from_world()
                R_true = own.rotation.matrix()
                c_true = -R_true.T @ np.asarray(own.translation)
                R = quat_to_r(r["qvec"])
                c = -R.T @ np.asarray(r["tvec"])
                pos = float(np.linalg.norm(c - c_true) * unit)
                cos = (np.trace(R @ R_true.T) - 1) / 2
                rot = float(np.degrees(np.arccos(np.clip(cos, -1, 1))))
            rows.append((kind, scene, q, r["inliers"], r["correspondences"], r["localized"],
                         pos, rot))
        print(f"{scene}: {len(registered)}/{len(refs)} references registered, "
              f"{len(queries)} queries", flush=True)
    kinds = ["held-out", "leave-one-out", "unrelated"]
    print("\n| kind | queries | with a pose | inliers: min / 5 % / median / 95 % / max "
          "| inlier ratio: min / 5 % / median / 95 % / max |")
    print("|---|---|---|---|---|")
    for k in kinds:
        r = [x for x in rows if x[0] == k]
        loc = [x for x in r if x[5]]
        print(f"| {k} | {len(r)} | {len(loc)} | {quantiles([x[3] for x in loc])} | "
              f"{quantiles([x[3] / max(x[4], 1) for x in loc])} |")
    loo = [x for x in rows if x[0] == "leave-one-out" and x[5]]
    if loo:
        print(f"\nleave-one-out pose errors (median depth 10 units): position "
              f"{quantiles([x[6] for x in loo])}, rotation {quantiles([x[7] for x in loo])} deg")
        for x in sorted(loo, key=lambda x: x[3])[:5]:
            print(f"  fewest inliers: {x[1]} {x[2]}: {x[3]}/{x[4]}, {x[6]:.3f} u, {x[7]:.2f} deg")
    print("\nShare given a pose by each gate (min inliers, min ratio): held-out / leave-one-out "
          "/ unrelated\n")
    print("| min inliers | " + " | ".join(f"ratio >= {g}" for g in GATES_RATIO) + " |")
    print("|---|" + "---|" * len(GATES_RATIO))
    for gi in GATES_INLIERS:
        cells = []
        for gr in GATES_RATIO:
            shares = []
            for k in kinds:
                r = [x for x in rows if x[0] == k]
                ok = [x for x in r if x[5] and x[3] >= gi and x[3] / max(x[4], 1) >= gr]
                shares.append(f"{100 * len(ok) / max(len(r), 1):.0f}")
            cells.append(" / ".join(shares))
        print(f"| {gi} | " + " | ".join(cells) + " |")
    print("\nunrelated queries with a pose (gate off), most inliers first:")
    for x in sorted((x for x in rows if x[0] == "unrelated" and x[5]), key=lambda x: -x[3])[:8]:
        print(f"  {x[1]} {x[2]}: {x[3]}/{x[4]} ({100 * x[3] / max(x[4], 1):.1f} %)")


if __name__ == "__main__":
    main()
