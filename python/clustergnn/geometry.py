"""Two-view geometry on numpy arrays, by the library's LO-RANSAC (default), LO-RANSAC with PROSAC
sampling (``estimator="prosac"``: give the points most confident first, e.g. ordered by the
matcher's ``scores``, descending) or plain RANSAC (``"ransac"``).

Points are (N, 2) pixel arrays of matched keypoints; every function returns None when no model
has enough support (fewer than a minimal sample, degenerate input), never NaN. The absolute pose
(``absolute_pose``) takes 2D-3D correspondences and a COLMAP camera.
"""
import numpy as np

from . import _clustergnn

__all__ = ["find_homography", "find_fundamental", "find_essential", "absolute_pose"]


def _f64(a, what):
    # Only the conversion: shapes and values are checked by the library.
    a = np.asarray(a)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{what} must be numeric, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float64)


def find_homography(p0, p1, threshold=3.0, seed=0, estimator="lo-ransac"):
    """``p1 ~ H p0``: (H (3, 3) with h33 = 1, inliers (N,) bool) or None; ``threshold`` on the
    transfer error in pixels."""
    return _clustergnn.find_homography(_f64(p0, "p0"), _f64(p1, "p1"), float(threshold),
                                       int(seed), estimator)


def find_fundamental(p0, p1, threshold=1.0, seed=0, estimator="lo-ransac"):
    """``x1^T F x0 = 0``: (F (3, 3), inliers (N,) bool) or None; ``threshold`` on the Sampson
    error in pixels."""
    return _clustergnn.find_fundamental(_f64(p0, "p0"), _f64(p1, "p1"), float(threshold),
                                        int(seed), estimator)


def find_essential(p0, p1, K0, K1, threshold=1.0, seed=0, estimator="lo-ransac"):
    """The relative pose ``X1 = R X0 + t`` of pixel correspondences with intrinsics K0, K1:
    (E (3, 3) = [t]x R, R (3, 3), t (3,) of unit length, inliers (N,) bool) or None;
    ``threshold`` on the Sampson error in pixels. The pose is the decomposition of E with most
    inliers in front of both cameras."""
    r = _clustergnn.find_pose(_f64(p0, "p0"), _f64(p1, "p1"), _f64(K0, "K0"), _f64(K1, "K1"),
                              float(threshold), int(seed), estimator)
    if r is None:
        return None
    R, t, inliers = r
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R, R, t, inliers


def absolute_pose(points2D, points3D, camera, threshold=12.0, seed=0, refine=True,
                  min_iterations=1000, max_iterations=100000):
    """The pose ``x_cam = R X + t`` (world to camera) of a camera from pixels ``points2D``
    (N, 2), in COLMAP's convention (the top-left pixel's centre at (0.5, 0.5); add 0.5 to our
    keypoints), and their world points ``points3D`` (N, 3), by LO-RANSAC over Lambda Twist P3P
    (PoseLib's loop; ``threshold`` on the reprojection error in pixels, hloc's 12 by default).

    ``camera``: a dict ``{"model": "SIMPLE_PINHOLE" | "PINHOLE" | "SIMPLE_RADIAL" | "RADIAL" |
    "OPENCV", "width": W, "height": H, "params": [...]}`` in COLMAP's parameter order (a
    ``pycolmap.Camera`` works too). Returns ``{"R", "t", "qvec" (w, x, y, z), "inliers" (N,)
    bool, "num_inliers", "iterations", "mean_error"}`` or None when there is no pose (fewer
    than 4 correspondences, no consensus)."""
    p2, p3 = _f64(points2D, "points2D"), _f64(points3D, "points3D")
    if isinstance(camera, dict):
        try:
            model, w, h, params = camera["model"], camera["width"], camera["height"], camera["params"]
        except KeyError as e:
            raise ValueError(f"camera lacks {e.args[0]!r} (model, width, height, params)") from None
    else:  # pycolmap.Camera
        model, w, h, params = camera.model.name, camera.width, camera.height, camera.params
    params = [float(v) for v in np.asarray(params, dtype=np.float64).reshape(-1)]
    r = _clustergnn.absolute_pose(p2, p3, str(model), int(w), int(h), params, float(threshold),
                                  int(seed), bool(refine), int(min_iterations),
                                  int(max_iterations))
    if r is None:
        return None
    R, t, inliers, info = r
    info["qvec"] = np.asarray(info["qvec"])
    return {"R": R, "t": t, "inliers": inliers, **info}
