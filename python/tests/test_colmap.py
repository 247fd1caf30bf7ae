"""clustergnn.colmap: our keypoints and matches land in a pycolmap database as COLMAP reads
them (pixel centres at +0.5, one match row per pair), and a second run into the same folder is
refused."""
import numpy as np
import pytest

import clustergnn
import clustergnn.colmap

pycolmap = pytest.importorskip("pycolmap")

from test_api import texture, write_png  # noqa: E402


def test_features_and_matches_reach_the_database(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for k, shift in enumerate([0.0, 6.0, 12.0]):
        write_png(images / f"{k}.png", texture(shift=shift))
    out = tmp_path / "out"
    clustergnn.colmap.reconstruct(images, out, matcher="nn", max_keypoints=300)
    db = pycolmap.Database.open(out / "database.db")
    assert db.num_images() == 3
    f = {n: clustergnn.extract(images / n, max_keypoints=300) for n in ["0.png", "1.png"]}
    id0 = db.read_image_with_name("0.png").image_id
    id1 = db.read_image_with_name("1.png").image_id
    kp = db.read_keypoints(id0)
    np.testing.assert_allclose(kp[:, :2], f["0.png"]["keypoints"] + 0.5, atol=1e-4)
    ours = clustergnn.Matcher("nn")(f["0.png"], f["1.png"])["matches"]
    stored = db.read_matches(id0, id1)
    assert len(stored) == len(ours) > 20
    np.testing.assert_array_equal(np.sort(stored[:, 0]), np.sort(ours[:, 0]))
    assert db.num_matched_image_pairs() == 3
    db.close()
    with pytest.raises(FileExistsError):
        clustergnn.colmap.reconstruct(images, out, matcher="nn")
    with pytest.raises(ValueError, match="two"):
        clustergnn.colmap.reconstruct(tmp_path / "out" / "sparse", tmp_path / "x")
