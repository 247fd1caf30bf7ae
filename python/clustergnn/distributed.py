"""Matching a collection on a Dask cluster (``dask.distributed``).

    from dask.distributed import Client
    import clustergnn.distributed
    client = Client("tcp://scheduler:8786")          # or Client(LocalCluster(...))
    summary = clustergnn.distributed.match_pairs(
        client, "images/", "retrieval:20", "out/", features="sift", matcher="clustergnn-sift")

``out`` must be a folder every worker sees at the same path (a shared file system). The run has
the layout and semantics of ``clustergnn match-pairs``:

1. The pairs are resolved once on the client (``exhaustive``, ``sequential:W``, a pairs file
   or a list of (name0, name1); ``retrieval:K`` first extracts every image's features on the
   workers, then chooses the pairs from their global descriptors and writes
   ``out/pairs-retrieval.txt``).
2. Each image that a pair needs is extracted once, by one task, into ``out/features/``.
3. The pairs are split into ``shards`` shards by the CLI's ``--shard I/N`` rule (pair index
   modulo N); each shard is a task that matches the pairs without a result in
   ``out/matches/``. Every result is written atomically (a temporary file renamed), so a
   killed worker leaves no half file; Dask reruns its task elsewhere, and the rerun skips the
   pairs already written. Rerunning the whole call resumes the same way.

The results are the files ``clustergnn match-pairs`` writes for the same input, byte for byte.
"""
import functools
import os
from pathlib import Path

from . import _clustergnn

__all__ = ["match_pairs"]


@functools.lru_cache(maxsize=4)
def _matcher(name, ratio, threshold, dense):
    # One load per worker process and settings, not per task.
    return _clustergnn.RawMatcher(name, ratio=ratio, threshold=threshold, dense=dense)


@functools.lru_cache(maxsize=4)
def _extractor(features):
    # One per worker process and settings (DISK and ALIKED load their networks).
    return _clustergnn.RawExtractor(**dict(features))


@functools.lru_cache(maxsize=1)
def _worker_setup():
    # Once per worker process: the allocator settings of the CLI. Dask's nanny starts workers
    # with MALLOC_TRIM_THRESHOLD_=65536, under which the library's many short-lived tensor
    # buffers are mapped and unmapped again and again (scripts/bench_dask.py: a 1-worker
    # cluster ran at 0.68x of one process before this).
    return _clustergnn.tune_allocator()


def _extract_task(images, out, names, features):
    _worker_setup()
    return _clustergnn.extract_collection(_extractor(features), images, out, list(names))


def _match_task(images, out, pairs, shard, shards, matcher, features, vocabulary, rotations=1):
    _worker_setup()
    m = _matcher(*matcher)
    done, skipped = _clustergnn.match_collection(
        _extractor(features), images, out, m, pairs=pairs, shard=(shard, shards),
        vocabulary=vocabulary, rotations=rotations)
    return {"shard": shard, "matched": done, "skipped": skipped, "pid": os.getpid()}


def _write_pairs_file(out, pairs):
    """A list of pairs as ``out/pairs.txt`` (atomically); an existing, different list is
    refused, since the shards index the pairs by position."""
    text = "".join(f"{a} {b}\n" for a, b in pairs)
    path = out / "pairs.txt"
    if path.exists():
        if path.read_text() != text:
            raise ValueError(f"{path} holds another pair list; give a new out folder")
        return path
    tmp = out / f".pairs.txt.tmp{os.getpid()}"
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def match_pairs(client, images, pairs, out, features=_clustergnn.DEFAULT_FEATURES, matcher=None, shards=None,
                max_keypoints=_clustergnn.DEFAULT_MAX_KEYPOINTS, resize=None, root_sift=False, ignore_exif=False,
                contrast_threshold=None, vocabulary=None, ratio=None, threshold=None, dense=False, images_per_task=8,
                retries=2, rotations=1):
    """Match the pairs of a collection on the workers of ``client`` (see the module).

    ``pairs``: ``"exhaustive"``, ``"sequential:W"``, ``"retrieval:K"``, the path of a
    ``NAME0 NAME1`` file, or a list of (name0, name1). ``matcher``: a name or weights file
    (default: the features' default matcher). ``shards``: matching tasks (default 4 per
    worker thread, so that a lost worker costs little and the load balances).
    ``images_per_task``: images per extraction task. ``retries``: reruns of a task that
    raised (a task whose worker died is rerun by the scheduler anyway). ``rotations``: image 1
    of each pair tried at this many in-plane turns (``clustergnn match-pairs --rotations``).

    Returns a dict: ``pairs``, ``images``, ``extracted`` (images extracted now), ``matched``
    (pairs matched now, by the tasks that finished), ``skipped`` (found done), ``shards``,
    ``pairs_file`` (the list the shards used).
    """
    from dask.distributed import wait

    images = str(Path(images).resolve())
    out_dir = Path(out).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    out = str(out_dir)
    if matcher is None:
        matcher = _clustergnn.default_matcher(features)
    # The extractor's settings, hashable (a key of `_extractor`'s cache) and picklable.
    fopts = tuple(dict(features=features, max_keypoints=int(max_keypoints), resize=resize,
                       root_sift=bool(root_sift), ignore_exif=bool(ignore_exif),
                       contrast_threshold=None if contrast_threshold is None
                       else float(contrast_threshold)).items())
    # Load the matcher here once, so that a bad name or file fails before any task runs.
    _matcher(matcher, ratio, threshold, dense)
    if not isinstance(pairs, (str, os.PathLike)):
        pairs = str(_write_pairs_file(out_dir, [tuple(p) for p in pairs]))
    pairs = str(pairs)
    vocab = None if vocabulary is None else str(Path(vocabulary).resolve())

    def extract(names):
        chunks = [names[i:i + images_per_task] for i in range(0, len(names), images_per_task)]
        futures = client.map(_extract_task, [images] * len(chunks), [out] * len(chunks),
                             chunks, [fopts] * len(chunks), pure=False, retries=retries)
        wait(futures)
        return sum(client.gather(futures))

    if pairs.startswith("retrieval:"):
        # Every image first (retrieval describes them all), then the pairs from their features.
        extracted = extract(_clustergnn.list_images(images))
        resolved = _clustergnn.collection_pairs(_extractor(fopts), images, out, pairs,
                                                vocabulary=vocab)
        pairs = str(out_dir / "pairs-retrieval.txt")
        names = sorted({n for p in resolved for n in p})
    else:
        resolved = _clustergnn.collection_pairs(_extractor(fopts), images, out, pairs)
        names = sorted({n for p in resolved for n in p})
        extracted = extract(names)
    if shards is None:
        threads = sum(client.nthreads().values()) or 1
        shards = max(1, min(len(resolved), 4 * threads))
    mopts = (matcher, ratio, threshold, dense)
    futures = [client.submit(_match_task, images, out, pairs, i, shards, mopts, fopts, vocab,
                             int(rotations), pure=False, retries=retries)
               for i in range(shards)]
    wait(futures)
    results = client.gather(futures)
    return {
        "pairs": len(resolved),
        "images": len(names),
        "extracted": extracted,
        "matched": sum(r["matched"] for r in results),
        "skipped": sum(r["skipped"] for r in results),
        "shards": shards,
        "pairs_file": pairs,
    }

