#!/usr/bin/env python3
"""JPEG conformance and corruption corpora made with the reference tools, and a check of our
decoder against OpenCV's `imread` (libjpeg-turbo) on them, value by value.

    python3 scripts/jpeg_corpus.py make OUT
    python3 scripts/jpeg_corpus.py check --binary target/release/clustergnn FILES_OR_DIRS...
    python3 scripts/jpeg_corpus.py all --binary target/release/clustergnn OUT [--shared ../shared/data]

`make` writes OUT/conformance (libjpeg-turbo's cjpeg in every chroma sampling x {baseline,
optimized Huffman, progressive, arithmetic, arithmetic progressive} x {no restarts, a restart
every MCU row, every 1, 7 and 64 MCUs} x {YCbCr, gray, RGB}; odd sizes down to 1 x 1; jpegtran
scan scripts, complete and incomplete (libjpeg then smooths the blocks); restart
intervals added, and one that changes between scans (DRI); Pillow's files,
CMYK among them; YCCK from libturbojpeg; files without Huffman tables, as Motion-JPEG frames) and OUT/corrupt (seeded cuts and byte flips of some of
those). `check` decodes each file with `clustergnn dev decode-jpegs` (1, 1/2, 1/4, 1/8; colour
and gray) and compares with `cv2.imread` (IMREAD_COLOR / IMREAD_GRAYSCALE and their REDUCED
variants, EXIF orientation ignored):
- decoded by ours: every value must equal OpenCV's (a file OpenCV refuses must be refused);
- refused by ours: fine when OpenCV refuses it too, or when the refusal says "corrupt JPEG
  data" and djpeg warned about the file or failed; any other refusal is "valid input refused".
It prints one line per class and exits 1 on any difference or wrong refusal. `all` is `make`,
then `check` of both corpora (and of every JPEG under --shared): what tests/jpeg_corpus.rs runs.

Needs libjpeg-turbo-progs (cjpeg, jpegtran, djpeg), opencv-python-headless and Pillow.
"""
import argparse
import ctypes
import ctypes.util
import random
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from jpeg_fixtures import picture  # seeded test pictures (BGR) that use every DCT band

SAMPLINGS = {
    "444": "1x1",
    "422": "2x1",
    "420": "2x2",
    "440": "1x2",
    "411": "4x1",
    "410": "4x2",
    "311": "3x1",
    "mixed": "2x2,2x1,1x1",
}
CODINGS = {
    "base": [],
    "opt": ["-optimize"],
    "prog": ["-progressive"],
    "arith": ["-arithmetic"],
    "arithprog": ["-arithmetic", "-progressive"],
}
RESTARTS = {"norst": [], "rrow": ["-restart", "1"], "r1": ["-restart", "1B"], "r7": ["-restart", "7B"],
            "r64": ["-restart", "64B"]}

# jpegtran scan scripts (component ids 0, 1, 2 = Y, Cb, Cr). The incomplete ones leave some
# coefficients unknown or unrefined: libjpeg then smooths the blocks (jdcoefct.c).
SCANS = {
    "spectral": "0,1,2: 0-0, 0, 0; 0: 1-5, 0, 0; 0: 6-63, 0, 0; 1: 1-63, 0, 0; 2: 1-63, 0, 0;",
    "successive": "0,1,2: 0-0, 0, 1; 0: 1-9, 0, 2; 0: 10-63, 0, 1; 1: 1-63, 0, 1; 2: 1-63, 0, 1;"
                  " 0,1,2: 0-0, 1, 0; 0: 1-9, 2, 1; 0: 1-63, 1, 0; 1: 1-63, 1, 0; 2: 1-63, 1, 0;",
    "dc-only": "0,1,2: 0-0, 0, 0;",
    "low-ac": "0,1,2: 0-0, 0, 0; 0: 1-2, 0, 0; 1: 1-2, 0, 0; 2: 1-2, 0, 0;",
    "unrefined": "0,1,2: 0-0, 0, 1; 0: 1-63, 0, 2; 1: 1-63, 0, 1; 2: 1-63, 0, 1; 0: 1-63, 2, 1;",
    "per-component-dc": "0: 0-0, 0, 0; 1: 0-0, 0, 0; 2: 0-0, 0, 0; 0: 1-63, 0, 0; 1: 1-63, 0, 0;"
                        " 2: 1-63, 0, 0;",
}

