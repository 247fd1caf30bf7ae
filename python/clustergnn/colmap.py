"""A reconstruction from our features and matches with pycolmap (4.x): the images imported into
a COLMAP database (`pycolmap.import_images`: cameras, rigs, frames as COLMAP makes them), our
keypoints and matches written into it, COLMAP's geometric verification (`verify_matches`, or
none when ``verify=False``), then its incremental mapping. Needs pycolmap.

    import clustergnn.colmap
    rec = clustergnn.colmap.reconstruct("photos/", "out/", features="aliked",
                                        matcher="clustergnn-aliked")
    print(rec.summary())
"""
import itertools
import time
from pathlib import Path

import numpy as np

from . import DEFAULT_FEATURES, DEFAULT_MAX_KEYPOINTS, Extractor, Matcher, default_matcher

__all__ = ["reconstruct", "convert_model", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


def _pycolmap():
    try:
        import pycolmap
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("clustergnn.colmap needs pycolmap (pip install pycolmap)") from e
    return pycolmap


def _pairs(names, pairs):
    if pairs == "exhaustive":
        return list(itertools.combinations(names, 2))
    lines = Path(pairs).read_text().splitlines()
    out = []
    for k, line in enumerate(lines, 1):
        f = line.split()
        if not f or f[0].startswith("#"):
            continue
        if len(f) < 2 or f[0] not in names or f[1] not in names:
            raise ValueError(f"{pairs}:{k}: expected two image names of the folder, got {line!r}")
        if f[0] != f[1]:
            out.append((f[0], f[1]))
    return out


def reconstruct(images_dir, out_dir, pairs="exhaustive", features=DEFAULT_FEATURES, matcher=None,
                max_keypoints=DEFAULT_MAX_KEYPOINTS, verify=True, timings=None, contrast_threshold=None,
                **matcher_options):
    """Extracts ``features`` from every image of ``images_dir``, matches ``pairs``
    (``"exhaustive"`` or an hloc-style pairs file of names) with ``matcher`` (default: the
    features' default matcher), builds ``out_dir/database.db`` and maps into ``out_dir/sparse``.
    Returns the largest ``pycolmap.Reconstruction`` (None if none). ``timings``, a dict, gets
    the seconds of each stage. ``contrast_threshold``: SIFT's (see ``extract``). Refuses an
    ``out_dir`` that already holds a database."""
    pycolmap = _pycolmap()
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    names = sorted(p.name for p in images_dir.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if len(names) < 2:
        raise ValueError(f"{images_dir} holds {len(names)} images; a reconstruction needs two")
    db_path = out_dir / "database.db"
    if db_path.exists():
        raise FileExistsError(f"{db_path} exists; choose another out_dir or remove it")
    out_dir.mkdir(parents=True, exist_ok=True)
    pair_list = _pairs(set(names), pairs)
    t = timings if timings is not None else {}

    start = time.perf_counter()
    extract = Extractor(features, max_keypoints=max_keypoints,
                        contrast_threshold=contrast_threshold)
    feats = {n: extract(images_dir / n) for n in names}
    t["extract"] = time.perf_counter() - start

    start = time.perf_counter()
    m = Matcher(matcher or default_matcher(features), **matcher_options)
    matches = {(a, b): m(feats[a], feats[b])["matches"] for a, b in pair_list}
    t["match"] = time.perf_counter() - start

    start = time.perf_counter()
    tmp = db_path.with_name(".database.db.tmp")
    if tmp.exists():
        tmp.unlink()
    pycolmap.Database.open(tmp).close()  # creates the tables
    pycolmap.import_images(tmp, images_dir, image_names=names)
    db = pycolmap.Database.open(tmp)
    ids = {}
    for n in names:
        img = db.read_image_with_name(n)
        ids[n] = img.image_id
        # COLMAP's pixel centres are at +0.5 (ours and hloc's at 0).
        db.write_keypoints(img.image_id, feats[n]["keypoints"].astype(np.float32) + 0.5)
    for (a, b), mm in matches.items():
        db.write_matches(ids[a], ids[b], np.ascontiguousarray(mm, dtype=np.uint32))
    db.close()
    if verify:
        pairs_txt = out_dir / "pairs-verified.txt"
        pairs_txt.write_text("".join(f"{a} {b}\n" for a, b in pair_list))
        pycolmap.verify_matches(tmp, pairs_txt)
    tmp.rename(db_path)
    t["database"] = time.perf_counter() - start

    start = time.perf_counter()
    sparse = out_dir / "sparse"
    sparse.mkdir(exist_ok=True)
    recs = pycolmap.incremental_mapping(db_path, images_dir, sparse)
    t["mapping"] = time.perf_counter() - start
    if not recs:
        return None
    return max(recs.values(), key=lambda r: r.num_reg_images())


def convert_model(src, dst, format="bin"):
    """Reads the COLMAP sparse model in ``src`` with clustergnn's reader (binary or text,
    checked: every image's camera, every 2-D point's 3-D point, every track element exist) and
    writes it into ``dst`` as ``format`` (``"bin"`` or ``"txt"``); returns (cameras, images,
    points3D) counts. Needs no pycolmap."""
    from . import _clustergnn
    return _clustergnn.convert_model(str(src), str(dst), str(format))
