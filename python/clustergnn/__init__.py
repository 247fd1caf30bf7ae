"""clustergnn: learned sparse feature matching in Rust, from Python.

    import clustergnn
    f0 = clustergnn.extract("a.jpg", max_keypoints=2048)  # features="aliked", the default
    f1 = clustergnn.extract("b.jpg")
    m = clustergnn.Matcher()  # the default features' default matcher: "clustergnn-aliked"
    out = m(f0, f1)  # matches (S, 2), scores (S,), matches0 (N,) with -1
    H, inliers = clustergnn.geometry.find_homography(
        f0["keypoints"][out["matches"][:, 0]], f1["keypoints"][out["matches"][:, 1]])

Features are dicts of numpy arrays as LightGlue's: ``keypoints`` (N, 2) float32 pixels (x right,
y down, (0, 0) the centre of the top-left pixel), ``scores`` (N,), ``descriptors`` (N, D),
``image_size`` (W, H), and ``extractor``, the name of the extractor that made them: a matcher
trained on one kind of features refuses another's, and features that name none (give
``"extractor": "sift"`` to features made elsewhere). The GIL is released while the library works; its errors are Python
exceptions (``ValueError`` for bad input, ``OSError`` for files).
"""
from pathlib import Path

import numpy as np

from . import _clustergnn, geometry  # noqa: F401
from ._clustergnn import (DEFAULT_FEATURES, DEFAULT_MAX_KEYPOINTS, default_matcher, extractor_names,
                          matcher_names)

# The default pipeline, the CLI's too: ALIKED-N16 features and their default matcher.
DEFAULT_MATCHER = default_matcher(DEFAULT_FEATURES)

__all__ = ["extract", "Extractor", "Matcher", "match_images", "geometry", "localize", "matcher_names", "default_matcher",
           "extractor_names", "FEATURES", "DEFAULT_FEATURES", "DEFAULT_MATCHER", "DEFAULT_MAX_KEYPOINTS"]

# The extractors' names, from the library's registry.
FEATURES = tuple(extractor_names())


def _pixels(image):
    """An (H, W) or (H, W, 3) float32 array of 0..255 values from a uint8 or float array (float
    arrays in [0, 1] are scaled, as kornia's images; a 4th channel, alpha, is dropped)."""
    a = np.asarray(image)
    if a.dtype == np.bool_ or not (np.issubdtype(a.dtype, np.integer)
                                   or np.issubdtype(a.dtype, np.floating)):
        raise ValueError(f"image must be a uint8 or float array, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[..., :3]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {a.shape}")
    a = a.astype(np.float32)
    if np.issubdtype(np.asarray(image).dtype, np.floating):
        if not np.isfinite(a).all():
            raise ValueError("image holds NaN or infinite values")
        if a.size and a.max() <= 1.0:
            a = a * 255.0
    return np.ascontiguousarray(a)


class Extractor:
    """An extractor: ``Extractor(features=DEFAULT_FEATURES ("aliked"), max_keypoints=DEFAULT_MAX_KEYPOINTS,
    resize=None, root_sift=False, ignore_exif=False, contrast_threshold=None, reduced_decode=False)``, built once
    (DISK's and ALIKED's networks are loaded once) and called on any number of images; calling
    it is ``extract`` with these settings.

    ``features``: one of ``FEATURES`` (DISK and ALIKED need ``scripts/fetch-weights.sh``; they
    see an array's colours, SIFT its gray by OpenCV's weights). ``resize``: the longer side
    before detection (default: 3200 at most for SIFT, 1024 for DISK and ALIKED; 0 keeps the
    size). ``contrast_threshold`` (SIFT only): OpenCV's, default 0.04; 0.02 is COLMAP's and
    finds about twice the keypoints. ``ignore_exif``: a file's EXIF orientation is not applied.
    ``reduced_decode`` (DISK and ALIKED, image files): JPEGs decoded at 1/2, 1/4 or 1/8 of their
    size when that still covers ``resize`` (libjpeg's DCT scaling), faster on large photos but
    not the original pipelines' pixels.
    """

    def __init__(self, features=DEFAULT_FEATURES, max_keypoints=DEFAULT_MAX_KEYPOINTS, resize=None,
                 root_sift=False, ignore_exif=False, contrast_threshold=None, reduced_decode=False):
        ct = None if contrast_threshold is None else float(contrast_threshold)
        self._e = _clustergnn.RawExtractor(str(features), int(max_keypoints), resize,
                                           bool(root_sift), ct, bool(ignore_exif),
                                           bool(reduced_decode))

    @property
    def name(self):
        return self._e.name

    def __call__(self, image):
        """Keypoints, scores and descriptors of ``image``: a path (str or Path; decoded by the
        library) or an (H, W) / (H, W, 3) uint8 or float array. Returns a dict of numpy arrays
        (see the module)."""
        if isinstance(image, (str, Path)):
            if not Path(image).is_file():
                raise FileNotFoundError(f"image {image} does not exist or is not a file")
            return self._e.extract_file(str(image))
        return self._e.extract_array(_pixels(image))

    def __repr__(self):
        return f"Extractor({self.name!r})"


