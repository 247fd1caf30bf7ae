"""Absolute pose and COLMAP models from Python: ``geometry.absolute_pose`` on synthetic 2D-3D
correspondences (against the truth and, where installed, pycolmap's estimator on the same
points), and our model reader and writer against pycolmap 4.2 reading the same files."""
from pathlib import Path

import numpy as np
import pytest

import clustergnn
import clustergnn.colmap
import clustergnn.geometry as geometry


def rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def scene(seed, n=200, outliers=0.4, noise=1.0, f=700.0, w=640, h=480):
    """Points 3-10 units in front of a random camera, their pixels (COLMAP's convention)
    with Gaussian noise, a share replaced by random pixels."""
    rng = np.random.default_rng(seed)
    R, t = rotation(rng), rng.uniform(-3, 3, 3)
    px = np.stack([rng.uniform(0, w, n), rng.uniform(0, h, n)], 1)
    depth = rng.uniform(3, 10, n)
    cam = np.stack([(px[:, 0] - w / 2) / f * depth, (px[:, 1] - h / 2) / f * depth, depth], 1)
    world = (cam - t) @ R  # R^T (x - t)
    obs = px + rng.normal(0, noise, px.shape)
    bad = rng.random(n) < outliers
    obs[bad] = np.stack([rng.uniform(0, w, bad.sum()), rng.uniform(0, h, bad.sum())], 1)
    camera = {"model": "SIMPLE_PINHOLE", "width": w, "height": h, "params": [f, w / 2, h / 2]}
    return obs, world, camera, R, t, ~bad


def angle(Ra, Rb):
    return np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


def test_absolute_pose_finds_the_truth():
    for seed in range(5):
        p2, p3, camera, R, t, inl = scene(seed)
        r = geometry.absolute_pose(p2, p3, camera, seed=seed)
        assert r is not None
        assert angle(r["R"], R) < 0.3
        centre, truth = -r["R"].T @ r["t"], -R.T @ t
        assert np.linalg.norm(centre - truth) < 0.05
        assert (r["inliers"] == inl).mean() > 0.95
        assert r["num_inliers"] == r["inliers"].sum()
        # The quaternion is R's, w >= 0.
        w, x, y, z = r["qvec"]
        assert w >= 0 and abs(np.linalg.norm(r["qvec"]) - 1) < 1e-12
        assert abs(2 * (x * y - w * z) - r["R"][0, 1]) < 1e-9


def test_absolute_pose_refuses_what_means_nothing():
    p2, p3, camera, *_ = scene(0, n=20)
    assert geometry.absolute_pose(p2[:3], p3[:3], camera) is None
    with pytest.raises(ValueError, match="points"):
        geometry.absolute_pose(p2[:5], p3[:6], camera)
    with pytest.raises(ValueError, match="OPENCV_FISHEYE"):
        geometry.absolute_pose(p2, p3, {"model": "OPENCV_FISHEYE", "width": 640,
                                        "height": 480, "params": [1.0] * 8})
    with pytest.raises(ValueError, match="parameters"):
        geometry.absolute_pose(p2, p3, {"model": "PINHOLE", "width": 640, "height": 480,
                                        "params": [1.0, 2.0]})
    with pytest.raises(ValueError, match="threshold"):
        geometry.absolute_pose(p2, p3, camera, threshold=0)
    with pytest.raises(ValueError, match="NaN"):
        geometry.absolute_pose(np.full((5, 2), np.nan), p3[:5], camera)
    with pytest.raises(ValueError, match="camera lacks"):
        geometry.absolute_pose(p2, p3, {"model": "PINHOLE"})


def test_absolute_pose_agrees_with_pycolmap():
    pycolmap = pytest.importorskip("pycolmap")
    for seed in range(3):
        p2, p3, camera, R, t, _ = scene(10 + seed, outliers=0.5)
        ours = geometry.absolute_pose(p2, p3, camera, seed=seed)
        cam = pycolmap.Camera(model=camera["model"], width=camera["width"],
                              height=camera["height"], params=camera["params"])
        theirs = pycolmap.estimate_and_refine_absolute_pose(p2, p3, cam)
        Rt = theirs["cam_from_world"].rotation.matrix()
        assert angle(ours["R"], Rt) < 0.2
        agree = (ours["inliers"] == np.asarray(theirs["inlier_mask"])).mean()
        assert agree > 0.97


def test_models_round_trip_through_pycolmap(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    src = tmp_path / "txt"
    src.mkdir()
    (src / "cameras.txt").write_text(
        "1 SIMPLE_RADIAL 640 480 500.5 320 240 -0.01\n"
        "2 OPENCV 800 600 600 601 400 300 0.1 -0.01 0.0001 0.0002\n")
    (src / "images.txt").write_text(
        "# a comment\n"
        "1 0.9950041652780258 0 0.09983341664682815 0 0.1 -0.2 0.3333 1 a.jpg\n"
        "10.5 21.25 3 11 12 -1\n"
        "2 1 0 0 0 0.2 -0.2 0.5 2 sub/b.png\n"
        "10.6 22.25 3 7.5 8.5 4\n")
    (src / "points3D.txt").write_text("3 0 1 -2.5 0 7 255 0.1 1 0 2 0\n4 1.5 2 3 1 2 3 0.5 2 1\n")
    ref = pycolmap.Reconstruction(str(src))
    written = tmp_path / "pycolmap-bin"
    written.mkdir()
    ref.write_binary(str(written))  # with rigs.bin and frames.bin, which we do not need
    for fmt in ["bin", "txt"]:
        ours = tmp_path / f"ours-{fmt}"
        assert clustergnn.colmap.convert_model(written, ours, fmt) == (2, 2, 2)
        back = pycolmap.Reconstruction(str(ours))
        assert back.num_images() == 2 and back.num_points3D() == 2
        for cid, c in ref.cameras.items():
            d = back.cameras[cid]
            assert (d.model, d.width, d.height) == (c.model, c.width, c.height)
            np.testing.assert_array_equal(d.params, c.params)
        for iid, im in ref.images.items():
            jm = back.images[iid]
            assert jm.name == im.name and jm.camera_id == im.camera_id
            np.testing.assert_allclose(jm.cam_from_world().matrix(),
                                       im.cam_from_world().matrix(), atol=1e-15)
            assert [(tuple(p.xy), p.point3D_id) for p in jm.points2D] == \
                   [(tuple(p.xy), p.point3D_id) for p in im.points2D]
        for pid, p in ref.points3D.items():
            q = back.points3D[pid]
            np.testing.assert_array_equal(q.xyz, p.xyz)
            np.testing.assert_array_equal(q.color, p.color)
            assert sorted((e.image_id, e.point2D_idx) for e in q.track.elements) == \
                   sorted((e.image_id, e.point2D_idx) for e in p.track.elements)
    # A model whose 2-D point names a missing 3-D point is refused by name.
    bad = tmp_path / "bad"
    bad.mkdir()
    for n in ["cameras.txt", "images.txt"]:
        (bad / n).write_text((src / n).read_text())
    (bad / "points3D.txt").write_text("3 0 1 -2.5 0 7 255 0.1 1 0 2 0\n")
    with pytest.raises(ValueError, match="3-D point 4"):
        clustergnn.colmap.convert_model(bad, tmp_path / "x", "bin")
    with pytest.raises(ValueError, match="not a COLMAP sparse model"):
        clustergnn.colmap.convert_model(tmp_path, tmp_path / "y", "bin")
