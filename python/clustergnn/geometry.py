"""Two-view geometry on numpy arrays, by the library's LO-RANSAC (default), LO-RANSAC with PROSAC
sampling (``estimator="prosac"``: give the points most confident first, e.g. ordered by the
matcher's ``scores``, descending) or plain RANSAC (``"ransac"``).

Points are (N, 2) pixel arrays of matched keypoints; every function returns None when no model
has enough support (fewer than a minimal sample, degenerate input), never NaN.
"""
import numpy as np

from . import _clustergnn

__all__ = ["find_homography", "find_fundamental", "find_essential"]


def _pts(p, what):
    a = np.asarray(p)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{what} must be numeric, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{what} must be (N, 2), got shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float64)


def _k(k, what):
    a = np.asarray(k, dtype=np.float64)
    if a.shape != (3, 3):
        raise ValueError(f"{what} must be 3 x 3, got shape {a.shape}")
    return np.ascontiguousarray(a)


def find_homography(p0, p1, threshold=3.0, seed=0, estimator="lo-ransac"):
    """``p1 ~ H p0``: (H (3, 3) with h33 = 1, inliers (N,) bool) or None; ``threshold`` on the
    transfer error in pixels."""
    return _clustergnn.find_homography(_pts(p0, "p0"), _pts(p1, "p1"), float(threshold),
                                       int(seed), estimator)


def find_fundamental(p0, p1, threshold=1.0, seed=0, estimator="lo-ransac"):
    """``x1^T F x0 = 0``: (F (3, 3), inliers (N,) bool) or None; ``threshold`` on the Sampson
    error in pixels."""
    return _clustergnn.find_fundamental(_pts(p0, "p0"), _pts(p1, "p1"), float(threshold),
                                        int(seed), estimator)


def find_essential(p0, p1, K0, K1, threshold=1.0, seed=0, estimator="lo-ransac"):
    """The relative pose ``X1 = R X0 + t`` of pixel correspondences with intrinsics K0, K1:
    (E (3, 3) = [t]x R, R (3, 3), t (3,) of unit length, inliers (N,) bool) or None;
    ``threshold`` on the Sampson error in pixels. The pose is the decomposition of E with most
    inliers in front of both cameras."""
    r = _clustergnn.find_pose(_pts(p0, "p0"), _pts(p1, "p1"), _k(K0, "K0"), _k(K1, "K1"),
                              float(threshold), int(seed), estimator)
    if r is None:
        return None
    R, t, inliers = r
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R, R, t, inliers
