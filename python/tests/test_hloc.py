"""hloc's h5 layout: what we write reads back with h5py as hloc reads it, and back into our
matchers."""
import numpy as np
import pytest

import clustergnn
from clustergnn import hloc

h5py = pytest.importorskip("h5py")

from test_api import texture  # noqa: E402


def test_features_and_matches_files_have_hlocs_layout(tmp_path):
    f0 = clustergnn.extract(texture(), max_keypoints=300)
    f1 = clustergnn.extract(texture(shift=6.0), max_keypoints=300)
    feats = tmp_path / "features.h5"
    hloc.write_features(feats, {"scene/a.png": f0, "scene/b.png": f1})
    with h5py.File(feats, "r") as f:
        g = f["scene/a.png"]  # names with / nest, as hloc's create_group(name)
        assert g["keypoints"].shape == (len(f0["keypoints"]), 2)
        assert g["keypoints"].dtype == np.float16
        assert g["descriptors"].shape == (128, len(f0["keypoints"]))  # (D, N)
        assert g["scores"].shape == (len(f0["keypoints"]),)
        assert list(g["image_size"][()]) == [240, 180]
    back = hloc.read_features(feats, "scene/a.png")
    np.testing.assert_allclose(back["keypoints"], f0["keypoints"], rtol=1e-3, atol=0.07)
    np.testing.assert_allclose(back["descriptors"], f0["descriptors"], atol=1e-3)
    # Matching hloc-stored features works as on ours.
    matches = tmp_path / "matches.h5"
    hloc.match_pairs(feats, [("scene/a.png", "scene/b.png")], matches, matcher="nn")
    with h5py.File(matches, "r") as f:
        g = f["scene-a.png/scene-b.png"]  # hloc's names_to_pair
        assert g["matches0"].dtype == np.int16 and g["matching_scores0"].dtype == np.float16
        m0 = g["matches0"][()]
        assert m0.shape == (len(back["keypoints"]),) and (m0 >= -1).all()
    m, s = hloc.read_matches(matches, "scene/a.png", "scene/b.png")
    assert len(m) > 20 and len(s) == len(m)
    d = f1["keypoints"][m[:, 1]] - f0["keypoints"][m[:, 0]]
    assert (np.abs(d[:, 0] - 6.0) < 1.5).mean() > 0.8
    # The reversed order reads the same pairs, swapped.
    r, _ = hloc.read_matches(matches, "scene/b.png", "scene/a.png")
    np.testing.assert_array_equal(r, m[:, ::-1])
    # Existing groups are refused without overwrite, and the file is left as it was.
    before = matches.read_bytes()
    with pytest.raises(ValueError, match="exist"):
        hloc.match_pairs(feats, [("scene/a.png", "scene/b.png")], matches, matcher="nn")
    assert matches.read_bytes() == before
    hloc.match_pairs(feats, [("scene/a.png", "scene/b.png")], matches, matcher="nn",
                     overwrite=True)
    with pytest.raises(KeyError):
        hloc.read_matches(matches, "scene/a.png", "scene/c.png")


def test_features_name_their_extractor_and_matchers_refuse_anothers(tmp_path):
    f0 = clustergnn.extract(texture(), features="sift", max_keypoints=200)
    f1 = clustergnn.extract(texture(shift=6.0), features="sift", max_keypoints=200)
    assert f0["extractor"] == "sift"
    feats = tmp_path / "features.h5"
    hloc.write_features(feats, {"a.png": f0, "b.png": f1})
    assert hloc.read_features(feats, "a.png")["extractor"] == "sift"
    with pytest.raises(ValueError, match="made by sift, not disk"):
        hloc.read_features(feats, "a.png", features="disk")
    # A file of hloc's own does not say: the extractor is named on the way in.
    plain = tmp_path / "hloc.h5"
    hloc.write_features(plain, {n: {k: v for k, v in f.items() if k != "extractor"}
                                for n, f in [("a.png", f0), ("b.png", f1)]})
    assert "extractor" not in hloc.read_features(plain, "a.png")
    matches = tmp_path / "m.h5"
    with pytest.raises(ValueError, match="do not say which extractor"):
        hloc.match_pairs(plain, [("a.png", "b.png")], matches, matcher="clustergnn-sift")
    assert not matches.exists()
    hloc.match_pairs(plain, [("a.png", "b.png")], matches, matcher="clustergnn-sift",
                     features="sift")
    assert len(hloc.read_matches(matches, "a.png", "b.png")[0]) > 20
    # A pairs file with extra columns is refused, as match-pairs refuses it.
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png 0.93\n")
    with pytest.raises(ValueError, match="line 1.*not 3 fields"):
        hloc.match_pairs(feats, pairs, tmp_path / "m2.h5", matcher="nn")
