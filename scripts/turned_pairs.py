#!/usr/bin/env python3
"""Turned copies of a pairs file: image 1 of every pair turned in its plane, its truth with it.

    python3 scripts/turned_pairs.py --pairs ../shared/data/dev/homography/pairs.txt \
        --angles 0 90 180 45 random --out runs/turned/homography [--seed 0]

writes OUT/<angle>/pairs.txt and OUT/<angle>/images/<i>.png for each angle (degrees,
counter-clockwise as the picture is shown; `random`: one uniform angle per pair, from --seed).
Image 0 stays as it is (the pairs file names it relative to its new folder); image 1 is read as
OpenCV reads it (EXIF orientation applied, libjpeg-turbo's pixels), turned and stored losslessly
as PNG: a multiple of 90 degrees is an exact permutation of its pixels (np.rot90), any other
angle is bilinear (cv2.warpAffine) onto the turned image's bounding box, black outside.

Pixel (0, 0) is the centre of the top-left pixel. The turn maps a pixel p of image 1 to
p' = M p, M = [R2 | c' - R2 c], R2 = [[cos, sin], [-sin, cos]] (y down, so this is
counter-clockwise on screen), c and c' the centres ((w - 1) / 2, (h - 1) / 2) of the image and
of its bounding box.
- Homography pairs: H' = M H (image 0's pixels to turned image 1's).
- Pose pairs (SuperGlue format): the camera turns about its optical axis with the image. M K1 is
  written as K1' R' (RQ: K1' upper triangular with positive focal lengths, R' a turn about the
  z axis); then K1'^-1 p' = R' K1^-1 p exactly, so K1' is the new intrinsics and
  T_0to1' = [R' 0; 0 1] T_0to1. With fx = fy, R' is the turn itself and K1' moves only the
  principal point; at multiples of 90 degrees it is SuperGlue's rotate_intrinsics /
  rotate_pose_inplane for EXIF rotations.
The angle of each pair is written to OUT/<angle>/angles.txt.
"""

import argparse
import math
import os
import sys

import cv2
import numpy as np


def turn_matrix(angle_deg, w, h):
    """M (3x3) and the turned image's size for an image of w x h pixels."""
    k = angle_deg / 90.0
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    if abs(k - round(k)) < 1e-9:
        c, s = round(c), round(s)
        nw, nh = (h, w) if round(k) % 2 else (w, h)
    else:
        nw = int(math.ceil(abs(w * c) + abs(h * s) - 1e-9))
        nh = int(math.ceil(abs(w * s) + abs(h * c) - 1e-9))
    r2 = np.array([[c, s], [-s, c]], dtype=np.float64)
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    new_centre = np.array([(nw - 1) / 2.0, (nh - 1) / 2.0])
    m = np.eye(3)
    m[:2, :2] = r2
    m[:2, 2] = new_centre - r2 @ centre
    return m, (nw, nh)


def turn_image(img, angle_deg):
    h, w = img.shape[:2]
    m, (nw, nh) = turn_matrix(angle_deg, w, h)
    k = angle_deg / 90.0
    if abs(k - round(k)) < 1e-9:
        out = np.ascontiguousarray(np.rot90(img, k=int(round(k)) % 4))
    else:
        out = cv2.warpAffine(img, m[:2], (nw, nh), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    assert out.shape[1] == nw and out.shape[0] == nh
    return out, m


def rq_turn(m, k):
    """M K = K' R': K' upper triangular (positive diagonal), R' a turn about z."""
    a = (m @ k)[:2, :2]
    cc, dd = a[1, 0], a[1, 1]
    n = math.hypot(cc, dd)
    q = np.array([[dd, -cc], [cc, dd]]) / n
    u = a @ q.T
    k2 = np.eye(3)
    k2[:2, :2] = u
    k2[1, 0] = 0.0
    k2[:2, 2] = (m @ k)[:2, 2]
    r = np.eye(4)
    r[:2, :2] = q
    assert u[0, 0] > 0 and u[1, 1] > 0 and abs(u[1, 0]) < 1e-9 * n
    return k2, r


def fmt(v):
    return " ".join(repr(float(x)) for x in np.asarray(v).ravel())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", required=True)
    ap.add_argument("--angles", nargs="+", required=True,
                    help="degrees counter-clockwise, or `random`")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    base = os.path.dirname(os.path.abspath(args.pairs))
    lines = [l.split() for l in open(args.pairs) if l.strip() and not l.startswith("#")]
    for spec in args.angles:
        folder = os.path.join(args.out, spec)
        os.makedirs(os.path.join(folder, "images"), exist_ok=True)
        rng = np.random.default_rng(args.seed)
        out_lines, angles = [], []
        for i, f in enumerate(lines):
            angle = float(rng.uniform(0.0, 360.0)) if spec == "random" else float(spec)
            p0, p1 = os.path.join(base, f[0]), os.path.join(base, f[1])
            img = cv2.imread(p1, cv2.IMREAD_COLOR)
            if img is None:
                sys.exit(f"cannot read {p1}")
            turned, m = turn_image(img, angle)
            name1 = os.path.join("images", f"{i}.png")
            cv2.imwrite(os.path.join(folder, name1), turned)
            name0 = os.path.relpath(p0, folder)
            nums = np.array([float(x) for x in f[2:]])
            if len(nums) == 9:
                h = m @ nums.reshape(3, 3)
                out_lines.append(f"{name0} {name1} {fmt(h / h[2, 2])}")
            elif len(nums) == 36:
                if nums[0] != 0 or nums[1] != 0:
                    sys.exit(f"line {i + 1}: ROT0 ROT1 are not 0 0")
                k0, k1 = nums[2:11].reshape(3, 3), nums[11:20].reshape(3, 3)
                t = nums[20:36].reshape(4, 4)
                k1t, r = rq_turn(m, k1)
                out_lines.append(f"{name0} {name1} 0 0 {fmt(k0)} {fmt(k1t)} {fmt(r @ t)}")
            else:
                sys.exit(f"line {i + 1}: neither a homography nor a pose pair")
            angles.append(f"{i} {angle:.6f}")
        with open(os.path.join(folder, "pairs.txt"), "w") as fh:
            fh.write("\n".join(out_lines) + "\n")
        with open(os.path.join(folder, "angles.txt"), "w") as fh:
            fh.write("\n".join(angles) + "\n")
        print(f"{folder}: {len(out_lines)} pairs")


if __name__ == "__main__":
    main()
