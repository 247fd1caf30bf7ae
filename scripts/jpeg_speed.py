#!/usr/bin/env python3
"""JPEG decoding speed: ours (one thread and two) against libjpeg-turbo (djpeg, and OpenCV's
imread in this process) on the same files, in alternating rounds, per coding.

    python3 scripts/jpeg_speed.py --binary target/release/clustergnn [--photo P.jpg] [--rounds 5]

The files: one photo (default: the largest under ../shared/data/train-images) resized to
4000 x 3000, written by cjpeg at quality 92 (4:2:0) as baseline, optimized, progressive,
arithmetic, arithmetic progressive, and baseline with a restart marker every MCU row.
Ours: `clustergnn dev decode-jpegs --time 3` (from memory, full size, RGB). djpeg: wall time
of `djpeg -outfile /dev/null` less that of a 1 x 1 file (the process start). cv2: imread in
this process (file read, decode, BGR). Each figure is a median over the rounds; the machine
is noisy, so the rounds alternate.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

from jpeg_corpus import CODINGS as CORPUS_CODINGS  # cjpeg's flags per coding

CODINGS = {
    "baseline": CORPUS_CODINGS["base"],
    "optimized": CORPUS_CODINGS["opt"],
    "progressive": CORPUS_CODINGS["prog"],
    "arithmetic": CORPUS_CODINGS["arith"],
    "arith-progressive": CORPUS_CODINGS["arithprog"],
    "restart-every-row": ["-restart", "1"],
}


def ours(binary, path, threads):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    r = subprocess.run([binary, "dev", "decode-jpegs", "--time", "3", str(path)], capture_output=True,
                       text=True, env=env, check=True)
    return json.loads(r.stdout.splitlines()[-1])["ms"]


def wall(cmd, repeats=3):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def cv2_ms(path, repeats=3):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        img = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        times.append((time.perf_counter() - t) * 1e3)
        assert img is not None
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("--photo", type=Path)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", type=Path, help="JSON of the medians")
    ap.add_argument("--old", help="another build of clustergnn (with `dev decode-jpegs --time`), timed at 1 thread "
                                  "alternating with ours (the files it does not decode are skipped)")
    a = ap.parse_args()
    photo = a.photo or max(Path("../shared/data/train-images").rglob("*.jpg"), key=lambda p: p.stat().st_size)
    img = cv2.imread(str(photo), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    img = cv2.resize(img, (4000, 3000), interpolation=cv2.INTER_CUBIC)
    cv2.setNumThreads(1)
    print(f"OpenCV {cv2.__version__}; {photo} resized to 4000 x 3000; {os.cpu_count()} CPUs", flush=True)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ppm = tmp / "photo.ppm"
        cv2.imwrite(str(ppm), img)
        tiny = tmp / "tiny.jpg"
        cv2.imwrite(str(tiny), img[:1, :1])
        files = {}
        for name, args in CODINGS.items():
            files[name] = tmp / f"{name}.jpg"
            subprocess.run(["cjpeg", "-quality", "92", *args, "-outfile", str(files[name]), str(ppm)], check=True)
        samples = {name: {"ours-1t": [], "ours-2t": [], "djpeg": [], "cv2": [], "old-1t": []} for name in files}
        for r in range(a.rounds):
            start = wall(["djpeg", "-outfile", "/dev/null", str(tiny)])
            for name, path in files.items():
                s = samples[name]
                s["ours-1t"].append(ours(a.binary, path, 1))
                if a.old:
                    try:
                        s["old-1t"].append(ours(a.old, path, 1))
                    except subprocess.CalledProcessError:
                        pass
                s["djpeg"].append(wall(["djpeg", "-outfile", "/dev/null", str(path)]) - start)
                s["ours-2t"].append(ours(a.binary, path, 2))
                s["cv2"].append(cv2_ms(path))
            print(f"round {r + 1} of {a.rounds}", file=sys.stderr, flush=True)
        print(f"{'coding':20} {'ours 1t':>8} {'ours 2t':>8} {'djpeg':>8} {'cv2':>8} {'1t/djpeg':>9} {'1t/cv2':>7}"
              f" {'old 1t':>8} {'1t/old':>7}  (ms)")
        for name in files:
            m = {k: statistics.median(v) for k, v in samples[name].items() if v}
            rows[name] = m
            old = f" {m['old-1t']:8.1f} {m['ours-1t'] / m['old-1t']:7.2f}" if "old-1t" in m else ""
            print(f"{name:20} {m['ours-1t']:8.1f} {m['ours-2t']:8.1f} {m['djpeg']:8.1f} {m['cv2']:8.1f} "
                  f"{m['ours-1t'] / m['djpeg']:9.2f} {m['ours-1t'] / m['cv2']:7.2f}{old}")
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
