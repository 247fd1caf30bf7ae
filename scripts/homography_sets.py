#!/usr/bin/env python3
"""Homography problems that nobody tuned an estimator to, for comparing robust estimators on
hundreds of pairs instead of the dev set's 11 (issue 37). Two kinds:

`warp` -- real matches with the truth known: training photos, each warped by a random
wide-baseline homography (corners moved by 10-30 % of the image, up to 20 degrees of rotation
(the learned features are not rotation-invariant), scale 0.6-1.6) with an illumination change,
written as a homography pairs file (`IMG0 IMG1 h11..h33`) for `clustergnn eval`:

    python3 scripts/homography_sets.py warp runs/hwarp --pairs 80 --seed 0 \
        --images ../shared/data/train-images
    clustergnn eval --dataset runs/hwarp/pairs.txt --features aliked --matcher clustergnn-aliked \
        --out runs/hwarp/aliked-clustergnn-aliked

(the matchers were trained on synthetic warps of these photos, so these sets judge estimators
on the matches, not the matchers);

`synthetic` -- point correspondences only, drawn by `scripts/homography_versus.py` through
`problems()` below: clustered inliers (1-4 Gaussian blobs), 15-60 of them, Gaussian noise of
0.5-2 px in both images, 20-80 % outliers (random pixel pairs, and a third of them from a second,
wrong homography: a repeated structure), the same random homographies.
"""
import argparse
from pathlib import Path

import numpy as np

W, H = 1024, 768


def random_homography(rng, w=W, h=H, strength=0.3, rotation=45):
    """A wide-baseline homography of a w x h image: each corner moved by up to `strength` of the
    image's size (strong perspective), after a rotation of up to `rotation` degrees and a scale of
    0.6-1.6 about the center, recentred so that the image's center stays inside."""
    c = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=float)
    angle = np.radians(rng.uniform(-rotation, rotation))
    scale = np.exp(rng.uniform(np.log(0.6), np.log(1.6)))
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    center = np.array([w / 2, h / 2])
    d = (c - center) @ rot.T * scale + center
    d += rng.uniform(-strength, strength, size=(4, 2)) * [w, h]
    d += center - d.mean(axis=0)
    return dlt4(c, d)


def dlt4(a, b):
    rows = []
    for (x, y), (u, v) in zip(a, b):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    _, _, vt = np.linalg.svd(np.array(rows))
    m = vt[-1].reshape(3, 3)
    return m / m[2, 2]


def apply(Hm, p):
    q = np.c_[p, np.ones(len(p))] @ Hm.T
    return q[:, :2] / q[:, 2:]


def inside(p, w=W, h=H):
    return (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)


