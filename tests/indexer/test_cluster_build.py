"""Bulk builds on a real Dask `LocalCluster`: the index is the local pool's, bit for bit,
when a worker is killed mid-build, and when the client is killed and the build re-run.

`local:2` exercises the cluster this machine starts (tree and feature cache shared through
files); the scheduler address of a cluster the test starts exercises the remote path (the
tree sent to the workers by a plugin, no file shared).
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from synthetic_scenes import BUILD_OPTIONS, write_scenes
from threadpoolctl import threadpool_limits
from typer.testing import CliRunner

from viewfinder.indexer import vocabulary_kmeans
from viewfinder.indexer.build import BuildOptions, build_folder
from viewfinder.service.cli import app
from viewfinder.service.search.visual_index import VisualIndex

dask = pytest.importorskip("dask")
distributed = pytest.importorskip("distributed")
psutil = pytest.importorskip("psutil")

NUM_IMAGES = 16
#: The options of the CLI runs below (`--branching 4 --depth 3 --batch-size 2`).
OPTIONS = replace(BUILD_OPTIONS, batch_size=2)


def _build(path: Path, folder: Path, options: BuildOptions) -> None:
    # One BLAS/OpenMP thread in this process, as in the CLI runs (`_ONE_THREAD`): the
    # vocabulary's larger k-means nodes depend, in the last bits, on the thread count.
    with threadpool_limits(limits=1), VisualIndex.create(path) as index:
        summary = build_folder(index, folder, options, progress=False)
    assert (summary.indexed, summary.failed) == (NUM_IMAGES, [])


def _contents(path: Path) -> dict[str, object]:
    """Everything a build writes that a search reads, keyed by image id (not by row id)."""
    with VisualIndex.open(path) as index:
        store, tree = index.store, index.require_tree()
        records = {r.pk: r for r in store.list_images(limit=10 * NUM_IMAGES)}
        ids = {pk: r.image_id for pk, r in records.items()}
        postings = store.read_postings(np.arange(tree.num_words))
        ends = np.cumsum(postings.tfs.astype(np.int64))
        signatures = (
            np.split(postings.signatures, ends[:-1]) if postings.signatures is not None else []
        )
        return {
            "tree": [tree.centers.tobytes(), tree.children.tobytes(), tree.words.tobytes()],
            "settings": index.settings,
            "images": {r.image_id: (r.width, r.height, r.num_features) for r in records.values()},
            "keypoints": {
                ids[pk]: (geometry.tobytes(), words.tobytes())
                for pk, (geometry, words) in store.keypoints(list(ids)).items()
            },
            "codes": {
                ids[pk]: codes.tobytes() for pk, codes in store.descriptor_codes(list(ids)).items()
            },
            "postings": sorted(
                (int(w), ids[int(pk)], int(tf), s.tobytes())
                for w, pk, tf, s in zip(
                    postings.word_index, postings.image_pks, postings.tfs, signatures, strict=False
                )
            ),
            "idf": store.stored_weighting().idf.tobytes(),
        }


def _assert_same_index(path: Path, reference: dict[str, object]) -> None:
    contents = _contents(path)
    assert len(contents["images"]) == NUM_IMAGES and contents["postings"]
    for key, expected in reference.items():
        assert contents[key] == expected, key


def _num_stored(path: Path) -> int:
    """Live images of the SQLite index at `path` (0 before its tables exist)."""
    if not path.exists():
        return 0  # connecting would create the file
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5) as conn:
            return int(conn.execute("SELECT count(*) FROM images WHERE NOT deleted").fetchone()[0])
    except sqlite3.Error:
        return 0


def _wait_for(predicate, seconds: float = 120) -> bool:  # noqa: ANN001 — a callable
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cluster-images")
    write_scenes(root, range(NUM_IMAGES // 2))
    write_scenes(root / "sub", range(NUM_IMAGES // 2, NUM_IMAGES))
    return root


@pytest.fixture(scope="module")
def reference(folder, tmp_path_factory) -> dict[str, object]:
    """The index of the local build with two worker processes (`--workers 2`)."""
    # Loaded before the thread limits, so that they apply to it.
    vocabulary_kmeans.import_kmeans("sklearn")
    path = tmp_path_factory.mktemp("reference") / "local.sqlite"
    _build(path, folder, replace(OPTIONS, workers=2))
    return _contents(path)


@pytest.fixture(scope="module")
def cluster() -> Iterator[distributed.Client]:
    """A client of a 2-worker `LocalCluster` on which a task whose worker dies fails at
    once with `KilledWorker` (`allowed-failures` 0), so that the build must submit it again."""
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with (
            distributed.LocalCluster(
                n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
            ) as local,
            distributed.Client(local) as client,
        ):
            client.wait_for_workers(2)
            yield client


def test_a_local_cluster_build_is_the_local_build(folder, reference, tmp_path):
    from viewfinder.indexer.cluster import THREAD_VARIABLES

    threads = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    _build(tmp_path / "cluster.sqlite", folder, replace(OPTIONS, cluster="local:2"))
    _assert_same_index(tmp_path / "cluster.sqlite", reference)
    # The cluster's nannies, in this process, left its thread settings (which the
    # vocabulary's k-means here depends on) as they were.
    assert {name: os.environ.get(name) for name in THREAD_VARIABLES} == threads


@pytest.mark.skipif(os.name != "posix", reason="needs SIGKILL")
def test_a_worker_killed_mid_build_leaves_the_same_index(folder, reference, cluster, tmp_path):
    path = tmp_path / "killed-worker.sqlite"
    victim = min(cluster.run(os.getpid).values())
    stored_at_kill: list[int] = []

    def kill_when_images_are_stored() -> None:
        if _wait_for(lambda: _num_stored(path) >= 2):
            stored_at_kill.append(_num_stored(path))
            os.kill(victim, signal.SIGKILL)

    killer = threading.Thread(target=kill_when_images_are_stored, daemon=True)
    killer.start()
    _build(path, folder, replace(OPTIONS, cluster=cluster.scheduler.address))
    killer.join(timeout=5)
    assert stored_at_kill and stored_at_kill[0] < NUM_IMAGES, (
        "the build finished before a worker was killed"
    )
    assert not psutil.pid_exists(victim)
    _assert_same_index(path, reference)
    cluster.wait_for_workers(2)  # the nanny started another worker
    assert victim not in cluster.run(os.getpid).values()


@pytest.mark.skipif(os.name != "posix", reason="needs SIGKILL")
def test_a_client_killed_mid_build_resumes_to_the_same_index(folder, reference, tmp_path):
    path = tmp_path / "killed-client.sqlite"
    command = [
        sys.executable,
        "-c",
        "from viewfinder.service.cli import app; app()",
        "build",
        str(folder),
        "--index",
        str(path),
        "--branching",
        "4",
        "--depth",
        "3",
        "--batch-size",
        "2",
        "--cluster",
        "local:2",
        "--quiet",
    ]
    # One BLAS/OpenMP thread, as `_build` gives the reference.
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }
    process = subprocess.Popen(
        command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        stored = _wait_for(
            lambda: _num_stored(path) >= NUM_IMAGES // 4 or process.poll() is not None
        )
        assert stored and process.poll() is None, (
            "the build finished before it could be interrupted"
        )
        workers = psutil.Process(process.pid).children(recursive=True)
        assert len(workers) >= 2
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=30)
    # The cluster's worker processes follow their client.
    _, alive = psutil.wait_procs(workers, timeout=60)
    for leftover in alive:
        leftover.kill()
    assert not alive, "worker processes outlived their killed client"
    partial = _num_stored(path)
    assert 0 < partial < NUM_IMAGES

    rerun = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"indexed {NUM_IMAGES - partial}, already indexed {partial}, failed 0" in rerun.stdout
    _assert_same_index(path, reference)


def test_the_cluster_is_a_scheduler_address_or_local_n():
    from viewfinder.indexer.cluster import parse_cluster

    assert parse_cluster("tcp://10.0.0.5:8786") == ("tcp://10.0.0.5:8786", 0)
    assert parse_cluster("local:3") == ("", 3)
    for bad in ("local:0", "local:x", "local:", "10.0.0.5:8786"):
        with pytest.raises(ValueError):
            parse_cluster(bad)


def test_a_malformed_cluster_is_refused_before_the_index_is_created(folder, tmp_path):
    index = tmp_path / "never.sqlite"
    result = CliRunner().invoke(
        app, ["build", str(folder), "--index", str(index), "--cluster", "local:0", "-q"]
    )
    assert result.exit_code == 2 and "error:" in result.output and "local:N" in result.output
    assert not index.exists()


def test_only_a_build_on_a_cluster_imports_dask():
    probe = (
        "import sys\n"
        "import viewfinder.service.api.app, viewfinder.service.cli.index\n"
        "from viewfinder.indexer.build import BuildOptions, worker_pool\n"
        "with worker_pool(BuildOptions(workers=1)):\n    pass\n"
        "print('LOADED', sorted({m.split('.')[0] for m in sys.modules}"
        " & {'dask', 'distributed'}))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "LOADED []" in result.stdout, result.stdout