REDUCED = {
    1: (cv2.IMREAD_COLOR, cv2.IMREAD_GRAYSCALE),
    2: (cv2.IMREAD_REDUCED_COLOR_2, cv2.IMREAD_REDUCED_GRAYSCALE_2),
    4: (cv2.IMREAD_REDUCED_COLOR_4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
    8: (cv2.IMREAD_REDUCED_COLOR_8, cv2.IMREAD_REDUCED_GRAYSCALE_8),
}


def ppm(path, bgr):
    h, w = bgr.shape[:2]
    path.write_bytes(f"P6\n{w} {h}\n255\n".encode() + bgr[:, :, ::-1].tobytes())


def run(cmd):
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def cjpeg(src, out, args):
    run(["cjpeg", *args, "-outfile", str(out), str(src)])


def ycck(out_dir, img, seed):
    """YCCK files (what Photoshop saves for CMYK), from libturbojpeg, which compresses CMYK
    pixels as YCCK; nothing when the library is missing."""
    name = ctypes.util.find_library("turbojpeg") or "libturbojpeg.so.0"
    try:
        tj = ctypes.CDLL(name)
    except OSError:
        print("no libturbojpeg: no YCCK files", file=sys.stderr)
        return
    tj.tjInitCompress.restype = ctypes.c_void_p
    tj.tjCompress2.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                               ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_ulong),
                               ctypes.c_int, ctypes.c_int, ctypes.c_int]
    tj.tjFree.argtypes = [ctypes.c_void_p]
    rng = np.random.default_rng(seed)
    h, w = img.shape[:2]
    k = np.clip(255 - img.max(-1).astype(int) + rng.integers(0, 40, (h, w)), 0, 255).astype(np.uint8)
    cmyk = np.concatenate([255 - img[:, :, ::-1], k[..., None]], -1).copy()
    handle = tj.tjInitCompress()
    # TJPF_CMYK = 11; TJSAMP_444 = 0, TJSAMP_420 = 2, TJSAMP_422 = 1; TJFLAG_PROGRESSIVE = 16384.
    for label, samp, flags in [("444", 0, 0), ("420", 2, 0), ("422-prog", 1, 16384)]:
        buf, size = ctypes.c_void_p(), ctypes.c_ulong(0)
        rc = tj.tjCompress2(handle, cmyk.tobytes(), w, 0, h, 11, ctypes.byref(buf), ctypes.byref(size), samp,
                            90, flags)
        if rc != 0:
            print(f"tjCompress2 failed for YCCK {label}", file=sys.stderr)
            continue
        (out_dir / f"ycck-{label}-{w}x{h}.jpg").write_bytes(ctypes.string_at(buf, size.value))
        tj.tjFree(buf)


def without_dht(jpeg):
    """The file with its Huffman tables removed, as Motion-JPEG frames come: decoders take the
    standard tables (annex K.3), which encoders write by default."""
    out, i = bytearray(jpeg[:2]), 2
    while True:
        marker, length = jpeg[i + 1], int.from_bytes(jpeg[i + 2:i + 4], "big")
        if marker == 0xDA:
            return bytes(out + jpeg[i:])
        if marker != 0xC4:
            out += jpeg[i:i + 2 + length]
        i += 2 + length


def chunks(jpeg):
    """A JPEG's marker segments in order, each scan with its entropy-coded data."""
    out, i = [jpeg[:2]], 2
    while i < len(jpeg):
        marker = jpeg[i + 1]
        if marker == 0xD9:
            out.append(jpeg[i:i + 2])
            break
        end = i + 2 + int.from_bytes(jpeg[i + 2:i + 4], "big")
        if marker == 0xDA:
            while not (jpeg[end] == 0xFF and jpeg[end + 1] not in (0, *range(0xD0, 0xD8))):
                end += 1
        out.append(jpeg[i:end])
        i = end
    return out


