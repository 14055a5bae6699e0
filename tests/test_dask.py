"""The clusters of a partitioned component on a Dask cluster (``--scheduler_address``): a
``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1, each in a mount namespace of
its own with a fresh /tmp (as root, where ``unshare`` works), so that no worker can see the
driver's temporary files: the model is the local run's, and a worker killed mid-run costs
only its tasks."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("distributed")

from gpsfm_colmap.controllers.demo import make_demo_database  # noqa: E402
from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper  # noqa: E402
from gpsfm_colmap.evaluation import compare_to_ground_truth  # noqa: E402
from gpsfm_colmap.evaluation.dask_nodes import DaskWorkers, can_isolate  # noqa: E402
from gpsfm_colmap.processors.partition import PartitionOptions  # noqa: E402

#: Workers in a mount namespace with a /tmp of their own (the driver's files out of sight).
ISOLATED = can_isolate()


def _options(address: str = "") -> MapperOptions:
    return MapperOptions(num_threads=1, scheduler_address=address, partition=PartitionOptions(
        leaf_max_num_images=8, image_overlap=6))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("dask")
    truth = make_demo_database(d / "database.db", num_images=24, seed=0)
    local = run_mapper(d / "database.db", _options())
    return d, truth, local


@pytest.fixture
def cluster(tmp_path):
    c = DaskWorkers(tmp_path, 2)
    yield c
    c.close()


def _poses(m) -> dict[int, tuple]:
    rec = m.reconstruction
    return {i: (tuple(rec.image(i).cam_from_world().rotation.quat),
                tuple(rec.image(i).cam_from_world().translation)) for i in rec.reg_image_ids()}


def test_the_workers_see_none_of_the_drivers_files(cluster, tmp_path):
    if not ISOLATED:
        pytest.skip("not root, or no unshare: the workers share this machine's /tmp")
    from distributed import Client

    mine = tmp_path / "a_driver_file"
    mine.write_text("x")
    with Client(cluster.address, set_as_default=False) as c:
        seen = c.gather([c.submit(os.path.exists, str(mine), pure=False, workers=[w])
                         for w in c.scheduler_info()["workers"]])
    assert seen == [False, False]


def test_a_dask_cluster_gives_the_local_runs_model(scene, cluster):
    db, _, local = scene
    result = run_mapper(db / "database.db", _options(cluster.address))
    (m,), (ref,) = result.models, local.models
    assert m.clusters is not None and len(m.clusters) == 3 and m.verified
    assert _poses(m) == _poses(ref)  # bit for bit: one thread a cluster, seeded by its index
    assert np.array_equal(m.reconstruction.camera(1).params, ref.reconstruction.camera(1).params)


def test_a_worker_killed_mid_run_costs_only_its_tasks(scene, cluster, tmp_path):
    db, truth, local = scene
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "gpsfm_colmap", "mapper", "--database_path",
           str(db / "database.db"), "--output_path", str(out), "--num_threads", "1",
           "--leaf_max_num_images", "8", "--image_overlap", "6",
           "--scheduler_address", cluster.address]
    log = open(tmp_path / "mapper.log", "w+")
    p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    # once the clusters are on the workers (the first runs here meanwhile), one worker dies
    deadline = time.monotonic() + 120
    while "on the Dask scheduler" not in (tmp_path / "mapper.log").read_text():
        assert p.poll() is None and time.monotonic() < deadline, \
            (tmp_path / "mapper.log").read_text()[-3000:]
        time.sleep(0.2)
    from distributed import Client

    from gpsfm_colmap.controllers.cluster_dask import START_TOPIC

    with Client(cluster.address, set_as_default=False) as c:  # (each cluster logs its start)
        while len(c.get_events(START_TOPIC)) < 2:
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
    cluster.kill_worker(0)
    assert p.wait(timeout=300) == 0, (tmp_path / "mapper.log").read_text()[-3000:]
    text = (tmp_path / "mapper.log").read_text()
    # (the killed worker held a cluster: Dask ran it again, and the summary says which)
    assert "its worker was lost, run again on another worker" in text, text[-3000:]
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "0"))
    acc = compare_to_ground_truth(rec, truth)
    ref = compare_to_ground_truth(local.models[0].reconstruction, truth)
    assert acc["registered"] == 24
    assert acc["rot_median_deg"] < 1.5 * ref["rot_median_deg"] + 0.01


def test_no_time_limit_gives_up_no_cluster(scene, cluster):
    """``cluster_timeout_s = 0`` is no limit: every cluster is waited for and merged."""
    import dataclasses

    db, _, local = scene
    result = run_mapper(db / "database.db", dataclasses.replace(
        _options(cluster.address), cluster_timeout_s=0.0))
    (m,) = result.models
    assert all(c is not None for c in m.clusters) and len(m.merge.merged_clusters) == 3
    assert _poses(m) == _poses(local.models[0])


def test_an_unreachable_scheduler_is_the_users_to_fix(scene, capsys, monkeypatch):
    """A scheduler nobody listens at: exit 2 with one sentence naming the flag, not a run
    that loses its component."""
    from gpsfm_colmap.cli import main
    from gpsfm_colmap.controllers import cluster_dask

    monkeypatch.setattr(cluster_dask, "CONNECT_TIMEOUT_S", 3.0)
    db, _, _ = scene
    code = main(["mapper", "--database_path", str(db / "database.db"), "--output_path",
                 str(db / "unreachable"), "--leaf_max_num_images", "8", "--image_overlap", "6",
                 "--scheduler_address", "tcp://127.0.0.1:9", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "check --scheduler_address" in err, err
    assert not (db / "unreachable").exists()
