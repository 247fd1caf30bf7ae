"""The Python package against the library: round trips on procedural images, the numpy results
equal to the CLI's JSON for the same pair, clear ValueErrors for malformed arrays."""
import json
import math
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

import clustergnn

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "clustergnn"


def texture(w=240, h=180, shift=0.0):
    """A smooth procedural texture (as the Rust tests'), shifted right by ``shift`` px."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    x = x - shift
    v = (127 + 60 * np.sin(x * 0.21) * np.cos(y * 0.17)
         + 60 * np.sin(np.sin(x * 0.05 + y * 0.09) * 3))
    return np.clip(v, 0, 255).astype(np.uint8)


def write_png(path, a):
    """A grayscale (H, W) or RGB (H, W, 3) uint8 PNG written with zlib only (no imaging
    package needed)."""
    import struct
    import zlib

    h, w = a.shape[:2]
    colour = 2 if a.ndim == 3 else 0
    raw = b"".join(b"\0" + a[r].tobytes() for r in range(h))

    def chunk(kind, data):
        c = struct.pack(">I", len(data)) + kind + data
        return c + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    Path(path).write_bytes(png)


def test_extract_gives_lightglue_style_arrays():
    f = clustergnn.extract(texture(), features="sift", max_keypoints=300)
    n = len(f["keypoints"])
    assert 50 < n <= 300
    assert f["keypoints"].shape == (n, 2) and f["keypoints"].dtype == np.float32
    assert f["scores"].shape == (n,)
    assert f["descriptors"].shape == (n, 128) and f["descriptors"].dtype == np.float32
    assert list(f["image_size"]) == [240, 180]
    assert (f["keypoints"][:, 0] >= -0.5).all() and (f["keypoints"][:, 0] < 240).all()
    # The same pixels as uint8, as floats in [0, 255] and in [0, 1], and as RGB: one result.
    g = clustergnn.extract(texture().astype(np.float32), features="sift", max_keypoints=300)
    np.testing.assert_array_equal(f["keypoints"], g["keypoints"])
    rgb = np.repeat(texture()[..., None], 3, axis=2)
    c = clustergnn.extract(rgb, features="sift", max_keypoints=300)
    np.testing.assert_allclose(f["keypoints"], c["keypoints"], atol=1e-3)


def test_an_extractor_built_once_gives_extracts_results_for_every_image(tmp_path):
    e = clustergnn.Extractor("sift", max_keypoints=150, contrast_threshold=0.02)
    assert e.name == "sift" and repr(e) == "Extractor('sift')"
    p = tmp_path / "a.png"
    write_png(p, texture(shift=3.0))
    for image in (texture(), texture(shift=7.5), p):
        want = clustergnn.extract(image, features="sift", max_keypoints=150, contrast_threshold=0.02)
        got = e(image)
        for k in ("keypoints", "scores", "descriptors", "image_size"):
            np.testing.assert_array_equal(got[k], want[k])
    # The settings are its own: another max_keypoints gives other features.
    assert len(clustergnn.Extractor("sift", max_keypoints=40)(texture())["keypoints"]) == 40
    # Bad settings fail when it is built, before any image.
    with pytest.raises(ValueError, match="unknown features `orb`"):
        clustergnn.Extractor("orb")
    with pytest.raises(ValueError, match="option of SIFT"):
        clustergnn.Extractor("disk", contrast_threshold=0.02)


def test_a_path_and_its_pixels_give_the_same_features(tmp_path):
    p = tmp_path / "a.png"
    write_png(p, texture())
    a = clustergnn.extract(p, features="sift", max_keypoints=200)
    b = clustergnn.extract(texture(), features="sift", max_keypoints=200)
    np.testing.assert_array_equal(a["keypoints"], b["keypoints"])
    np.testing.assert_array_equal(a["descriptors"], b["descriptors"])


def test_colour_arrays_give_the_features_of_the_colour_file(tmp_path):
    # Three different channels: DISK sees the colours (as from the file), SIFT the gray.
    rgb = np.stack([texture(), texture(shift=3.0), texture(shift=-5.0)], axis=2)
    p = tmp_path / "c.png"
    write_png(p, rgb)
    try:
        a = clustergnn.extract(p, features="disk", max_keypoints=200)
    except (ValueError, OSError, RuntimeError) as e:
        pytest.skip(f"DISK weights absent (scripts/fetch-weights.sh): {e}")
    b = clustergnn.extract(rgb, features="disk", max_keypoints=200)
    np.testing.assert_array_equal(a["keypoints"], b["keypoints"])
    gray = clustergnn.extract(rgb.mean(axis=2).astype(np.uint8), features="disk",
                              max_keypoints=200)
    assert not np.array_equal(gray["keypoints"], b["keypoints"])
    # SIFT on the colour array: the gray of OpenCV's weights.
    w = np.array([4899, 9617, 1868]) / 16384
    s0 = clustergnn.extract(rgb, features="sift", max_keypoints=200)
    s1 = clustergnn.extract((rgb @ w).astype(np.float32), features="sift", max_keypoints=200)
    np.testing.assert_allclose(s0["keypoints"], s1["keypoints"], atol=1e-3)


def test_matching_a_shifted_image_recovers_the_shift():
    f0 = clustergnn.extract(texture(), features="sift", max_keypoints=400)
    f1 = clustergnn.extract(texture(shift=7.0), features="sift", max_keypoints=400)
    for name in ["nn", "clustergnn-sift"]:
        out = clustergnn.Matcher(name)(f0, f1)
        m = out["matches"]
        assert m.dtype == np.int64 and m.shape[1] == 2 and len(m) > 20, name
        assert out["scores"].shape == (len(m),)
        assert out["matches0"].shape == (len(f0["keypoints"]),)
        assert ((out["matches0"] == -1) | (out["matches0"] >= 0)).all()
        np.testing.assert_array_equal(out["matches0"][m[:, 0]], m[:, 1])
        d = f1["keypoints"][m[:, 1]] - f0["keypoints"][m[:, 0]]
        good = (np.abs(d[:, 0] - 7.0) < 1.5) & (np.abs(d[:, 1]) < 1.5)
        assert good.mean() > 0.8, (name, good.mean())
        H, inl = clustergnn.geometry.find_homography(f0["keypoints"][m[:, 0]],
                                                     f1["keypoints"][m[:, 1]])
        assert abs(H[0, 2] - 7.0) < 0.5 and inl.dtype == np.bool_


@pytest.mark.skipif(not BIN.exists(), reason="needs target/release/clustergnn (cargo build --release)")
def test_numpy_results_equal_the_cli_json(tmp_path):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    write_png(a, texture())
    write_png(b, texture(shift=5.0))
    out = tmp_path / "m.json"
    subprocess.run([str(BIN), "match", str(a), str(b), "--out", str(out),
                    "--max-keypoints", "500"], check=True, capture_output=True)
    cli = json.loads(out.read_text())
    # Nothing named on either side: the one default pipeline (ALIKED-N16 + clustergnn-aliked).
    assert clustergnn.DEFAULT_FEATURES == "aliked"
    assert clustergnn.Matcher().name == clustergnn.DEFAULT_MATCHER == "clustergnn-aliked"
    f0 = clustergnn.extract(a, max_keypoints=500)
    f1 = clustergnn.extract(b, max_keypoints=500)
    np.testing.assert_allclose(f0["keypoints"], np.array(cli["keypoints0"], dtype=np.float32))
    np.testing.assert_allclose(f1["keypoints"], np.array(cli["keypoints1"], dtype=np.float32))
    py = clustergnn.Matcher()(f0, f1)
    np.testing.assert_array_equal(py["matches"], np.array(cli["matches"]).reshape(-1, 2))
    np.testing.assert_allclose(py["scores"], np.array(cli["scores"], dtype=np.float32),
                               rtol=1e-6)


def test_essential_and_fundamental_of_a_synthetic_scene():
    rng = np.random.default_rng(3)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    a = 0.1
    R = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    t = np.array([1.0, 0.1, 0.05])
    X = np.c_[rng.uniform(-2, 2, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(3, 8, 200)]
    Y = X @ R.T + t

    def project(P):
        q = P @ K.T
        return q[:, :2] / q[:, 2:] + rng.normal(0, 0.3, (len(P), 2))

    p0, p1 = project(X), project(Y)
    p1[:40] = rng.uniform(0, 640, (40, 2))
    E, R_est, t_est, inl = clustergnn.geometry.find_essential(p0, p1, K, K)
    ang = math.degrees(math.acos(np.clip((np.trace(R.T @ R_est) - 1) / 2, -1, 1)))
    assert ang < 0.5
    assert abs(np.dot(t_est, t / np.linalg.norm(t))) > 0.999
    assert inl[40:].mean() > 0.9 and inl[:40].mean() < 0.2
    F, finl = clustergnn.geometry.find_fundamental(p0, p1)
    assert F.shape == (3, 3) and finl[40:].mean() > 0.9
    # The same seed gives the same model.
    again = clustergnn.geometry.find_essential(p0, p1, K, K)
    np.testing.assert_array_equal(again[1], R_est)
    # Too few points: no model, no exception.
    assert clustergnn.geometry.find_essential(p0[:4], p1[:4], K, K) is None


@pytest.mark.parametrize("bad, message", [
    ({"keypoints": np.zeros((5, 3), np.float32), "descriptors": np.zeros((5, 128), np.float32)},
     "keypoints"),
    ({"keypoints": np.zeros((5, 2), np.float32), "descriptors": np.zeros((4, 128), np.float32)},
     "descriptors"),
    ({"keypoints": np.full((5, 2), np.nan, np.float32),
      "descriptors": np.zeros((5, 128), np.float32)}, "NaN"),
    ({"keypoints": np.array([["a", "b"]] * 5), "descriptors": np.zeros((5, 128), np.float32)},
     "dtype"),
    ({"keypoints": np.zeros((5, 2), np.float32), "descriptors": np.zeros((5, 64), np.float32)},
     "128"),
    ({"descriptors": np.zeros((5, 128), np.float32)}, "lack keypoints"),
    ("not features", "dict"),
])
def test_malformed_features_raise_value_error(bad, message):
    good = clustergnn.extract(texture(), features="sift", max_keypoints=50)
    m = clustergnn.Matcher("clustergnn-sift")
    with pytest.raises(ValueError, match=message):
        m(bad, good)


def test_the_sift_contrast_threshold_reaches_the_detector(tmp_path):
    # Faint seeded noise on the texture: low-contrast extrema for the threshold to keep.
    noise = np.random.default_rng(0).normal(0, 4, (300, 400))
    img = np.clip(texture(400, 300) + noise, 0, 255).astype(np.uint8)
    counts = {t: len(clustergnn.extract(img, features="sift", max_keypoints=100000, contrast_threshold=t)
                     ["keypoints"]) for t in (0.01, None, 0.08)}
    assert counts[0.01] > counts[None] > counts[0.08], counts
    p = tmp_path / "a.png"
    write_png(p, img)
    f = clustergnn.extract(p, features="sift", max_keypoints=100000, contrast_threshold=0.01)
    assert len(f["keypoints"]) == counts[0.01]
    for bad in (0.0, -1.0, 2.0, float("nan")):
        with pytest.raises(ValueError, match="contrast threshold"):
            clustergnn.extract(img, features="sift", contrast_threshold=bad)
    with pytest.raises(ValueError, match="option of SIFT"):
        clustergnn.extract(img, features="disk", contrast_threshold=0.02)


def test_bad_arguments_raise_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown features"):
        clustergnn.extract(texture(), features="orb")
    with pytest.raises(ValueError, match="shape"):
        clustergnn.extract(np.zeros((4, 4, 4, 4), np.uint8))
    with pytest.raises(ValueError, match="NaN"):
        clustergnn.extract(np.full((40, 40), np.nan, np.float32))
    with pytest.raises(ValueError, match="keypoint"):
        clustergnn.extract(texture(), max_keypoints=0)
    with pytest.raises(OSError, match="missing.png"):
        clustergnn.extract(tmp_path / "missing.png")
    with pytest.raises(ValueError):
        clustergnn.Matcher("no-such-matcher")
    with pytest.raises(ValueError, match="ratio"):
        clustergnn.Matcher("nn", ratio=float("nan"))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        clustergnn.geometry.find_homography(np.zeros((10, 3)), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="NaN"):
        clustergnn.geometry.find_homography(np.full((10, 2), np.nan), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="intrinsics"):
        clustergnn.geometry.find_essential(np.zeros((10, 2)), np.zeros((10, 2)),
                                           np.zeros((3, 3)), np.eye(3))
    with pytest.raises(ValueError, match="estimator"):
        clustergnn.geometry.find_homography(np.zeros((10, 2)), np.zeros((10, 2)),
                                            estimator="magsac")


def test_threads_run_in_parallel_without_errors():
    # The GIL is released: four threads extracting at once give the single-thread result.
    img = texture()
    want = clustergnn.extract(img, features="sift", max_keypoints=200)["keypoints"]
    got = [None] * 4

    def work(i):
        got[i] = clustergnn.extract(img, features="sift", max_keypoints=200)["keypoints"]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for g in got:
        np.testing.assert_array_equal(g, want)


def test_reduced_decoding_keeps_the_full_image_s_pixels():
    # A 203 x 130 JPEG at a 96 px working size: decoded at 1/2 (its 1/4 would be under 96 px).
    jpg = ROOT / "tests" / "fixtures" / "jpeg" / "420-large.jpg"
    exact = clustergnn.Extractor("aliked", resize=96, max_keypoints=100)(jpg)
    reduced = clustergnn.Extractor("aliked", resize=96, max_keypoints=100, reduced_decode=True)(jpg)
    assert list(reduced["image_size"]) == list(exact["image_size"]) == [203, 130]
    k = reduced["keypoints"]
    assert len(k) > 10 and not np.array_equal(k, exact["keypoints"])
    assert (k[:, 0] > -1).all() and (k[:, 0] < 203).all() and (k[:, 1] < 130).all()
    with pytest.raises(ValueError, match="option of DISK and ALIKED"):
        clustergnn.Extractor("sift", reduced_decode=True)


def test_a_matcher_refuses_features_it_was_not_trained_on():
    aliked = clustergnn.extract(texture(), max_keypoints=200)
    sift = clustergnn.extract(texture(shift=5.0), features="sift", max_keypoints=200)
    assert aliked["extractor"] == clustergnn.DEFAULT_FEATURES
    m = clustergnn.Matcher("clustergnn-sift")
    assert m.trained_on == "sift"
    with pytest.raises(ValueError, match="image 0: `clustergnn-sift` was trained on sift"):
        m(aliked, aliked)
    with pytest.raises(ValueError, match="image 1: .*trained on sift"):
        m(sift, aliked)
    # Features of unknown origin: a trained matcher cannot check them, so it asks.
    unnamed = {k: v for k, v in sift.items() if k != "extractor"}
    with pytest.raises(ValueError, match="add 'extractor': 'sift'"):
        m(unnamed, sift)
    assert len(m(dict(unnamed, extractor="sift"), sift)["matches"]) > 20
    # A matcher of any features takes them all.
    assert clustergnn.Matcher("nn").trained_on is None
    clustergnn.Matcher("nn")(aliked, unnamed)
    # Also features of an extractor the library does not have (hloc's SuperPoint, named on the
    # way in), which a trained matcher refuses.
    other = dict(unnamed, extractor="superpoint")
    clustergnn.Matcher("nn")(other, sift)
    with pytest.raises(ValueError, match="these are superpoint's"):
        m(other, sift)


def test_match_images_with_rotations_equals_the_cli_and_finds_a_half_turn(tmp_path):
    """``match_images(rotations=4)`` on a pair whose second image is turned by half a turn:
    the turn and the matches are the CLI's ``match --rotations 4``; image 1's keypoints are in
    the turned file's pixels; upright only finds fewer matches; a bad count is a ValueError."""
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    write_png(a, texture())
    write_png(b, np.ascontiguousarray(np.rot90(texture(shift=5.0), 2)))
    out = tmp_path / "m.json"
    subprocess.run([str(BIN), "match", str(a), str(b), "--out", str(out), "--max-keypoints",
                    "500", "--rotations", "4"], check=True, capture_output=True)
    cli = json.loads(out.read_text())
    r = clustergnn.match_images(a, b, rotations=4, max_keypoints=500)
    assert r["turn_degrees"] == cli["turn_degrees"] == 180.0
    np.testing.assert_array_equal(r["matches"], np.array(cli["matches"]).reshape(-1, 2))
    np.testing.assert_allclose(r["features1"]["keypoints"],
                               np.array(cli["keypoints1"], dtype=np.float32))
    # The shift is 5 px right in the upright image: 5 px left in the half-turned file.
    k0 = r["features0"]["keypoints"][r["matches"][:, 0]]
    k1 = r["features1"]["keypoints"][r["matches"][:, 1]]
    w, h = 240, 180
    back = np.stack([w - 1 - k1[:, 0], h - 1 - k1[:, 1]], axis=1)
    good = np.linalg.norm(back - (k0 + [5.0, 0.0]), axis=1) < 2.0
    assert len(good) > 50 and good.mean() > 0.8, (len(good), good.mean())
    upright = clustergnn.match_images(a, b, max_keypoints=500)
    assert upright["turn_degrees"] == 0.0 and len(upright["matches"]) < len(r["matches"])
    with pytest.raises(ValueError, match="rotations must be in"):
        clustergnn.match_images(a, b, rotations=0)
