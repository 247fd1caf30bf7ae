#!/usr/bin/env python3
"""The reliability probe: hundreds of hostile inputs against the release binary, classified as a
user would see them, and the table of the classes.

    python3 scripts/hostile_probe.py [--binary target/release/clustergnn] [--timeout 20]

Every case is a command that must fail (bad options, bad or hostile files). Classes:
  clear error   exit 1 or 2 with a message on stderr (`error:` or clap's usage text)
  panic         exit 101 or `panicked` on stderr
  crash         killed by a signal (OOM, abort)
  hang          still running after --timeout seconds
  wrong success exit 0 although the input is bad
  data loss     a file that must survive (an input, a file of the user's) was changed
Then the queries of a procedural localization scene, each of which must be localized within
2 degrees and 0.1 units of its true pose or not at all (a photo of another place, a 16 x 12
thumbnail, a camera of another aspect ratio):
  made-up pose  a pose line for a query that has no true pose, or one off it
Beside them, valid files of every kind users have (JPEGs progressive, arithmetic-coded, with
restart markers, CMYK, gray, 4:1:1, without Huffman tables; 16-bit PNG, TIFF, WebP, BMP), each
of which `extract --features sift` must read:
  valid input refused   such a file refused (or the run crashed)
Data-loss cases are also checked by tests/hostile.rs, tests/collection.rs and tests/train.rs.
Everything runs in a temporary folder; nothing outside it is written.
"""
import argparse
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path


def png(path, w, h, seed=0):
    """A small grayscale PNG of a deterministic pattern."""
    rows = b"".join(b"\0" + bytes(((x * 7 + y * 13 + seed) * 31) % 256 for x in range(w)) for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def look_at(centre, target):
    """World-to-camera (R, t) of a camera at `centre` looking at `target` (y down), as the Rust
    tests build theirs."""
    import numpy as np
    z = np.subtract(target, centre, dtype=float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ np.asarray(centre, float)


def quaternion(R):
    import numpy as np
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])


def read_keypoints(path):
    """The keypoints of a feature file of `extract` (safetensors)."""
    import numpy as np
    b = path.read_bytes()
    n = struct.unpack("<Q", b[:8])[0]
    t = json.loads(b[8:8 + n])["keypoints"]
    lo, hi = t["data_offsets"]
    return np.frombuffer(b[8 + n + lo:8 + n + hi], np.float32).reshape(t["shape"])


def localization_scene(binary, tmp):
    """A textured plane seen by 5 reference cameras, its COLMAP text model (every reference
    keypoint a 3-D point on the plane), and query views with their true poses. Returns
    (folder, {query name: (R, t) or None}) or None without OpenCV."""
    try:
        import cv2
        import numpy as np
    except ImportError:
        return None
    d = tmp / "loc"
    (d / "refs").mkdir(parents=True)
    (d / "queries").mkdir()
    (d / "model").mkdir()
    W, H, F = 480, 360, 400.0
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    A = np.array([[1 / 200, 0, -2], [0, 1 / 200, -2], [0, 0, 1]])  # texture pixel -> plane
    to_cv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])  # COLMAP pixel -> OpenCV's

    def texture(seed):
        rng = np.random.default_rng(seed)
        t = cv2.GaussianBlur(rng.normal(0, 1, (800, 800)), (0, 0), 3)
        return np.clip(128 + 60 * t / t.std(), 0, 255).astype(np.uint8)

    def plane_h(R, t):
        return K @ np.stack([R[:, 0], R[:, 1], t], 1)

    def render(tex, pose, path, size=(W, H)):
        cv2.imwrite(str(path), cv2.warpPerspective(tex, to_cv @ plane_h(*pose) @ A, size))

    scene, other = texture(1), texture(2)
    refs = [look_at([1.5 * np.cos(a), 1.5 * np.sin(a), -4.0], [0, 0, 0])
            for a in np.arange(5) * 1.25]
    images, points = [], []
    for k, pose in enumerate(refs):
        name = f"ref{k}.png"
        render(scene, pose, d / "refs" / name)
        feats = d / f"ref{k}.safetensors"
        subprocess.run([binary, "extract", str(d / "refs" / name), "--features", "sift",
                        "--max-keypoints", "1500", "--out", str(feats)], check=True,
                       capture_output=True)
        kp = read_keypoints(feats).astype(float) + 0.5  # COLMAP's pixels
        plane = np.linalg.inv(plane_h(*pose)) @ np.vstack([kp.T, np.ones(len(kp))])
        plane = (plane[:2] / plane[2]).T
        line = []
        for i, (x, y) in enumerate(kp):
            points.append(f"{len(points) + 1} {float(plane[i, 0])!r} {float(plane[i, 1])!r} 0 "
                          f"128 128 128 0 {k + 1} {i}")
            line.append(f"{float(x)!r} {float(y)!r} {len(points)}")
        qt = " ".join(repr(float(v)) for v in [*quaternion(pose[0]), *pose[1]])
        images.append(f"{k + 1} {qt} 1 {name}\n" + " ".join(line))
    (d / "model" / "cameras.txt").write_text(f"1 PINHOLE {W} {H} {F} {F} {W / 2} {H / 2}\n")
    (d / "model" / "images.txt").write_text("\n".join(images) + "\n")
    (d / "model" / "points3D.txt").write_text("\n".join(points) + "\n")
    true_pose = look_at([0.7, -0.5, -3.7], [0.1, 0.1, 0])
    render(scene, true_pose, d / "queries" / "true.png")
    render(other, true_pose, d / "queries" / "other-place.png")
    cv2.imwrite(str(d / "queries" / "thumb.png"),
                cv2.resize(cv2.imread(str(d / "queries" / "true.png")), (16, 12),
                           interpolation=cv2.INTER_AREA))
    for n in ["scaled-camera.png", "square-camera.png"]:
        shutil.copy(d / "queries" / "true.png", d / "queries" / n)
    cams = {"true.png": f"PINHOLE {W} {H} {F} {F} {W / 2} {H / 2}",
            "other-place.png": f"PINHOLE {W} {H} {F} {F} {W / 2} {H / 2}",
            "scaled-camera.png": f"PINHOLE {W // 2} {H // 2} {F / 2} {F / 2} {W / 4} {H / 4}",
            "square-camera.png": f"PINHOLE {W} {W} {F} {F} {W / 2} {W / 2}"}
    (d / "queries.txt").write_text("".join(f"queries/{n}\n" for n in
                                           ["true.png", "other-place.png", "thumb.png",
                                            "scaled-camera.png", "square-camera.png"]))
    (d / "cameras.txt").write_text("".join(f"queries/{n} {c}\n" for n, c in cams.items()))
    (d / "pairs.txt").write_text("".join(f"queries/{q} ref{k}.png\n" for q in
                                         ["true.png", "other-place.png", "thumb.png",
                                          "scaled-camera.png", "square-camera.png"]
                                         for k in range(5)))
    truth = {"queries/true.png": true_pose, "queries/scaled-camera.png": true_pose,
             "queries/other-place.png": None, "queries/thumb.png": None,
             "queries/square-camera.png": None}
    return d, truth