def problems(n, seed, inliers=(15, 60), parallax=False):
    """`n` synthetic problems: dicts of p0, p1 (float64, N x 2), H (the truth), size (w, h), with
    `inliers` (low, high) true matches each. With `parallax`, 10-50 % more matches (as many as
    the inliers times that share) lie off the plane, in one blob of their own: they follow a
    second homography that moves them 3-12 px from where the truth puts them (a nearby surface,
    the background, a plane seen with parallax), the kind of structure that real photos add and
    that pulls an estimator's model away from the plane the truth describes."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        Hm = random_homography(rng)
        n_in = int(rng.integers(inliers[0], inliers[1] + 1))
        share = rng.uniform(0.2, 0.8)
        n_out = int(round(n_in * share / (1 - share)))
        noise = rng.uniform(0.5, 2.0)
        blobs = int(rng.integers(1, 5))
        centers = np.c_[rng.uniform(0.1, 0.9, blobs) * W, rng.uniform(0.1, 0.9, blobs) * H]
        sigma = rng.uniform(0.03, 0.15, blobs) * W
        p0 = []
        tries = 0
        while len(p0) < n_in and tries < 100:
            tries += 1
            k = rng.integers(0, blobs, 4 * n_in)
            cand = centers[k] + rng.normal(size=(4 * n_in, 2)) * sigma[k, None]
            cand = cand[inside(cand) & inside(apply(Hm, cand))]
            p0.extend(cand[: n_in - len(p0)])
        if len(p0) < n_in:
            continue
        p0 = np.array(p0)
        p1 = apply(Hm, p0)
        p0 = p0 + rng.normal(size=p0.shape) * noise
        p1 = p1 + rng.normal(size=p1.shape) * noise
        # Outliers: random pixel pairs, and a third from a wrong homography (repeated
        # structure: consistent among themselves).
        n_struct = n_out // 3
        o0 = np.c_[rng.uniform(0, W, n_out), rng.uniform(0, H, n_out)]
        o1 = np.c_[rng.uniform(0, W, n_out), rng.uniform(0, H, n_out)]
        if n_struct >= 4:
            wrong = random_homography(rng)
            o1[:n_struct] = apply(wrong, o0[:n_struct]) + rng.normal(size=(n_struct, 2)) * noise
        if parallax:
            n_par = max(int(round(n_in * rng.uniform(0.1, 0.5))), 4)
            c = np.array([rng.uniform(0.1, 0.9) * W, rng.uniform(0.1, 0.9) * H])
            a0 = c + rng.normal(size=(n_par, 2)) * rng.uniform(0.05, 0.15) * W
            a1 = apply(Hm, a0)
            # A second surface: an offset that grows from 3 to 12 px across the blob.
            shift = rng.normal(size=2)
            shift *= rng.uniform(3, 12) / np.linalg.norm(shift)
            a1 = a1 + shift + rng.normal(size=a1.shape) * noise
            a0 = a0 + rng.normal(size=a0.shape) * noise
            o0, o1 = np.r_[o0, a0], np.r_[o1, a1]
        q0, q1 = np.r_[p0, o0], np.r_[p1, o1]
        order = rng.permutation(len(q0))
        out.append(dict(p0=q0[order], p1=q1[order], H=Hm, size=(W, H), inliers=n_in,
                        outlier_share=share))
    return out


def warp_set(out, n, seed, images, longest, strength=(0.1, 0.3), rotation=20, jpeg=False):
    import cv2
    rng = np.random.default_rng(seed)
    photos = sorted(p for p in Path(images).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    # More pairs than photos: each photo warped several times.
    chosen = rng.choice(len(photos), size=n if n > len(photos) else min(n, len(photos)),
                        replace=n > len(photos))
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    lines = []
    for k, i in enumerate(chosen):
        img = cv2.imread(str(photos[i]), cv2.IMREAD_COLOR)
        s = longest / max(img.shape[:2])
        img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)),
                         interpolation=cv2.INTER_AREA)
        h, w = img.shape[:2]
        Hm = random_homography(rng, w, h, strength=rng.uniform(*strength), rotation=rotation)
        warped = cv2.warpPerspective(img, Hm, (w, h), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT)
        # Illumination: gain, gamma and sensor noise.
        gain, gamma = rng.uniform(0.5, 1.5), rng.uniform(0.6, 1.6)
        f = np.clip(255 * (gain * warped / 255.0) ** gamma + rng.normal(0, 3, warped.shape), 0, 255)
        ext = "jpg" if jpeg else "png"
        a, b = f"images/{k:03d}a.{ext}", f"images/{k:03d}b.{ext}"
        cv2.imwrite(str(out / a), img)
        cv2.imwrite(str(out / b), f.astype(np.uint8))
        lines.append(f"{a} {b} " + " ".join(f"{v:.12g}" for v in Hm.ravel()))
    (out / "pairs.txt").write_text("\n".join(lines) + "\n")
    print(f"{len(lines)} pairs in {out / 'pairs.txt'}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("kind", choices=["warp"])
    ap.add_argument("out")
    ap.add_argument("--pairs", type=int, default=80)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--images", default="../shared/data/train-images")
    ap.add_argument("--longest", type=int, default=800, help="the photos' longer side, px")
    ap.add_argument("--jpeg", action="store_true",
                    help="write JPEGs (OpenCV's quality 95, 4:2:0) instead of PNGs, as cameras do")
    ap.add_argument("--hard", action="store_true",
                    help="corners moved by 25-45 %% of the image, up to 30 degrees of rotation")
    a = ap.parse_args()
    strength, rotation = ((0.25, 0.45), 30) if a.hard else ((0.1, 0.3), 20)
    warp_set(a.out, a.pairs, a.seed, a.images, a.longest, strength, rotation, a.jpeg)


if __name__ == "__main__":
    main()
