"""hloc's feature and match files, byte-compatible with hloc's own (`extract_features.py`,
`match_features.py`, `utils/io.py`), so that our matches feed `hloc.reconstruction` /
`hloc.triangulation` and hloc's features feed our matchers. Needs h5py.

- ``features.h5``: a group per image name (names with ``/`` nest, as in hloc) holding
  ``keypoints`` (N, 2), ``descriptors`` (D, N) (transposed, as hloc stores them), ``scores``
  (N,) and ``image_size`` (2,) = (W, H); float16 with ``as_half`` (hloc's default for most
  configurations) or float32. Keypoints use the same convention as ours and hloc's: (0, 0) is
  the centre of the top-left pixel.
- ``matches.h5``: a group per pair named by :func:`names_to_pair` (``name0/name1`` with each
  name's ``/`` replaced by ``-``), holding ``matches0`` (N,) int16 with -1 for unmatched and
  ``matching_scores0`` (N,) float16.

Files are written to a temporary name beside the target and renamed into place; an existing
group is refused unless ``overwrite``.
"""
import os
from pathlib import Path

import numpy as np

__all__ = ["names_to_pair", "write_features", "read_features", "write_matches", "read_matches",
           "match_pairs"]


def _h5py():
    try:
        import h5py
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("clustergnn.hloc needs h5py (pip install h5py)") from e
    return h5py