def extract(image, features=DEFAULT_FEATURES, max_keypoints=DEFAULT_MAX_KEYPOINTS, resize=None, root_sift=False,
            ignore_exif=False, contrast_threshold=None):
    """Keypoints, scores and descriptors of one image: ``Extractor(...)(image)`` (see
    ``Extractor`` for the settings; build one ``Extractor`` for many images)."""
    return Extractor(features, max_keypoints, resize, root_sift, ignore_exif,
                     contrast_threshold)(image)


def _features(f, what):
    if not isinstance(f, dict):
        raise ValueError(f"{what}: features must be a dict (keypoints, scores, descriptors, "
                         f"image_size), got {type(f).__name__}")
    missing = [k for k in ("keypoints", "descriptors") if k not in f]
    if missing:
        raise ValueError(f"{what}: features lack {', '.join(missing)}")
    out = []
    for key in ("keypoints", "descriptors"):
        a = np.asarray(f[key])
        if a.dtype.kind not in "fiu":
            raise ValueError(f"{what}: {key} must be numeric, got dtype {a.dtype}")
        if a.ndim != 2:
            raise ValueError(f"{what}: {key} must be 2-D, got shape {a.shape}")
        a = np.ascontiguousarray(a, dtype=np.float32)
        if not np.isfinite(a).all():
            raise ValueError(f"{what}: {key} holds NaN or infinite values")
        out.append(a)
    kp, desc = out
    n = len(kp)
    scores = np.asarray(f.get("scores", np.ones(n)), dtype=np.float32).reshape(-1)
    size = f.get("image_size")
    if size is None:
        size = (int(np.ceil(kp[:, 0].max() + 1)) if n else 1,
                int(np.ceil(kp[:, 1].max() + 1)) if n else 1)
    size = np.asarray(size).reshape(-1)
    if size.shape != (2,) or (size <= 0).any():
        raise ValueError(f"{what}: image_size must be (W, H), positive, got {size}")
    return kp, scores, desc, (int(size[0]), int(size[1]))


class Matcher:
    """A matcher: ``Matcher(DEFAULT_MATCHER ("clustergnn-aliked") | "clustergnn-sift" |
    "clustergnn-disk" | "lightglue-disk" | "lightglue-aliked" | "nn" | path, ratio=None,
    threshold=None, dense=False)``; calling it on
    two feature dicts returns ``matches`` (S, 2) int64, ``scores`` (S,) float32 and
    ``matches0`` (N,) int64 with -1 for unmatched keypoints of image 0. A matcher trained on one
    kind of features refuses a dict whose ``extractor`` is another's, or that names none."""

    def __init__(self, name=None, ratio=None, threshold=None, dense=False):
        name = DEFAULT_MATCHER if name is None else name
        self._m = _clustergnn.RawMatcher(str(name), ratio, threshold, bool(dense))

    @property
    def name(self):
        return self._m.name

    @property
    def descriptor_dim(self):
        return self._m.descriptor_dim

    @property
    def trained_on(self):
        """The kind of features the matcher was trained on (``"sift"``, ``"disk"``,
        ``"aliked"``), or None for a matcher of any features."""
        return self._m.trained_on

    def __call__(self, feats0, feats1):
        a = _features(feats0, "image 0")
        b = _features(feats1, "image 1")
        names = [None if f.get("extractor") is None else str(f["extractor"])
                 for f in (feats0, feats1)]
        m0, s0 = self._m.match_arrays(*a, *b, *names)
        i = np.nonzero(m0 >= 0)[0]
        return {
            "matches": np.stack([i, m0[i]], axis=1).astype(np.int64).reshape(-1, 2),
            "scores": s0[i],
            "matches0": m0,
            "matching_scores0": s0,
        }

    def __repr__(self):
        return f"Matcher({self.name!r})"