def localize_argv(d, out, *extra):
    return ["localize", "--model", str(d / "model"), "--images", str(d / "refs"),
            "--queries", str(d / "queries.txt"), "--query-cameras", str(d / "cameras.txt"),
            "--pairs", str(d / "pairs.txt"), "--features", "sift", "--matcher", "nn",
            "--max-keypoints", "1500", "--out", str(out), *extra]


def made_up_poses(binary, d, truth, timeout):
    """Localizes the scene's queries; a pose line for a query that has no true pose, or one
    off its true pose (2 degrees, 0.1 units), is a made-up pose; a true query without a line
    is lost. Returns (counts, bad cases)."""
    import numpy as np
    out = d / "results.txt"
    r = subprocess.run([binary] + localize_argv(d, out), capture_output=True, timeout=timeout)
    counts = {"made-up pose": 0, "not localized, rightly": 0, "localized, rightly": 0,
              "true query lost": 0}
    bad = []
    if r.returncode != 0:
        bad.append(("localize failed", r.stderr.decode(errors="replace").strip()[-200:]))
        return counts, bad
    got = {}
    for line in out.read_text().splitlines():
        f = line.split()
        w, x, y, z = map(float, f[1:5])
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        got[f[0]] = (R, np.array(list(map(float, f[5:8]))))
    for name, true in truth.items():
        if name not in got:
            kind = "true query lost" if true is not None else "not localized, rightly"
        elif true is None:
            kind = "made-up pose"
        else:
            (R, t), (Rt, tt) = got[name], true
            deg = np.degrees(np.arccos(np.clip((np.trace(R @ Rt.T) - 1) / 2, -1, 1)))
            off = np.linalg.norm(R.T @ t - Rt.T @ tt)
            kind = "localized, rightly" if deg < 2 and off < 0.1 else "made-up pose"
        counts[kind] += 1
        if kind in ("made-up pose", "true query lost"):
            bad.append((kind, name))
    return counts, bad


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default="target/release/clustergnn")
    ap.add_argument("--timeout", type=float, default=20.0)
    a = ap.parse_args()
    binary = str(Path(a.binary).resolve())
    tmp = Path(tempfile.mkdtemp(prefix="cgnn-probe-"))
    good0, good1 = tmp / "a.png", tmp / "b.png"
    png(good0, 160, 120, 1)
    png(good1, 160, 120, 2)
    bad = {}
    bad["empty"] = tmp / "empty.png"
    bad["empty"].write_bytes(b"")
    bad["random"] = tmp / "random.png"
    bad["random"].write_bytes(os.urandom(5000))
    bad["truncated-png"] = tmp / "trunc.png"
    bad["truncated-png"].write_bytes(good0.read_bytes()[:60])
    bad["huge-header"] = tmp / "huge.ppm"
    bad["huge-header"].write_bytes(b"P6\n12000 9000\n255\n" + b"\0" * 100)
    bad["zero-size"] = tmp / "zero.ppm"
    bad["zero-size"].write_bytes(b"P6\n0 0\n255\n")
    bad["folder"] = tmp / "dir.png"
    bad["folder"].mkdir()
    bad["missing"] = tmp / "missing.png"
    if hasattr(os, "mkfifo"):
        bad["fifo"] = tmp / "fifo.png"
        os.mkfifo(bad["fifo"])
    # Weights files.
    weights = {}
    weights["random"] = tmp / "w-random.safetensors"
    weights["random"].write_bytes(os.urandom(3000))
    header = json.dumps({"__metadata__": {"config": "{not json"}, "t": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}).encode()
    weights["bad-config"] = tmp / "w-config.safetensors"
    weights["bad-config"].write_bytes(struct.pack("<Q", len(header)) + header + b"\0\0\0\0")
    header = json.dumps({"t": {"dtype": "F32", "shape": [1000000], "data_offsets": [0, 4000000]}}).encode()
    weights["short-data"] = tmp / "w-short.safetensors"
    weights["short-data"].write_bytes(struct.pack("<Q", len(header)) + header + b"\0" * 16)
    weights["huge-header"] = tmp / "w-huge.safetensors"
    weights["huge-header"].write_bytes(struct.pack("<Q", 1 << 60) + b"{}")
    # Pairs files.
    pairs = {}
    h = "1 0 5 0 1 0 0 0 1"
    for name, text in {
        "fields": "a.png b.png 1 2 3\n",
        "nan": "a.png b.png nan 0 0 0 1 0 0 0 1\n",
        "singular": "a.png b.png 0 0 0 0 0 0 0 0 0\n",
        "missing-image": f"a.png nope.png {h}\n",
        "empty": "",
        "mixed": f"a.png b.png {h}\n" + "a.png b.png " + " ".join(["1"] * 36) + "\n",
        "pose-bad-k": "a.png b.png 0 0 " + "0 0 0 0 0 0 0 0 0 " * 2 + "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n",
        "pose-bad-r": "a.png b.png 0 0 " + "500 0 80 0 500 60 0 0 1 " * 2 + "2 0 0 0 0 2 0 0 0 0 2 0 0 0 0 1\n",
        "binary": None,
    }.items():
        p = tmp / f"pairs-{name}.txt"
        if text is None:
            p.write_bytes(os.urandom(2000))
        else:
            p.write_text(text)
        pairs[name] = p

    cases = []
    I0, I1 = str(good0), str(good1)
    # Images in every command that reads one.
    for k, p in bad.items():
        cases.append((f"match image0 {k}", ["match", str(p), I1]))
        cases.append((f"match image1 {k}", ["match", I0, str(p)]))
        cases.append((f"match disk {k}", ["match", str(p), I1, "--features", "disk"]))
        cases.append((f"extract {k}", ["extract", str(p), "--out", str(tmp / "f.safetensors")]))
    # Option values.
    bad_numbers = ["nan", "NaN", "inf", "-1", "abc", "", "1e400", "-0.5", "99999999999999999999"]
    for opt in ["--threshold", "--ratio", "--max-keypoints", "--resize", "--contrast-threshold", "--cluster-from", "--key-clusters", "--kmeans-iterations", "--rotations"]:
        for v in bad_numbers + (["2", "1.5"] if opt in ("--threshold", "--ratio", "--contrast-threshold") else ["0"] if opt in ("--max-keypoints", "--key-clusters", "--kmeans-iterations") else ["0", "37"] if opt == "--rotations" else []):
            extra = ["--matcher", "nn"] if opt == "--ratio" else []
            if opt in ("--cluster-from", "--key-clusters", "--kmeans-iterations"):
                extra = ["--features", "disk", "--matcher", "lightglue-disk", "--clusters", "kmeans"]
            cases.append((f"match {opt} {v!r}", ["match", I0, I1, opt, v] + extra))
            cases.append((f"eval {opt} {v!r}", ["eval", "--dataset", str(tmp / "pairs-nan.txt"), "--out", str(tmp / "ev-opt"), opt, v] + extra))
            cases.append((f"match-pairs {opt} {v!r}", ["match-pairs", "--images", str(tmp), "--exhaustive", "--out", str(tmp / "mp-opt"), opt, v] + extra))
    for opt, vals in {
        "--cluster-counts": ["0", "", "a,b", "16,0", "-4"],
        "--cluster-blocks": ["all", ""],
        "--clusters": ["random", ""],
        "--features": ["orb", "", "SIFT"],
        "--matcher": ["nope", "", "/nonexistent/w.safetensors"] + [str(w) for w in weights.values()],
    }.items():
        for v in vals:
            extra = ["--features", "disk", "--matcher", "lightglue-disk", "--clusters", "kmeans"] if opt in ("--cluster-counts", "--cluster-blocks") else []
            if opt == "--clusters":
                extra = ["--features", "disk", "--matcher", "lightglue-disk"]
            cases.append((f"match {opt} {v!r}", ["match", I0, I1, opt, v] + extra))
    # A collection describes one keypoint set again at each turn: quarter turns only.
    cases.append(("match-pairs --rotations 8 (quarter turns only)", ["match-pairs", "--images", str(tmp), "--exhaustive", "--out", str(tmp / "mp-rot"), "--rotations", "8"]))
    cases.append(("match nn with threshold", ["match", I0, I1, "--matcher", "nn", "--threshold", "0.2"]))
    cases.append(("match sift model on disk", ["match", I0, I1, "--matcher", "clustergnn-sift", "--features", "disk"]))
    cases.append(("match disk model on sift", ["match", I0, I1, "--matcher", "clustergnn-disk"]))
    cases.append(("match ratio with a model", ["match", I0, I1, "--ratio", "0.8"]))
    cases.append(("match root-sift with disk", ["match", I0, I1, "--features", "disk", "--root-sift"]))
    cases.append(("match --out missing folder", ["match", I0, I1, "--out", str(tmp / "no/such/m.json")]))
    cases.append(("match --out is a folder", ["match", I0, I1, "--out", str(tmp)]))
    cases.append(("match --viz missing folder", ["match", I0, I1, "--viz", str(tmp / "no/such/m.png")]))
    # Pairs files.
    for k, p in pairs.items():
        cases.append((f"eval pairs {k}", ["eval", "--dataset", str(p), "--out", str(tmp / f"ev-{k}"), "--matcher", "nn"]))
        cases.append((f"score pairs {k}", ["score", "--dataset", str(p), "--results", str(tmp / f"sc-{k}")]))
    cases.append(("eval missing pairs", ["eval", "--dataset", str(tmp / "none.txt"), "--out", str(tmp / "ev")]))
    # Collections.
    coll = tmp / "coll"
    coll.mkdir()
    png(coll / "a.png", 120, 90, 3)
    png(coll / "b.png", 120, 90, 4)
    (tmp / "self.txt").write_text("a.png a.png\n")
    (tmp / "unknown.txt").write_text("a.png zz.png\n")
    (tmp / "onecol.txt").write_text("a.png\n")
    for spec in [["--pairs", str(tmp / "self.txt")], ["--pairs", str(tmp / "unknown.txt")], ["--pairs", str(tmp / "onecol.txt")], ["--pairs", str(tmp / "none.txt")], []]:
        cases.append((f"match-pairs {spec[-1:] or 'no spec'}", ["match-pairs", "--images", str(coll), "--out", str(tmp / "mp"), "--matcher", "nn"] + spec))
    for v in ["0/0", "3/2", "-1/2", "a/b", "1", ""]:
        cases.append((f"match-pairs --shard {v!r}", ["match-pairs", "--images", str(coll), "--out", str(tmp / "mp"), "--exhaustive", "--shard", v]))
    cases.append(("match-pairs empty folder", ["match-pairs", "--images", str(tmp / "dir.png"), "--out", str(tmp / "mp2"), "--exhaustive"]))
    # Work already on disk (made here by commands that must succeed), then hostile reuses of it.
    def setup(argv):
        subprocess.run([binary] + argv, check=True, capture_output=True, cwd=tmp)
    setup(["prepare", "--images", str(coll), "--out", str(tmp / "pcache"), "--pairs-per-image", "1", "--size", "64x48", "--max-keypoints", "64"])
    for opt, v in [("--seed", "5"), ("--max-keypoints", "65"), ("--size", "80x48"), ("--pairs-per-image", "2"), ("--perspective", "0.2")]:
        argv = ["prepare", "--images", str(coll), "--out", str(tmp / "pcache"), "--pairs-per-image", "1", "--size", "64x48", "--max-keypoints", "64"]
        i = argv.index(opt) if opt in argv else None
        if i is None:
            argv += [opt, v]
        else:
            argv[i + 1] = v
        cases.append((f"prepare resumes a cache of another recipe ({opt} {v})", argv))
    cases.append(("prepare into a folder of other files", ["prepare", "--images", str(coll), "--out", str(coll)]))
    setup(["match-pairs", "--images", str(coll), "--exhaustive", "--matcher", "nn", "--out", str(tmp / "mpok")])
    good_match = next((tmp / "mpok" / "matches").glob("*__*.json"))
    pm = json.loads(good_match.read_text())
    for tag, edit in [
        ("a keypoint matched twice", lambda m: {**m, "matches": [[0, 0], [0, 1]], "scores": [0.5, 0.5]}),
        ("more scores than matches", lambda m: {**m, "scores": m["scores"] + [0.1]}),
        ("an index of 2^32", lambda m: {**m, "matches": [[2**32, 0]], "scores": [0.5]}),
        ("a NaN score", lambda m: {**m, "matches": [[0, 0]], "scores": [float("nan")]}),
    ]:
        d = tmp / ("mpbad-" + tag.replace(" ", "-").replace("^", ""))
        shutil.copytree(tmp / "mpok", d)
        (d / "matches" / good_match.name).write_text(json.dumps(edit(pm)))
        cases.append((f"export-colmap match file with {tag}", ["export-colmap", "--images", str(coll), "--matches", str(d), "--database", str(tmp / f"db-{d.name}.sqlite")]))
    # Results that outlive their inputs: an image replaced after matching (photos with texture,
    # so that their features differ).
    fixtures = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "jpeg"
    stale_coll = tmp / "coll-stale"
    stale_coll.mkdir()
    shutil.copy(fixtures / "420.jpg", stale_coll / "a.jpg")
    shutil.copy(fixtures / "444.jpg", stale_coll / "b.jpg")
    setup(["match-pairs", "--images", str(stale_coll), "--exhaustive", "--matcher", "nn", "--out", str(tmp / "mpstale")])
    shutil.copy(fixtures / "422.jpg", stale_coll / "b.jpg")
    cases.append(("export-colmap matches of an image replaced since", ["export-colmap", "--images", str(stale_coll), "--matches", str(tmp / "mpstale"), "--database", str(tmp / "db-stale.sqlite")]))
    cases.append(("export-colmap no matches folder", ["export-colmap", "--images", str(coll), "--matches", str(tmp / "nomatch"), "--database", str(tmp / "db.sqlite")]))
    # Training commands.
    for opt, vals in {
        "--lr": ["nan", "-1", "inf", "2"],
        "--lr-decay": ["0", "nan", "2"],
        "--batch": ["0", "-1", "100000"],
        "--checkpoint-seconds": ["nan", "-1"],
        "--steps": ["-1", "abc"],
    }.items():
        for v in vals:
            cases.append((f"train {opt} {v!r}", ["train", "--config", "clustergnn-small", "--cache", str(tmp), "--out", str(tmp / "run"), opt, v]))
            cases.append((f"distill {opt} {v!r}", ["distill", "--cache", str(tmp), "--out", str(tmp / "drun"), opt, v]))
    for c in ["nope", str(tmp / "a.png"), str(pairs["binary"])]:
        cases.append((f"train --config {Path(c).name}", ["train", "--config", c, "--cache", str(tmp), "--out", str(tmp / "run")]))
    for size in ["0x0", "100000x100000", "640", "axb", "15x15", ""]:
        cases.append((f"prepare --size {size!r}", ["prepare", "--images", str(coll), "--out", str(tmp / "cache"), "--size", size]))
    for opt, v in [("--perspective", "0.7"), ("--perspective", "nan"), ("--max-rotation", "400"), ("--pairs-per-image", "0"), ("--features", "orb"), ("--shard", "2/2")]:
        cases.append((f"prepare {opt} {v}", ["prepare", "--images", str(coll), "--out", str(tmp / "cache"), opt, v]))
    cases.append(("train empty cache", ["train", "--config", "clustergnn-small", "--cache", str(tmp / "dir.png"), "--out", str(tmp / "run")]))
    cases.append(("distill empty cache", ["distill", "--cache", str(tmp / "dir.png"), "--out", str(tmp / "drun")]))
    for k, w in weights.items():
        cases.append((f"convert {k}", ["convert", "--input", str(w), "--network", "disk", "--out", str(tmp / "c.safetensors")]))
    cases.append(("convert unknown network", ["convert", "--input", str(good0), "--network", "orb"]))
    for v in ["", "a,b", "0", "superglue@nope"]:
        cases.append((f"bench --presets {v!r}", ["bench", "--presets", v or ",", "--keypoints", "8", "--repeats", "1"]))
    cases.append(("unknown command", ["frobnicate"]))
    # Outputs over inputs or over files of the user's: refused, and the file must survive.
    keep = {}
    hard = tmp / "hard-link.png"
    os.link(good0, hard)
    (tmp / "notes.json").write_text("my notes")
    theirs = tmp / "theirs"
    theirs.mkdir()
    (theirs / "summary.md").write_text("# mine")
    png(tmp / "photo.png", 80, 60, 5)
    for name, argv, path in [
        ("match --out over image0", ["match", I0, I1, "--out", I0], good0),
        ("match --viz over image1", ["match", I0, I1, "--viz", I1], good1),
        ("match --out over a hard link of image0", ["match", I0, I1, "--out", str(hard)], good0),
        ("match --overwrite --out over image0", ["match", I0, I1, "--out", I0, "--overwrite"], good0),
        ("match --out over a file of the user's", ["match", I0, I1, "--out", str(tmp / "notes.json")], tmp / "notes.json"),
        ("match --viz over a photo of the user's", ["match", I0, I1, "--viz", str(tmp / "photo.png")], tmp / "photo.png"),
        ("extract --out over its image", ["extract", I0, "--out", I0], good0),
        ("eval --out into a folder of the user's", ["eval", "--dataset", str(pairs["fields"]), "--out", str(theirs)], theirs / "summary.md"),
    ]:
        cases.append((name, argv))
        keep[name] = (path, path.read_bytes())
    # eval's folder recognised by run.json's contents, not its name.
    mine = tmp / "mine-run"
    mine.mkdir()
    (mine / "run.json").write_text('{"my run": 1}')
    cases.append(("eval --out into a folder with a run.json of the user's", ["eval", "--dataset", str(pairs["fields"]), "--out", str(mine)]))
    keep["eval --out into a folder with a run.json of the user's"] = (mine / "run.json", (mine / "run.json").read_bytes())
    # Localization: outputs over its inputs or the user's files, a corrupt model.
    scene = localization_scene(binary, tmp)
    if scene:
        d, truth = scene
        user_file = tmp / "my-results.txt"
        user_file.write_text("my results\n")
        for name, argv, path in [
            ("localize --out onto its query list", localize_argv(d, d / "queries.txt"), d / "queries.txt"),
            ("localize --out onto its query cameras", localize_argv(d, d / "cameras.txt"), d / "cameras.txt"),
            ("localize --out onto a file of the user's", localize_argv(d, user_file), user_file),
            ("localize --work onto a file of the user's", localize_argv(d, tmp / "r2.txt", "--work", str(user_file)), user_file),
        ]:
            cases.append((name, argv))
            keep[name] = (path, path.read_bytes())
        for bad_xyz in ["nan nan nan", "inf 0 0"]:
            m = tmp / f"model-{bad_xyz.split()[0]}"
            shutil.copytree(d / "model", m)
            pts = [l.split(" ", 4) for l in (m / "points3D.txt").read_text().splitlines()]
            (m / "points3D.txt").write_text("".join(f"{p[0]} {bad_xyz} {p[4]}\n" for p in pts))
            argv = localize_argv(d, tmp / f"r-{m.name}.txt")
            argv[argv.index("--model") + 1] = str(m)
            cases.append((f"localize against a model whose points are {bad_xyz}", argv))
    # Corrupt JPEGs that still end with their end marker.
    for fx in ["420.jpg", "420-restart.jpg", "gray.jpg", "444.jpg"]:
        good = (fixtures / fx).read_bytes()
        sos = good.index(b"\xff\xda")
        start = sos + 2 + struct.unpack(">H", good[sos + 2:sos + 4])[0]
        end = len(good) - 2
        for frac in (0.2, 0.5, 0.9):
            cut = start + int((end - start) * frac)
            p = tmp / f"cut-{frac}-{fx}"
            p.write_bytes(good[:cut] + b"\xff\xd9")
            cases.append((f"match a JPEG cut at {frac:.0%} of its scan ({fx})", ["match", str(p), I1]))
        at = start + (end - start) // 2
        p = tmp / f"marker-{fx}"
        p.write_bytes(good[:at] + b"\xff\xe1\x00\x02" + good[at:])
        cases.append((f"match a JPEG with a marker inside its scan ({fx})", ["match", str(p), I1]))
    good = (fixtures / "420-restart.jpg").read_bytes()
    rst = [i for i in range(len(good) - 1) if good[i] == 0xFF and 0xD0 <= good[i + 1] <= 0xD7]
    swapped = bytearray(good)
    swapped[rst[0] + 1], swapped[rst[1] + 1] = swapped[rst[1] + 1], swapped[rst[0] + 1]
    (tmp / "rst-swapped.jpg").write_bytes(bytes(swapped))
    cases.append(("match a JPEG with restart markers swapped", ["match", str(tmp / "rst-swapped.jpg"), I1]))
    dropped = good[:rst[1]] + good[rst[1] + 2:]
    (tmp / "rst-dropped.jpg").write_bytes(dropped)
    cases.append(("match a JPEG with a restart marker cut", ["match", str(tmp / "rst-dropped.jpg"), I1]))

    # The Python API, where it is installed: each call runs in its own interpreter and must
    # raise ValueError or OSError (a clear error), never crash or succeed.
    py_cases = []
    try:
        import clustergnn  # noqa: F401
        have_python = True
    except ImportError:
        have_python = False
    if have_python:
        cut = str(tmp / "cut-0.5-420.jpg")
        qdir = tmp / "pyq"
        qdir.mkdir()
        shutil.copy(good0, qdir / "q.png")
        (tmp / "pylock").mkdir()
        claim = json.dumps({"features": "another extractor"})
        for name, code in [
            ("extract a cut JPEG", f"clustergnn.extract({cut!r})"),
            ("Extractor resize 8", "clustergnn.Extractor('sift', resize=8)"),
            ("Extractor unknown features", "clustergnn.Extractor('orb')"),
            ("Extractor contrast threshold for DISK", "clustergnn.Extractor('disk', contrast_threshold=0.02)"),
            ("extract a NaN array", "clustergnn.extract(np.full((40, 40), np.nan, np.float32))"),
            ("extract a 4-D array", "clustergnn.extract(np.zeros((4, 4, 4, 4), np.uint8))"),
            ("extract a folder", f"clustergnn.extract({str(tmp)!r})"),
            ("Matcher unknown", "clustergnn.Matcher('nope')"),
            ("Matcher ratio 2", "clustergnn.Matcher('nn', ratio=2.0)"),
            ("Matcher a folder as weights", f"clustergnn.Matcher({str(tmp)!r})"),
            ("Matcher descriptors of another size", "clustergnn.Matcher('clustergnn-sift')({'keypoints': np.zeros((3, 2)), 'descriptors': np.zeros((3, 64))}, {'keypoints': np.zeros((3, 2)), 'descriptors': np.zeros((3, 64))})"),
            ("Matcher clustergnn-sift on ALIKED features", f"f = clustergnn.extract({str(good0)!r}); clustergnn.Matcher('clustergnn-sift')(f, f)"),
            ("Matcher clustergnn-sift on features that name no extractor", "clustergnn.Matcher('clustergnn-sift')({'keypoints': np.zeros((3, 2)), 'descriptors': np.ones((3, 128))}, {'keypoints': np.zeros((3, 2)), 'descriptors': np.ones((3, 128))})"),
            ("find_homography NaN", "clustergnn.geometry.find_homography(np.full((10, 2), np.nan), np.zeros((10, 2)))"),
            ("find_homography threshold 0", "clustergnn.geometry.find_homography(np.zeros((10, 2)), np.zeros((10, 2)), threshold=0)"),
            ("find_essential singular K", "clustergnn.geometry.find_essential(np.zeros((10, 2)), np.zeros((10, 2)), np.zeros((3, 3)), np.eye(3))"),
            ("absolute_pose min above max iterations", "clustergnn.geometry.absolute_pose(np.zeros((6, 2)), np.ones((6, 3)), {'model': 'PINHOLE', 'width': 64, 'height': 48, 'params': [50, 50, 32, 24]}, min_iterations=10, max_iterations=9)"),
            ("localize against a folder that is no model", f"clustergnn.localize({str(tmp)!r}, {str(tmp)!r}, {str(qdir)!r}, {str(qdir / 'q.png')!r}, matcher='nn')"),
            ("convert_model of a missing model", f"clustergnn.colmap.convert_model({str(tmp / 'nomodel')!r}, {str(tmp / 'm2')!r})"),
            ("match_collection into a folder another run writes", f"from pathlib import Path; Path({str(tmp / 'pylock')!r}, '.writer-{os.getpid()}-0@' + open('/proc/sys/kernel/hostname').read().strip()).write_text({claim!r}); "
             f"clustergnn._clustergnn.match_collection(clustergnn._clustergnn.RawExtractor(), {str(coll)!r}, {str(tmp / 'pylock')!r}, clustergnn._clustergnn.RawMatcher('nn'))"),
        ]:
            py_cases.append((f"python: {name}", code))

    # Valid files users have, which must be read (the class "valid input refused").
    valid = {}
    try:
        import numpy as np
        import cv2
        from PIL import Image
        yy, xx = np.mgrid[0:97, 0:131]
        photo = np.stack([(xx * 2) % 256, (yy * 3) % 256, ((xx + yy) * 5) % 256], -1).astype(np.uint8)
        photo[20:60, 30:90] = 255 - photo[20:60, 30:90]
        S = cv2.IMWRITE_JPEG_SAMPLING_FACTOR
        for name, flags in [("progressive", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]),
                            ("restart-1", [cv2.IMWRITE_JPEG_RST_INTERVAL, 1]),
                            ("411", [S, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_411]),
                            ("optimized", [cv2.IMWRITE_JPEG_OPTIMIZE, 1])]:
            valid[f"jpeg {name}"] = tmp / f"v-{name}.jpg"
            cv2.imwrite(str(valid[f"jpeg {name}"]), photo, flags)
        valid["jpeg gray"] = tmp / "v-gray.jpg"
        cv2.imwrite(str(valid["jpeg gray"]), photo[:, :, 0])
        img = Image.fromarray(photo)
        valid["jpeg cmyk"] = tmp / "v-cmyk.jpg"
        img.convert("CMYK").save(valid["jpeg cmyk"])
        valid["jpeg pillow progressive"] = tmp / "v-pil-prog.jpg"
        img.save(valid["jpeg pillow progressive"], progressive=True, quality=90)
        if shutil.which("cjpeg"):
            ppm = tmp / "v.ppm"
            cv2.imwrite(str(ppm), photo)
            for name, args in [("arithmetic", ["-arithmetic"]), ("arithmetic progressive", ["-arithmetic", "-progressive"]),
                               ("restart every row", ["-restart", "1"])]:
                valid[f"jpeg {name}"] = tmp / f"v-{name.replace(' ', '-')}.jpg"
                subprocess.run(["cjpeg", *args, "-outfile", str(valid[f"jpeg {name}"]), str(ppm)], check=True)
        std = tmp / "v-std.jpg"
        cv2.imwrite(str(std), photo)
        d, out, i = std.read_bytes(), bytearray(), 2
        out += d[:2]
        while d[i + 1] != 0xDA:
            n = int.from_bytes(d[i + 2:i + 4], "big")
            if d[i + 1] != 0xC4:
                out += d[i:i + 2 + n]
            i += 2 + n
        valid["jpeg without Huffman tables"] = tmp / "v-nodht.jpg"
        valid["jpeg without Huffman tables"].write_bytes(bytes(out + d[i:]))
        valid["png 16-bit"] = tmp / "v-16.png"
        cv2.imwrite(str(valid["png 16-bit"]), photo.astype(np.uint16) * 257)
        valid["tiff lzw"] = tmp / "v.tif"
        cv2.imwrite(str(valid["tiff lzw"]), photo, [cv2.IMWRITE_TIFF_COMPRESSION, 5])
        valid["webp"] = tmp / "v.webp"
        cv2.imwrite(str(valid["webp"]), photo)
        valid["bmp"] = tmp / "v.bmp"
        cv2.imwrite(str(valid["bmp"]), photo)
    except ImportError as e:
        print(f"no valid-file cases: {e}", file=sys.stderr)

    verbose = os.environ.get("PROBE_VERBOSE")
    counts = {"clear error": 0, "panic": 0, "crash": 0, "hang": 0, "wrong success": 0, "data loss": 0,
              "valid input refused": 0, "valid input read": 0}
    bad_cases = []

    def probe(name, cmd, classify, last_line):
        """Runs one case, classifies its outcome by `classify(returncode, stderr)` and counts it."""
        try:
            r = subprocess.run(cmd, capture_output=True, timeout=a.timeout, cwd=tmp,
                               env={**os.environ, "RAYON_NUM_THREADS": "1"})
        except subprocess.TimeoutExpired:
            counts["hang"] += 1
            bad_cases.append(("hang", name))
            return
        err = r.stderr.decode(errors="replace")
        kind = "wrong success" if r.returncode == 0 else classify(r.returncode, err)
        if name in keep and keep[name][0].read_bytes() != keep[name][1]:
            kind = "data loss"
        counts[kind] += 1
        if kind != "clear error":
            bad_cases.append((kind, name))
        if verbose:
            lines = err.strip().splitlines()
            print(f"{kind:13s} {name}: {(lines[-1] if last_line else lines[0])[:150] if lines else ''}")

    def cli_kind(code, err):
        if code == 101 or "panicked" in err:
            return "panic"
        if code in (1, 2) and err.strip():
            return "clear error"
        return "crash"

    def python_kind(code, err):
        if code == 1 and err.strip() and "Traceback" not in err and "panicked" not in err:
            return "clear error"
        if "panicked" in err or "PanicException" in err:
            return "panic"
        return "crash"

    for name, argv in cases:
        probe(name, [binary] + argv, cli_kind, last_line=False)
    for name, code in py_cases:
        script = ("import sys, numpy as np, clustergnn, clustergnn.colmap\n"
                  f"try:\n    {code}\nexcept (ValueError, OSError) as e:\n"
                  "    print(type(e).__name__, e, file=sys.stderr); sys.exit(1)\n")
        probe(name, [sys.executable, "-c", script], python_kind,
              last_line=True)
    cases += py_cases
    for name, path in valid.items():
        r = subprocess.run([binary, "extract", str(path), "--features", "sift", "--out", str(tmp / "v-out.safetensors")],
                           capture_output=True, timeout=a.timeout, cwd=tmp)
        kind = "valid input read" if r.returncode == 0 else "valid input refused"
        counts[kind] += 1
        if r.returncode != 0:
            lines = r.stderr.decode(errors="replace").strip().splitlines()
            bad_cases.append((kind, f"{name}: {lines[-1][:150] if lines else r.returncode}"))
    print("| cases | clear errors | panics | crashes | hangs | wrong successes | data losses | valid files | valid input refused |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(f"| {len(cases)} | {counts['clear error']} | {counts['panic']} | {counts['crash']} | {counts['hang']} "
          f"| {counts['wrong success']} | {counts['data loss']} | {len(valid)} | {counts['valid input refused']} |")
    for kind, name in bad_cases:
        print(f"{kind}: {name}")
    if scene:
        loc_counts, loc_bad = made_up_poses(binary, scene[0], scene[1], a.timeout * 3)
        print("\nLocalization of a procedural scene's queries (a true view, the same view of another "
              "place, its 16 x 12 thumbnail, the true view with the camera of half-size images, "
              "the true view with a camera of another aspect ratio):\n")
        print("| queries | " + " | ".join(loc_counts) + " |")
        print("|---|" + "---|" * len(loc_counts))
        print(f"| {len(scene[1])} | " + " | ".join(str(v) for v in loc_counts.values()) + " |")
        for kind, name in loc_bad:
            print(f"{kind}: {name}")


if __name__ == "__main__":
    main()