def restart_interval_changed(with_rst, without, after=3):
    """One progressive file of two with the same scans (jpegtran of one photo, with and without
    restart markers): the first `after` scans of `with_rst`, then a DRI of 0, then the rest of
    `without` (with the Huffman tables defined before them)."""
    a, b = chunks(with_rst), chunks(without)
    sos_a = [k for k, c in enumerate(a) if c[1] == 0xDA]
    sos_b = [k for k, c in enumerate(b) if c[1] == 0xDA]
    head = a[:sos_a[after - 1] + 1]
    tables = [c for c in b[:sos_b[after - 1]] if c[1] == 0xC4]
    return b"".join(head + [b"\xff\xdd\x00\x04\x00\x00"] + tables + b[sos_b[after - 1] + 1:])


def make(out, seed=49):
    from PIL import Image

    conf, bad = out / "conformance", out / "corrupt"
    conf.mkdir(parents=True, exist_ok=True)
    bad.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        img = picture(61, 45, 0)
        src = tmp / "main.ppm"
        ppm(src, img)
        # The full matrix at 61 x 45 (partial MCUs on both sides).
        for s, samp in SAMPLINGS.items():
            for c, cargs in CODINGS.items():
                for r, rargs in RESTARTS.items():
                    cjpeg(src, conf / f"ycc-{s}-{c}-{r}.jpg", ["-quality", "85", "-sample", samp, *cargs, *rargs])
        for c, cargs in CODINGS.items():
            for r, rargs in RESTARTS.items():
                cjpeg(src, conf / f"gray-{c}-{r}.jpg", ["-quality", "85", "-grayscale", *cargs, *rargs])
                for s in ["444", "420"]:
                    cjpeg(src, conf / f"rgb-{s}-{c}-{r}.jpg", ["-rgb", "-sample", SAMPLINGS[s], *cargs, *rargs])
        # Odd sizes, down to one pixel, and the ends of the quality range.
        for k, (w, h) in enumerate([(1, 1), (7, 5), (17, 9), (203, 130)]):
            p = tmp / f"s{k}.ppm"
            ppm(p, picture(w, h, 10 + k))
            for s, samp in SAMPLINGS.items():
                for c in ["base", "prog", "arithprog"]:
                    cjpeg(p, conf / f"size{w}x{h}-{s}-{c}.jpg", ["-sample", samp, *CODINGS[c]])
        for q in [1, 5, 50, 100]:
            for c in ["base", "prog", "arith"]:
                cjpeg(src, conf / f"q{q}-420-{c}.jpg", ["-quality", str(q), *CODINGS[c]])
        # jpegtran: scan scripts (complete and incomplete progressions), restart intervals added
        # to files that had none, and a restart interval that changes between scans.
        base = conf / "ycc-420-base-norst.jpg"
        big = tmp / "big.ppm"
        ppm(big, picture(203, 130, 3))
        big_base = tmp / "big.jpg"
        cjpeg(big, big_base, ["-sample", "2x2"])
        for name, script in SCANS.items():
            sf = tmp / f"{name}.txt"
            sf.write_text(script)
            for src_jpg, size in [(base, "61x45"), (big_base, "203x130")]:
                run(["jpegtran", "-scans", str(sf), "-outfile", str(conf / f"scans-{name}-{size}.jpg"), str(src_jpg)])
                run(["jpegtran", "-arithmetic", "-scans", str(sf), "-outfile",
                     str(conf / f"scans-{name}-arith-{size}.jpg"), str(src_jpg)])
        prog = tmp / "prog.jpg"
        run(["jpegtran", "-progressive", "-outfile", str(prog), str(big_base)])
        prog_rst = tmp / "prog-rst.jpg"
        run(["jpegtran", "-progressive", "-restart", "2B", "-outfile", str(prog_rst), str(big_base)])
        (conf / "jpegtran-prog-dri-changes.jpg").write_bytes(
            restart_interval_changed(prog_rst.read_bytes(), prog.read_bytes()))
        for r in ["1", "3B", "10B"]:
            run(["jpegtran", "-progressive", "-restart", r, "-outfile", str(conf / f"jpegtran-prog-rst{r}.jpg"),
                 str(big_base)])
            run(["jpegtran", "-restart", r, "-outfile", str(conf / f"jpegtran-rst{r}.jpg"), str(big_base)])
        # Pillow (libjpeg-turbo inside): colour in its three subsamplings, gray, progressive,
        # CMYK (Adobe marker, inverted); libturbojpeg: YCCK.
        rgb = Image.fromarray(picture(203, 130, 4)[:, :, ::-1].copy())
        for sub in [0, 1, 2]:
            rgb.save(conf / f"pil-sub{sub}.jpg", quality=90, subsampling=sub)
            rgb.save(conf / f"pil-sub{sub}-prog.jpg", quality=90, subsampling=sub, progressive=True, optimize=True)
        rgb.convert("L").save(conf / "pil-gray.jpg", quality=80)
        cmyk = rgb.convert("CMYK")
        for sub in [0, 2]:
            cmyk.save(conf / f"pil-cmyk-sub{sub}.jpg", quality=90, subsampling=sub)
        cmyk.save(conf / "pil-cmyk-prog.jpg", quality=90, progressive=True)
        for name in ["ycc-420-base-norst", "ycc-422-base-r7", "gray-base-rrow", "rgb-444-base-norst"]:
            (conf / f"nodht-{name}.jpg").write_bytes(without_dht((conf / f"{name}.jpg").read_bytes()))
        ycck(conf, picture(61, 45, 5), 5)
        ycck(conf, picture(203, 130, 6), 6)
    # The corrupt corpus: seeded cuts and byte flips of files of each kind of coding.
    rng = random.Random(seed)
    bases = ["ycc-420-base-r7.jpg", "ycc-422-prog-norst.jpg", "ycc-420-arith-r1.jpg", "ycc-444-arithprog-norst.jpg",
             "gray-opt-rrow.jpg", "pil-cmyk-sub2.jpg", "scans-unrefined-203x130.jpg", "jpegtran-prog-rst3B.jpg"]
    for b in bases:
        data = (conf / b).read_bytes()
        stem = Path(b).stem
        for k in range(12):
            cut = 2 + (len(data) - 2) * (k + 1) // 13
            (bad / f"{stem}-cut{cut}.jpg").write_bytes(data[:cut])
            (bad / f"{stem}-cut{cut}-eoi.jpg").write_bytes(data[:cut] + b"\xff\xd9")
        for k in range(30):
            at = rng.randrange(2, len(data))
            flipped = bytearray(data)
            flipped[at] ^= rng.randrange(1, 256)
            (bad / f"{stem}-flip{k}-at{at}.jpg").write_bytes(bytes(flipped))
        for k in range(4):
            at = rng.randrange(len(data) // 2, len(data) - 2)
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 5)))
            (bad / f"{stem}-junk{k}-at{at}.jpg").write_bytes(data[:at] + junk + data[at:])
    n_conf, n_bad = len(list(conf.glob("*.jpg"))), len(list(bad.glob("*.jpg")))
    print(f"made {n_conf} conformance files in {conf} and {n_bad} corrupt ones in {bad}")


