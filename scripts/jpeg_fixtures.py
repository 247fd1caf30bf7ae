#!/usr/bin/env python3
"""JPEG fixtures for tests/features.rs: small files written by OpenCV's encoder in every layout
the Rust decoder (src/image/jpeg/) claims to decode exactly, and what OpenCV's `imread`
(libjpeg-turbo) decodes from each, in color (RGB) and in grayscale, as PNG.

    python3 scripts/jpeg_fixtures.py tests/fixtures/jpeg
    python3 scripts/jpeg_fixtures.py --reduced-only tests/fixtures/jpeg   # only the 1/2, 1/4, 1/8 decodes

Also, with --check DIR_OR_FILES, compares `clustergnn dev decode-rgb` (and `--gray`) with
`cv2.imread` on real JPEGs and prints the share of differing values per file, e.g.

    python3 scripts/jpeg_fixtures.py --check ../shared/data/dev/pose ../shared/data/train-images

Needs opencv-python (4.10 bundles libjpeg-turbo 3.0.3).
"""
import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

# (name, width, height, extra imwrite flags)
S = cv2.IMWRITE_JPEG_SAMPLING_FACTOR
CASES = [
    ("420", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]),
    ("422", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422]),
    ("440", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_440]),
    ("444", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]),
    ("411", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_411]),
    ("420-restart", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, cv2.IMWRITE_JPEG_RST_INTERVAL, 2]),
    ("420-optimized", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, cv2.IMWRITE_JPEG_OPTIMIZE, 1]),
    ("420-q100", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, cv2.IMWRITE_JPEG_QUALITY, 100]),
    ("420-q5", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, cv2.IMWRITE_JPEG_QUALITY, 5]),
    ("420-large", 203, 130, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, cv2.IMWRITE_JPEG_QUALITY, 92]),
    ("422-4x3", 4, 3, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422]),
    ("420-3x2", 3, 2, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]),
    ("420-1x1", 1, 1, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]),
    ("gray", 61, 45, None),
    # Progressive: decoded by ours to the same pixels (tests/features.rs).
    ("420-progressive", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, cv2.IMWRITE_JPEG_PROGRESSIVE, 1]),
]


def picture(w, h, seed):
    """Smooth color ramps, a sharp disc and an edge, seeded noise: every DCT band is used."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 128 + 100 * np.sin(x / 7.0) * np.cos(y / 5.0)
    g = 255 * x / max(w - 1, 1)
    b = 255 * ((x - w / 2) ** 2 + (y - h / 2) ** 2 < (min(w, h) / 3) ** 2)
    img = np.stack([b, g, r], -1) + rng.normal(0, 12, (h, w, 3))
    img[:, : w // 3] = 255 - img[:, : w // 3]
    return np.clip(img, 0, 255).astype(np.uint8)


def rgb_ids(jpeg):
    """The same file with its JFIF segment removed and its components named R, G, B: libjpeg
    then takes the three planes as RGB (no YCbCr transform)."""
    assert jpeg[2:4] == b"\xff\xe0"
    jpeg = jpeg[:2] + jpeg[4 + int.from_bytes(jpeg[4:6], "big"):]
    sof = jpeg.index(b"\xff\xc0")
    out = bytearray(jpeg)
    for k, c in enumerate(b"RGB"):
        out[sof + 10 + 3 * k] = c
    sos = jpeg.index(b"\xff\xda")
    for k, c in enumerate(b"RGB"):
        out[sos + 5 + 2 * k] = c
    return bytes(out)


def write(out):
    out.mkdir(parents=True, exist_ok=True)
    for i, (name, w, h, flags) in enumerate(CASES + [("444-rgb", 61, 45, [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444])]):
        img = picture(w, h, i)
        if flags is None:
            img, flags = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), []
        path = out / f"{name}.jpg"
        assert cv2.imwrite(str(path), img, flags)
        if name == "444-rgb":
            path.write_bytes(rgb_ids(path.read_bytes()))
        rgb = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        cv2.imwrite(str(out / f"{name}.rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / f"{name}.gray.png"), cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
        print(path, path.stat().st_size, "bytes")
    write_reduced(out)


REDUCED = {
    2: (cv2.IMREAD_REDUCED_COLOR_2, cv2.IMREAD_REDUCED_GRAYSCALE_2),
    4: (cv2.IMREAD_REDUCED_COLOR_4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
    8: (cv2.IMREAD_REDUCED_COLOR_8, cv2.IMREAD_REDUCED_GRAYSCALE_8),
}


def write_reduced(out):
    """What OpenCV decodes at 1/2, 1/4 and 1/8 of the size (libjpeg's DCT scaling) from each
    sequential fixture: NAME.rgbD.png and NAME.grayD.png."""
    for path in sorted(out.glob("*.jpg")):
        if "progressive" in path.stem:
            continue
        for d, (colour, gray) in REDUCED.items():
            cv2.imwrite(str(out / f"{path.stem}.rgb{d}.png"), cv2.imread(str(path), colour))
            cv2.imwrite(str(out / f"{path.stem}.gray{d}.png"), cv2.imread(str(path), gray))


def check(paths, binary):
    files = []
    for p in map(Path, paths):
        files += sorted(q for q in p.rglob("*") if q.suffix.lower() in (".jpg", ".jpeg")) if p.is_dir() else [p]
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for f in files:
            row = [str(f)]
            for gray in (False, True):
                png = Path(tmp) / "d.png"
                subprocess.run([binary, "dev", "decode-rgb", str(f), str(png)] + (["--gray"] if gray else []),
                               check=True)
                ours = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
                ref = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
                if not gray:
                    ref = cv2.cvtColor(ref, cv2.COLOR_BGR2RGB)
                    ours = cv2.cvtColor(ours, cv2.COLOR_BGR2RGB)
                if ours.shape != ref.shape:
                    row.append(f"shape {ours.shape} vs {ref.shape}")
                    worst = 100.0
                    continue
                d = np.abs(ours.astype(int) - ref.astype(int))
                worst = max(worst, 100 * (d > 0).mean())
                row.append(f"{'gray' if gray else 'rgb'} {100 * (d > 0).mean():.4f} % differ, max {d.max()}")
            print(" | ".join(row), flush=True)
    print(f"{len(files)} files; worst share of differing values {worst:.4f} %")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", nargs="?", default="tests/fixtures/jpeg")
    ap.add_argument("--check", nargs="+")
    ap.add_argument("--reduced-only", action="store_true",
                    help="only write the reduced decodes of the JPEGs already in OUT")
    ap.add_argument("--binary", default="target/release/clustergnn")
    a = ap.parse_args()
    if a.check:
        check(a.check, a.binary)
    elif a.reduced_only:
        write_reduced(Path(a.out))
    else:
        write(Path(a.out))


if __name__ == "__main__":
    sys.exit(main())