def names_to_pair(name0, name1, separator="/"):
    """hloc's pair key of two image names."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def _update(path, write, overwrite):
    """Copies `path` (if any) to a temporary file, lets `write(h5file)` add to it, then renames
    the copy into place: a crash leaves the old file as it was."""
    h5py = _h5py()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    if path.exists():
        tmp.write_bytes(path.read_bytes())
    try:
        with h5py.File(tmp, "a") as f:
            write(f, overwrite)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_features(path, features, as_half=True, overwrite=False):
    """Adds ``{image name: feature dict}`` (as :func:`clustergnn.extract` returns) to an hloc
    features file."""
    def write(f, overwrite):
        for name, feats in features.items():
            if name in f:
                if not overwrite:
                    raise ValueError(f"{path}: features of {name} exist (overwrite=True to "
                                     "replace them)")
                del f[name]
            kp = np.asarray(feats["keypoints"], dtype=np.float32)
            desc = np.asarray(feats["descriptors"], dtype=np.float32)
            if kp.ndim != 2 or kp.shape[1] != 2 or desc.shape[0] != len(kp):
                raise ValueError(f"{name}: keypoints (N, 2) and descriptors (N, D) expected, "
                                 f"got {kp.shape} and {desc.shape}")
            dt = np.float16 if as_half else np.float32
            g = f.create_group(name)
            g.create_dataset("keypoints", data=kp.astype(dt))
            g.create_dataset("descriptors", data=desc.T.astype(dt))
            g.create_dataset("scores", data=np.asarray(feats["scores"], np.float32).astype(dt))
            g.create_dataset("image_size", data=np.asarray(feats["image_size"]))
            if feats.get("extractor") is not None:
                # An attribute, which hloc's readers ignore.
                g.attrs["extractor"] = str(feats["extractor"])
    _update(path, write, overwrite)


def read_features(path, name, features=None):
    """One image's features from an hloc features file, as a feature dict (float32,
    descriptors (N, D)). ``extractor``: the one :func:`write_features` recorded, else
    ``features`` (an extractor's name, e.g. ``"sift"``: hloc's own files do not say), else none,
    which matchers trained on one kind of features refuse. A file that names another extractor
    than ``features`` is refused."""
    h5py = _h5py()
    with h5py.File(path, "r") as f:
        if name not in f:
            raise KeyError(f"{path} holds no features of {name}")
        g = f[name]
        recorded = g.attrs.get("extractor")
        if isinstance(recorded, bytes):
            recorded = recorded.decode()
        if recorded is not None and features is not None and str(recorded) != str(features):
            raise ValueError(f"{path}: the features of {name} were made by {recorded}, not "
                             f"{features}")
        extractor = features if recorded is None else str(recorded)
        kp = np.asarray(g["keypoints"], dtype=np.float32)
        desc = np.asarray(g["descriptors"], dtype=np.float32).T
        scores = (np.asarray(g["scores"], dtype=np.float32) if "scores" in g
                  else np.ones(len(kp), np.float32))
        size = (np.asarray(g["image_size"]) if "image_size" in g
                else np.ceil(kp.max(0) + 1).astype(np.int64))
    out = {"keypoints": kp, "descriptors": np.ascontiguousarray(desc), "scores": scores,
           "image_size": size}
    if extractor is not None:
        out["extractor"] = str(extractor)
    return out


def write_matches(path, matches, overwrite=False):
    """Adds ``{(name0, name1): matcher output}`` (``matches0`` with -1, ``matching_scores0``,
    as :class:`clustergnn.Matcher` returns) to an hloc matches file."""
    def write(f, overwrite):
        for (n0, n1), out in matches.items():
            key = names_to_pair(n0, n1)
            if key in f:
                if not overwrite:
                    raise ValueError(f"{path}: matches of {n0} and {n1} exist (overwrite=True "
                                     "to replace them)")
                del f[key]
            m0 = np.asarray(out["matches0"])
            if m0.size and m0.max() > np.iinfo(np.int16).max:
                raise ValueError(f"{n0}, {n1}: keypoint indices above 32767 do not fit hloc's "
                                 "int16 matches0")
            g = f.create_group(key)
            g.create_dataset("matches0", data=m0.astype(np.int16))
            g.create_dataset("matching_scores0",
                             data=np.asarray(out["matching_scores0"]).astype(np.float16))
    _update(path, write, overwrite)


def read_matches(path, name0, name1):
    """(matches (S, 2) int64, scores (S,) float32) of a pair from an hloc matches file, in
    either order (as hloc's ``get_matches``), also under hloc's older ``_``-joined names."""
    h5py = _h5py()
    with h5py.File(path, "r") as f:
        for a, b, rev in [(name0, name1, False), (name1, name0, True)]:
            for sep in ("/", "_"):
                key = names_to_pair(a, b, sep)
                if key in f:
                    m0 = np.asarray(f[key]["matches0"]).astype(np.int64)
                    s0 = np.asarray(f[key]["matching_scores0"], dtype=np.float32)
                    i = np.nonzero(m0 >= 0)[0]
                    m = np.stack([i, m0[i]], axis=1)
                    if rev:
                        m = m[:, ::-1]
                    return np.ascontiguousarray(m), s0[i]
    raise KeyError(f"{path} holds no matches of {name0} and {name1}")


def match_pairs(features_path, pairs, matches_path, matcher=None, overwrite=False,
                features=None, **options):
    """hloc's ``match_features.main`` on our matcher: reads both images' features from an hloc
    features file (ours or hloc's), matches every pair of ``pairs`` (a list of name pairs or
    hloc's pairs.txt) and writes them to ``matches_path``. ``matcher``: a name, a ``Matcher``, or
    None for the default pipeline's (``DEFAULT_MATCHER``, for ALIKED-N16 features: give
    ``"clustergnn-sift"`` for SIFT features). ``features``: the extractor that made the
    features, for files that do not record it (hloc's own); see :func:`read_features`. A pairs
    file is read as ``match-pairs --pairs`` reads it (two names a line)."""
    from . import Matcher, _clustergnn

    if isinstance(pairs, (str, Path)):
        pairs = [(a, b) for _, a, b in _clustergnn.read_name_pairs(str(pairs))]
    m = matcher if isinstance(matcher, Matcher) else Matcher(matcher, **options)
    out = {}
    for n0, n1 in pairs:
        out[(n0, n1)] = m(read_features(features_path, n0, features),
                          read_features(features_path, n1, features))
    write_matches(matches_path, out, overwrite=overwrite)
    return matches_path