def jpegs(paths):
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(q for q in p.rglob("*") if q.suffix.lower() in (".jpg", ".jpeg"))
        else:
            files.append(p)
    return files


def djpeg_warns(path):
    """Whether djpeg fails on the file or warns about it (exit status 2)."""
    r = subprocess.run(["djpeg", "-outfile", "/dev/null", str(path)], capture_output=True)
    return r.returncode != 0 or b"arning" in r.stderr or b"orrupt" in r.stderr or b"remature" in r.stderr


def check(paths, binary, label, require_decoded=False):
    """Compares our decodes of `paths` with OpenCV's; returns the counts and the failures."""
    files = jpegs(paths)
    counts, failures = Counter(), []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for start in range(0, len(files), 200):
            chunk = files[start:start + 200]
            r = subprocess.run([binary, "dev", "decode-jpegs", "--out", str(tmp), *map(str, chunk)],
                               capture_output=True, text=True)
            if r.returncode != 0:
                failures.append(f"decode-jpegs failed (a panic?) on {chunk[0]}..: {r.stderr[-2000:]}")
                return counts, failures
            index = [line.split("\t") for line in (tmp / "index.tsv").read_text().splitlines()]
            for i, name, status, w, h, note in index:
                f, ours_ok = Path(name), status == "ok"
                counts["files"] += 1
                refs = {}
                for d, (colour, gray) in REDUCED.items():
                    flag = cv2.IMREAD_IGNORE_ORIENTATION
                    c = cv2.imread(str(f), colour | flag)
                    refs[f"rgb{d}"] = None if c is None else c[:, :, ::-1]
                    refs[f"gray{d}"] = cv2.imread(str(f), gray | flag)
                cv_ok = refs["rgb1"] is not None
                if ours_ok and not cv_ok:
                    failures.append(f"{f}: decoded, but OpenCV refuses it")
                    counts["decoded what OpenCV refuses"] += 1
                elif ours_ok:
                    counts["decoded"] += 1
                    counts["decoded with warnings"] += bool(note)
                    for key, ref in refs.items():
                        path = tmp / f"{i}.{key}"
                        if ref is None or not path.exists():
                            failures.append(f"{f}: {key} decoded by one side only")
                            continue
                        ours = np.fromfile(path, np.uint8)
                        if ours.size != ref.size:
                            failures.append(f"{f}: {key} has {ours.size} values, OpenCV's {ref.size}")
                            continue
                        differ = int((ours != ref.reshape(-1)).sum())
                        counts["values compared"] += ours.size
                        counts["values differing"] += differ
                        if differ:
                            worst = int(np.abs(ours.astype(int) - ref.reshape(-1).astype(int)).max())
                            failures.append(f"{f}: {key}: {differ} of {ours.size} values differ (by up to {worst})")
                elif not cv_ok:
                    counts["refused, as OpenCV does"] += 1
                elif note.startswith("corrupt JPEG data") and djpeg_warns(f) and not require_decoded:
                    counts["refused as corrupt, where libjpeg warned"] += 1
                else:
                    counts["valid input refused"] += 1
                    failures.append(f"{f}: refused ({note}), but OpenCV decodes it"
                                    f"{'' if djpeg_warns(f) else ' and djpeg does not warn'}")
                for key in refs:
                    (tmp / f"{i}.{key}").unlink(missing_ok=True)
    print(f"{label}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    for line in failures[:40]:
        print("  FAIL", line)
    if len(failures) > 40:
        print(f"  ... and {len(failures) - 40} more")
    return counts, failures


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("out", type=Path)
    m.add_argument("--seed", type=int, default=49, help="of the corrupt corpus's flips and junk")
    c = sub.add_parser("check")
    c.add_argument("--binary", required=True)
    c.add_argument("paths", nargs="+")
    a = sub.add_parser("all")
    a.add_argument("--binary", required=True)
    a.add_argument("out", type=Path)
    a.add_argument("--shared", type=Path)
    a.add_argument("--seed", type=int, default=49, help="of the corrupt corpus's flips and junk")
    args = ap.parse_args()
    print(f"OpenCV {cv2.__version__}", flush=True)
    if args.cmd == "make":
        make(args.out, args.seed)
        return
    if args.cmd == "check":
        _, failures = check(args.paths, args.binary, "files")
        sys.exit(1 if failures else 0)
    make(args.out, args.seed)
    failures = []
    failures += check([args.out / "conformance"], args.binary, "conformance", require_decoded=True)[1]
    failures += check([args.out / "corrupt"], args.binary, "corrupt")[1]
    if args.shared is not None and args.shared.is_dir():
        failures += check([args.shared], args.binary, f"every JPEG under {args.shared}", require_decoded=True)[1]
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
