#!/usr/bin/env python3
"""The other image formats against OpenCV's imread: files written by OpenCV and Pillow (PNG
8/16-bit, gray, gray + alpha, RGBA, palette, Adam7-interlaced; TIFF 8/16-bit uncompressed, LZW,
deflate; WebP lossy and lossless; BMP; PPM/PGM), decoded by `clustergnn dev decode-rgb` (the
RGB extractors' pixels, and `--gray`, SIFT's) and compared value by value with
cv2.imread(IMREAD_COLOR) and cv2.imread(IMREAD_GRAYSCALE).

    python3 scripts/image_formats.py --binary target/release/clustergnn

Prints one line per file (values differing, the largest difference) and exits 1 if any file
differs (beyond the known one-level differences of KNOWN) or is refused; HEIC and camera RAW files must be refused with a message naming them.
"""
import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).parent))
from jpeg_fixtures import picture  # noqa: E402


def interlaced_png(path, rgb):
    """An Adam7-interlaced 8-bit RGB PNG (neither OpenCV nor Pillow writes one)."""
    import struct
    import zlib

    h, w = rgb.shape[:2]
    raw = b""
    for x0, y0, dx, dy in [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2)]:
        sub = rgb[y0::dy, x0::dx]
        if sub.size:
            raw += b"".join(b"\0" + row.tobytes() for row in sub)

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 1)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


# Known differences from imread, each at most one level (docs/images.md): the gray of a 16-bit
# colour PNG (libpng converts at 16 bits, then strips) and of WebP files.
KNOWN = {("png-16.png", "gray"), ("webp-lossy.webp", "gray"), ("webp-lossless.webp", "gray")}


def files(d):
    bgr = picture(203, 130, 7)
    rgb = bgr[:, :, ::-1].copy()
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    rng = np.random.default_rng(7)
    alpha = rng.integers(0, 256, gray.shape, dtype=np.uint8)
    wide = (bgr.astype(np.uint16) * 257 + rng.integers(0, 257, bgr.shape)).astype(np.uint16)
    out = {}

    def cv(name, img, flags=()):
        out[name] = d / name
        assert cv2.imwrite(str(out[name]), img, list(flags)), name

    def pil(name, img, **kw):
        out[name] = d / name
        img.save(out[name], **kw)

    cv("png-rgb.png", bgr)
    cv("png-gray.png", gray)
    cv("png-rgba.png", np.dstack([bgr, alpha]))
    cv("png-16.png", wide)
    cv("png-gray16.png", cv2.cvtColor(wide, cv2.COLOR_BGR2GRAY))
    pil("png-gray-alpha.png", Image.fromarray(np.dstack([gray, alpha]), "LA"))
    pil("png-palette.png", Image.fromarray(rgb).quantize(64))
    out["png-interlaced.png"] = d / "png-interlaced.png"
    interlaced_png(out["png-interlaced.png"], rgb)
    cv("tiff-rgb.tif", bgr, [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    cv("tiff-lzw.tif", bgr, [cv2.IMWRITE_TIFF_COMPRESSION, 5])
    cv("tiff-deflate.tif", bgr, [cv2.IMWRITE_TIFF_COMPRESSION, 8])
    cv("tiff-16.tif", wide, [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    cv("tiff-gray.tif", gray)
    cv("webp-lossy.webp", bgr, [cv2.IMWRITE_WEBP_QUALITY, 80])
    cv("webp-lossless.webp", bgr, [cv2.IMWRITE_WEBP_QUALITY, 101])
    cv("bmp-rgb.bmp", bgr)
    cv("bmp-gray.bmp", gray)
    cv("ppm-rgb.ppm", bgr)
    cv("pgm-gray.pgm", gray)
    cv("pgm-16.pgm", cv2.cvtColor(wide, cv2.COLOR_BGR2GRAY))
    return out


def ours(binary, path, gray, tmp):
    png = tmp / "ours.png"
    r = subprocess.run([binary, "dev", "decode-rgb", str(path), str(png)] + (["--gray"] if gray else []),
                       capture_output=True, text=True)
    if r.returncode != 0:
        return None, r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"
    img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    return img, ""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default="target/release/clustergnn")
    a = ap.parse_args()
    print(f"OpenCV {cv2.__version__}, Pillow {Image.__version__}")
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, path in files(tmp).items():
            row = [f"{name:20}"]
            for gray in (False, True):
                ref = cv2.imread(str(path), (cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
                                 | cv2.IMREAD_IGNORE_ORIENTATION)
                img, err = ours(a.binary, path, gray, tmp)
                label = "gray" if gray else "rgb"
                if img is None:
                    row.append(f"{label}: refused ({err})")
                    bad += 1
                    continue
                if img.shape != ref.shape:
                    row.append(f"{label}: shape {img.shape} vs {ref.shape}")
                    bad += 1
                    continue
                d = np.abs(img.astype(int) - ref.astype(int))
                known = (name, label) in KNOWN
                bad += int(d.max() > 1) if known else int((d > 0).any())
                row.append(f"{label}: {int((d > 0).sum())} of {d.size} differ (max {int(d.max())})"
                           + (" (known, at most 1 allowed)" if known else ""))
            print(" | ".join(row), flush=True)
        # Formats not decoded here: refused, with what to do.
        for name, head in [("photo.heic", b"\0\0\0\x18ftypheic\0\0\0\0mif1heic"), ("photo.CR2", b"II*\0\x10\0\0\0CR")]:
            p = tmp / name
            p.write_bytes(head + bytes(200))
            _, err = ours(a.binary, p, False, tmp)
            ok = "convert" in err or "develop" in err
            bad += not ok
            print(f"{name:20} refused: {err}")
    print(f"{bad} problems")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
