"""clustergnn.distributed on a LocalCluster of 2 worker processes: the results are the
single-process run's, byte for byte; a worker killed mid-run (SIGKILL) costs nothing but time;
a rerun resumes."""
import json
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

import clustergnn
from clustergnn import _clustergnn

distributed = pytest.importorskip("dask.distributed")
import clustergnn.distributed  # noqa: E402

from test_api import BIN, write_png  # noqa: E402


def scene(seed, w=420, h=320):
    """A procedural scene: a smooth field with random discs and boxes (seeded)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    v = 110 + 40 * np.sin(x / (20 + seed)) * np.cos(y / (31 + seed))
    for _ in range(160):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        rx, ry = rng.uniform(3, 16, size=2)
        inside = (((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2 <= 1) if rng.random() < 0.6 else (
            (abs(x - cx) <= rx) & (abs(y - cy) <= ry))
        v[inside] = rng.uniform(0, 255)
    return np.clip(v, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """20 images: 5 scenes of 4 overlapping views (crops)."""
    d = tmp_path_factory.mktemp("collection")
    for s in range(5):
        img = scene(s)
        for k, (x0, y0) in enumerate([(0, 0), (40, 20), (80, 40), (100, 70)]):
            write_png(d / f"s{s}_v{k}.png", img[y0:y0 + 240, x0:x0 + 320])
    return d


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as c, distributed.Client(c) as client:
        yield c, client


OPTS = dict(features="sift", max_keypoints=512)


def results(out):
    """Every pair file of a run: name -> bytes."""
    return {p.name: p.read_bytes() for p in sorted((out / "matches").glob("*.json"))}


def single_process(images, out, matcher="nn"):
    m = _clustergnn.RawMatcher(matcher)
    e = _clustergnn.RawExtractor(**OPTS)
    return _clustergnn.match_collection(e, str(images), str(out), m, pairs="exhaustive")


def test_results_equal_the_single_process_run(images, cluster, tmp_path):
    _, client = cluster
    done, skipped = single_process(images, tmp_path / "one")
    assert (done, skipped) == (190, 0)
    s = clustergnn.distributed.match_pairs(client, images, "exhaustive", tmp_path / "dask",
                                           matcher="nn", **OPTS)
    assert s["pairs"] == 190 and s["images"] == 20
    assert s["extracted"] == 20, "each image extracted once, before matching"
    assert (s["matched"], s["skipped"]) == (190, 0)
    one, dask = results(tmp_path / "one"), results(tmp_path / "dask")
    assert len(one) == 190 and one == dask
    # The CLI's match-pairs writes the same files.
    if BIN.exists():
        subprocess.run([str(BIN), "match-pairs", "--images", str(images), "--exhaustive",
                        "--features", "sift", "--matcher", "nn", "--max-keypoints", "512", "--out",
                        str(tmp_path / "cli")], check=True, capture_output=True)
        assert results(tmp_path / "cli") == one
    # Features were not extracted again by the matching tasks.
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "dask" / "features").iterdir()}
    again = clustergnn.distributed.match_pairs(client, images, "exhaustive", tmp_path / "dask",
                                               matcher="nn", **OPTS)
    assert (again["extracted"], again["matched"], again["skipped"]) == (0, 0, 190)
    after = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "dask" / "features").iterdir()}
    assert before == after


def test_a_pair_list_and_retrieval(images, cluster, tmp_path):
    _, client = cluster
    pairs = [("s0_v0.png", "s0_v1.png"), ("s1_v2.png", "s1_v0.png"), ("s2_v0.png", "s3_v0.png")]
    s = clustergnn.distributed.match_pairs(client, images, pairs, tmp_path / "list",
                                           matcher="nn", **OPTS)
    assert (s["pairs"], s["images"], s["matched"]) == (3, 6, 3)
    assert sorted(results(tmp_path / "list")) == sorted(f"{a}__{b}.json" for a, b in pairs)
    with pytest.raises(ValueError, match="another pair list"):
        clustergnn.distributed.match_pairs(client, images, pairs[:2], tmp_path / "list",
                                           matcher="nn", **OPTS)
    # Retrieval with the shipped SIFT vocabulary: each view's 3 nearest are mostly its scene's.
    r = clustergnn.distributed.match_pairs(client, images, "retrieval:3", tmp_path / "retr",
                                           matcher="nn", **OPTS)
    assert r["extracted"] == 20 and r["pairs"] == r["matched"] > 0
    chosen = [line.split() for line in
              (tmp_path / "retr" / "pairs-retrieval.txt").read_text().splitlines()]
    same = sum(a[:2] == b[:2] for a, b in chosen)
    assert same >= 0.8 * 30, f"{same} of {len(chosen)} retrieval pairs within a scene"


def test_a_killed_worker_costs_nothing_but_time(images, cluster, tmp_path):
    c, client = cluster
    # A slower matcher (the shipped model), so that the run is under way when a worker dies.
    ref = tmp_path / "one"
    single_process(images, ref, matcher="clustergnn-sift")
    out = tmp_path / "killed"
    box = {}

    def run():
        try:
            box["summary"] = clustergnn.distributed.match_pairs(
                client, images, "exhaustive", out, matcher="clustergnn-sift", shards=8, **OPTS)
        except BaseException as e:  # noqa: BLE001 - reported by the assertion below
            box["error"] = e

    t = threading.Thread(target=run)
    t.start()
    pids = client.run(os.getpid)
    victim = sorted(pids.values())[0]
    deadline = time.time() + 300
    while time.time() < deadline:
        n = len(list((out / "matches").glob("*.json"))) if (out / "matches").exists() else 0
        if n >= 40:
            break
        time.sleep(0.05)
    assert 40 <= n < 190, f"{n} pairs done when the worker was to be killed"
    os.kill(victim, signal.SIGKILL)
    t.join(600)
    assert not t.is_alive()
    assert "error" not in box, box.get("error")
    s = box["summary"]
    # Every pair accounted once by the tasks that finished (the dead worker's tasks, finished
    # or not, were rerun and skipped what it had written), and every file whole and equal.
    assert s["matched"] + s["skipped"] == 190
    got = results(out)
    assert got == results(ref)
    for name, data in got.items():
        r = json.loads(data)
        assert f"{r['image0']}__{r['image1']}.json" == name
        assert len(r["matches"]) == len(r["scores"])
    # Hidden temporary files, if any, are the dead worker's (never a result, removed by the
    # next run on this machine).
    tmps = [p.name for p in (out / "matches").iterdir() if p.name.startswith(".")]
    assert all(f".tmp{victim}-" in n for n in tmps), tmps
    assert victim not in client.run(os.getpid).values()