def match_images(image0, image1, features=DEFAULT_FEATURES, matcher=None, rotations=1,
                 max_keypoints=DEFAULT_MAX_KEYPOINTS, resize=None, seed=0):
    """Matches two image files as ``clustergnn match`` does. ``rotations``: image 1 is tried at
    this many in-plane turns, evenly over the circle (4: 0, 90, 180, 270 degrees; 8: every 45),
    and the turn with the most geometric inliers is kept; 1 (the default) is upright only, up
    to 36. DISK and ALIKED are extracted again on each turned copy, SIFT turns its keypoints. ``features`` and ``matcher``: names as ``Extractor`` and ``Matcher``
    take them (or built ones).

    Returns a dict: ``features0``, ``features1`` (feature dicts; image 1's are those the
    matches index, in its original pixels: at a turn, the turned copy's keypoints),
    ``matches`` (S, 2), ``scores`` (S,), ``matches0`` (N,) with -1, and ``turn_degrees``, the
    turn of image 1 (counter-clockwise) at which they were found."""
    e = features if isinstance(features, Extractor) else Extractor(features, max_keypoints, resize)
    m = matcher if isinstance(matcher, Matcher) else Matcher(matcher or default_matcher(e.name))
    for p in (image0, image1):
        if not Path(p).is_file():
            raise FileNotFoundError(f"image {p} does not exist or is not a file")
    f0, f1, m0, s0, turn = _clustergnn.match_files(e._e, m._m, str(image0), str(image1),
                                                   int(rotations), int(seed))
    i = np.nonzero(m0 >= 0)[0]
    return {
        "features0": f0,
        "features1": f1,
        "matches": np.stack([i, m0[i]], axis=1).astype(np.int64).reshape(-1, 2),
        "scores": s0[i],
        "matches0": m0,
        "turn_degrees": turn,
    }


def localize(model, images, queries, out, matcher=None, features=DEFAULT_FEATURES, retrieval=20, pairs=None,
             query_cameras=None, covisibility_clustering=False, threshold=12.0, seed=0,
             work=None, shard=(0, 1), max_keypoints=DEFAULT_MAX_KEYPOINTS, resize=None, contrast_threshold=None,
             ignore_exif=False, vocabulary=None, save_correspondences=False, min_inliers=None,
             min_inlier_ratio=None, rotations=1):
    """Localizes query photos against a COLMAP sparse model, as ``clustergnn localize``: for
    each query, its ``retrieval`` nearest reference images by global descriptor (or hloc's
    ``pairs`` file), matches with each, 2D-3D through the model's points, then the absolute
    pose (``geometry.absolute_pose``). ``model``: the sparse model's folder, built from the
    same features (e.g. ``clustergnn.colmap.reconstruct``); ``images``: its images' folder;
    ``queries``: a folder of images or a list file (a path per line, optionally with
    ``MODEL W H PARAMS...``); ``query_cameras``: hloc's ``queries_with_intrinsics.txt``.
    Writes hloc's results (``name qw qx qy qz tx ty tz``, world to camera) to ``out`` and a
    JSON line per query to ``out + ".log.jsonl"`` (retrieved images, 2D-3D count, inliers,
    times, or why a query was not localized); resumable, ``shard=(I, N)``.
    ``save_correspondences``: also write each query's 2D-3D correspondences (pixels in COLMAP's
    convention, 3-D points and their ids, the camera) to ``work/correspondences/NAME.json``.
    ``min_inliers``, ``min_inlier_ratio``: when a pose counts as a localization (default: the
    CLI's); a query below them is "not localized", with the reason in the log.
    ``rotations``: each query tried at this many in-plane turns against each reference image
    (see ``match_images``). Returns a dict of counts."""
    m = Matcher(matcher or default_matcher(features))
    e = Extractor(features, max_keypoints, resize, False, ignore_exif, contrast_threshold)
    loc, failed, processed, skipped = _clustergnn.localize(
        e._e, str(model), str(images), str(queries), str(out), m._m,
        retrieval=int(retrieval), pairs=None if pairs is None else str(pairs),
        query_cameras=None if query_cameras is None else str(query_cameras),
        covisibility_clustering=bool(covisibility_clustering), threshold=float(threshold),
        seed=int(seed), work=None if work is None else str(work), shard=tuple(shard),
        vocabulary=None if vocabulary is None else str(vocabulary),
        save_correspondences=bool(save_correspondences),
        min_inliers=None if min_inliers is None else int(min_inliers),
        min_inlier_ratio=None if min_inlier_ratio is None else float(min_inlier_ratio),
        rotations=int(rotations))
    return {"localized": loc, "failed": failed, "processed": processed, "skipped": skipped}
