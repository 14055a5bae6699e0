"""Partitioned components: the cut into overlapping clusters, and the merge of their models."""

from __future__ import annotations

import importlib.util
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap.estimators.cluster_merge import ClusterMergeOptions, merge_clusters
from gpsfm_colmap.estimators.registration import deregister_images
from gpsfm_colmap.processors.partition import (
    PartitionOptions,
    needs_partition,
    partition_view_graph,
)
from gpsfm_colmap.scene.image_pair import Pair
from gpsfm_colmap.scene.view_graph import ViewGraph


def _grid_graph(rows: int, cols: int, seed: int = 0) -> tuple[ViewGraph, dict[int, tuple]]:
    """Images on a grid, each paired with its 8 neighbours (inliers falling with distance)."""
    rng = np.random.default_rng(seed)
    at = {r * cols + c + 1: (r, c) for r in range(rows) for c in range(cols)}
    pairs = []
    for i, (r, c) in at.items():
        for j, (r2, c2) in at.items():
            if j > i and max(abs(r - r2), abs(c - c2)) == 1:
                n = int(200 / np.hypot(r - r2, c - c2) + rng.integers(0, 20))
                pairs.append(Pair(i, j, 2, np.eye(3), np.zeros((n, 2), np.uint32)))
    return ViewGraph.from_pairs(pairs), at


def test_cut_covers_every_image_once_in_connected_compact_leaves():
    graph, at = _grid_graph(9, 22)  # the 198-image survey's layout
    options = PartitionOptions(leaf_max_num_images=48, image_overlap=12)
    clusters = partition_view_graph(graph, options)
    assert len(clusters) == 5  # ceil(198 / 48)
    leaves = np.concatenate([c.leaf for c in clusters])
    assert np.array_equal(np.sort(leaves), graph.image_ids)  # each image in exactly one leaf
    for c in clusters:
        assert c.leaf.size <= options.leaf_max_num_images
        assert len(graph.subgraph(c.leaf).components()) == 1
        extra = np.setdiff1d(c.image_ids, c.leaf)
        assert extra.size == options.image_overlap
        assert np.all(np.isin(c.leaf, c.image_ids))
        # compact: a leaf of 40 grid cells spans far less than the grid's 22 columns
        rc = np.array([at[int(i)] for i in c.leaf])
        span = rc.max(axis=0) - rc.min(axis=0) + 1
        assert span[0] * span[1] <= 3 * c.leaf.size
    # the same cut every run
    again = partition_view_graph(graph, options)
    assert all(np.array_equal(a.image_ids, b.image_ids) for a, b in zip(clusters, again))


def test_leaves_stay_within_the_limit_on_an_irregular_graph():
    """Random points, each paired with its 6 nearest neighbours, and one hub image paired with
    a third of them: every leaf connected and within the limit, every image in one leaf."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 10, size=(150, 2))
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    edges = {(min(i, j), max(i, j)) for i in range(150) for j in np.argsort(d[i])[1:7]}
    edges |= {(0, int(j)) for j in rng.choice(np.arange(1, 150), 50, replace=False)}
    pairs = [Pair(i + 1, j + 1, 2, np.eye(3), np.zeros((int(rng.integers(20, 300)), 2),
                                                        np.uint32)) for i, j in sorted(edges)]
    graph = ViewGraph.from_pairs(pairs)
    assert len(graph.components()) == 1
    options = PartitionOptions(leaf_max_num_images=20, image_overlap=6)
    clusters = partition_view_graph(graph, options)
    leaves = np.concatenate([c.leaf for c in clusters])
    assert np.array_equal(np.sort(leaves), graph.image_ids)
    for c in clusters:
        assert 0 < c.leaf.size <= 20
        assert len(graph.subgraph(c.leaf).components()) == 1


def test_small_component_is_not_cut():
    graph, _ = _grid_graph(5, 10)
    options = PartitionOptions(leaf_max_num_images=48, image_overlap=12)
    assert not needs_partition(graph.n_images, options)
    (only,) = partition_view_graph(graph, options)
    assert np.array_equal(only.image_ids, graph.image_ids)
    assert not needs_partition(10_000, PartitionOptions(leaf_max_num_images=0))


def test_options_are_checked():
    assert PartitionOptions().validate() == ""
    assert PartitionOptions(leaf_max_num_images=-1).validate()
    assert PartitionOptions(image_overlap=2).validate()


# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def truth():
    pycolmap.set_random_seed(4)
    opt = pycolmap.SyntheticDatasetOptions()
    opt.num_rigs = 1
    opt.num_cameras_per_rig = 1
    opt.num_frames_per_rig = 14
    opt.num_points3D = 400
    return pycolmap.synthesize_dataset(opt)


def _cluster(truth, keep: set[int], sim: pycolmap.Sim3d | None):
    rec = pycolmap.Reconstruction(truth)
    deregister_images(rec, [i for i in rec.reg_image_ids() if i not in keep])
    if sim is not None:
        rec.transform(sim)
    return rec


def _sim(seed: int) -> pycolmap.Sim3d:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return pycolmap.Sim3d(float(rng.uniform(0.3, 3.0)), pycolmap.Rotation3d(q),
                          rng.normal(size=3) * 5)


def test_merge_brings_clusters_into_the_reference_frame(truth):
    ids = sorted(truth.reg_image_ids())
    a, b, c = set(ids[:8]), set(ids[4:12]), set(ids[8:])  # 4 shared each
    recs = [_cluster(truth, a, None), _cluster(truth, b, _sim(1)), _cluster(truth, c, _sim(2))]
    leaves = [np.array(ids[:5]), np.array(ids[5:10]), np.array(ids[10:])]
    merged = merge_clusters(recs, leaves)
    assert sorted(merged.merged_clusters) == [0, 1, 2]
    assert merged.image_ids.tolist() == ids
    # cluster 0 has the most images: the reference frame, the truth's own here
    for k, i in enumerate(ids):
        pose = truth.image(i).cam_from_world()
        np.testing.assert_allclose(merged.R[k], pose.rotation.matrix(), atol=1e-6)
        np.testing.assert_allclose(merged.t[k], pose.translation, atol=1e-5)
    (cam,) = truth.cameras.values()
    np.testing.assert_allclose(merged.camera_params[cam.camera_id], cam.params)
    np.testing.assert_allclose(merged.K[0], cam.calibration_matrix())


def test_merge_aligns_by_the_cameras_of_several_merged_clusters(truth):
    """A cluster that shares 3 images with each of two merged clusters (too few with either
    alone for pycolmap's alignment) is aligned by the six shared cameras together."""
    ids = sorted(truth.reg_image_ids())
    a, c = set(ids[:8]), set(ids[:4] + ids[8:11])
    b = set(ids[5:11])
    recs = [_cluster(truth, a, None), _cluster(truth, c, _sim(5)), _cluster(truth, b, _sim(6))]
    leaves = [np.array(ids[:5]), np.array(ids[8:11]), np.array(ids[5:8])]
    merged = merge_clusters(recs, leaves)
    assert sorted(merged.merged_clusters) == [0, 1, 2]
    (via_union,) = [x for x in merged.alignments if x.cluster == 2]
    assert via_union.shared_images == 6
    assert merged.image_ids.tolist() == ids[:11]
    for k, i in enumerate(ids[:11]):
        pose = truth.image(i).cam_from_world()
        np.testing.assert_allclose(merged.R[k], pose.rotation.matrix(), atol=1e-6)
        np.testing.assert_allclose(merged.t[k], pose.translation, atol=1e-5)


def test_merge_rejects_a_cluster_whose_cameras_disagree(truth):
    ids = sorted(truth.reg_image_ids())
    a, b = set(ids[:9]), set(ids[5:])
    bent = _cluster(truth, b, _sim(3))
    for i in sorted(b)[:4]:  # the shared cameras turned 0.25° against the cluster's points
        im = bent.image(i)
        turn = pycolmap.Rigid3d(pycolmap.Rotation3d(np.radians([0.0, 0.25, 0.0])),
                                np.zeros(3))
        im.frame.rig_from_world = turn * im.frame.rig_from_world
    merged = merge_clusters([_cluster(truth, a, None), bent],
                            [np.array(ids[:7]), np.array(ids[7:])],
                            ClusterMergeOptions(max_rotation_deg=0.1))
    assert merged.merged_clusters == [0]
    (rejected,) = [x for x in merged.alignments if not x.accepted]
    assert rejected.cluster == 1 and rejected.rotation_deg > 0.1, rejected.why
    assert merged.image_ids.tolist() == ids[:9]  # the rest is left to absolute pose


def test_merge_rejects_a_cluster_whose_focal_length_disagrees(truth):
    """The same camera in three clusters: the one whose focal length is 10 % off the others'
    (a wrong upgrade its own pairs cannot tell) is not merged, its leaf's images are left to
    absolute pose."""
    ids = sorted(truth.reg_image_ids())
    a, b, c = set(ids[:8]), set(ids[4:12]), set(ids[8:])
    recs = [_cluster(truth, a, None), _cluster(truth, b, _sim(1)), _cluster(truth, c, _sim(2))]
    (cam,) = recs[2].cameras.values()
    params = np.array(cam.params)
    params[list(cam.focal_length_idxs())] *= 1.1
    recs[2].cameras[cam.camera_id].params = params
    merged = merge_clusters(recs, [np.array(ids[:5]), np.array(ids[5:10]), np.array(ids[10:])])
    assert sorted(merged.merged_clusters) == [0, 1]
    (rejected,) = [x for x in merged.alignments if not x.accepted]
    assert rejected.cluster == 2 and "focal length" in rejected.why
    assert merged.image_ids.tolist() == ids[:12]


# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def partitioned_run(tmp_path_factory):
    """The demo scene (24 images) cut into three clusters of 14 (leaves of 8, overlap 6)."""
    from gpsfm_colmap.controllers.demo import make_demo_database
    from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper

    d = tmp_path_factory.mktemp("partitioned")
    truth = make_demo_database(d / "database.db", num_images=24, seed=0)
    options = MapperOptions(cluster_workers=2, num_threads=2, partition=PartitionOptions(
        leaf_max_num_images=8, image_overlap=6))
    before = (d / "database.db").read_bytes()
    result = run_mapper(d / "database.db", options)
    assert (d / "database.db").read_bytes() == before
    return result, truth


def test_partitioned_component_is_one_verified_model(partitioned_run):
    from gpsfm_colmap.controllers.mapper import MapperOptions
    from gpsfm_colmap.evaluation import compare_to_ground_truth

    result, truth = partitioned_run
    (m,) = result.models
    assert m.clusters is not None and len(m.clusters) == 3
    assert all(c is not None and c.verified for c in m.clusters)
    assert sorted(m.merge.merged_clusters) == [0, 1, 2]
    assert all(c.reconstruction.num_reg_images() <= 14 for c in m.clusters)
    assert m.verified and m.projective is None
    acc = compare_to_ground_truth(m.reconstruction, truth)
    assert acc["registered"] == 24
    assert acc["rot_median_deg"] < 0.2
    assert acc["focal_median_rel"] < 0.01
    assert "partition" in result.times and "cluster merge" in result.times
    # The merged model's BA stops at the merge's tolerance, the clusters' at the mapper's.
    merged_tol = ClusterMergeOptions().function_tolerance
    cluster_tol = MapperOptions().metric_ba.function_tolerance
    assert merged_tol != cluster_tol
    assert m.metric.rounds and all(r["ba"].function_tolerance == merged_tol
                                   for r in m.metric.rounds)
    assert all(r["ba"].function_tolerance == cluster_tol
               for c in m.clusters for r in c.metric.rounds)
    assert m.final_ba.function_tolerance == ClusterMergeOptions().final_function_tolerance
    assert ClusterMergeOptions().final_function_tolerance < merged_tol
    # The first cluster tested the principal points; the workers' clusters, started before
    # that test was done, waited for its decision instead of testing themselves.
    assert m.clusters[0].principal_points is not None
    assert all(c.principal_points is None for c in m.clusters[1:])


def test_clusters_after_the_first_are_upgraded_with_its_cameras(partitioned_run):
    """Calibrate once: clusters 2 and 3 take cluster 1's refined cameras (no self-calibration,
    no upgrade candidates), hold them in their metric BA, and the merged model refines them
    once."""
    result, truth = partitioned_run
    (m,) = result.models
    first = m.clusters[0]
    assert first.upgrade.candidates[0].method != "known calibration"  # it self-calibrated
    params = {c: np.array(first.reconstruction.cameras[c].params)
              for c in first.reconstruction.cameras}
    for c in m.clusters[1:]:
        assert c.self_calibration is None and len(c.upgrade.candidates) == 1
        assert c.upgrade.candidates[0].method.startswith("known calibration")
        for cam_id, cam in c.reconstruction.cameras.items():
            assert np.array_equal(cam.params, params[cam_id])  # held, to the last bit
    assert "upgrade with the calibration" in result.cluster_times
    assert "self-calibration" in result.cluster_times  # (the first cluster's)
    # the merged model's cameras are refined again, on all images
    merged = {c: np.array(cam.params) for c, cam in m.reconstruction.cameras.items()}
    assert any(not np.array_equal(merged[c], params[c]) for c in merged)


def test_every_cluster_self_calibrates_without_calibrate_once(tmp_path):
    from gpsfm_colmap.controllers.demo import make_demo_database
    from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper
    from gpsfm_colmap.evaluation import compare_to_ground_truth

    truth = make_demo_database(tmp_path / "database.db", num_images=24, seed=0)
    options = MapperOptions(cluster_workers=1, calibrate_once=False, partition=PartitionOptions(
        leaf_max_num_images=8, image_overlap=6))
    result = run_mapper(tmp_path / "database.db", options)
    (m,) = result.models
    assert all(c is not None and c.self_calibration is not None for c in m.clusters)
    assert not any(cand.method.startswith("known calibration")
                   for c in m.clusters for cand in c.upgrade.candidates)
    assert "upgrade with the calibration" not in result.cluster_times
    acc = compare_to_ground_truth(m.reconstruction, truth)
    assert acc["registered"] == 24 and acc["rot_median_deg"] < 0.2


def test_partitioned_model_report(partitioned_run, tmp_path):
    pytest.importorskip("matplotlib")
    from gpsfm_colmap.report import write_report

    result, _ = partitioned_run
    write_report(result, tmp_path / "report")
    html = (tmp_path / "report" / "report.html").read_text()
    assert "overlapping clusters" in html
    assert "reference frame" in html


def test_summary_and_report_tell_a_failed_worker(partitioned_run, tmp_path, caplog):
    """A cluster whose worker died (run again here) and one whose worker hung (given up) are
    named in the summary and in the report's cluster table; a run without either says
    nothing of workers."""
    import dataclasses
    import logging

    from gpsfm_colmap.report import log_summary

    result, _ = partitioned_run
    (m,) = result.models
    with caplog.at_level(logging.INFO, logger="gpsfm_colmap"):
        log_summary(result)
    assert "Summary" in caplog.text and "main process" not in caplog.text
    caplog.clear()
    stage = dataclasses.replace(m.cluster_stage, worker_errors={
        1: "its worker process ended (exit -9)",
        2: "no answer within 600 s (its worker was killed)"}, rerun_here=[1])
    failed = dataclasses.replace(result, models=[dataclasses.replace(m, cluster_stage=stage)])
    with caplog.at_level(logging.INFO, logger="gpsfm_colmap"):
        log_summary(failed)
    assert ("cluster 2: its worker process ended (exit -9), run again in the main process"
            in caplog.text)
    assert "cluster 3: no answer within 600 s (its worker was killed), given up" in caplog.text
    if importlib.util.find_spec("matplotlib") is not None:
        from gpsfm_colmap.report import write_report

        write_report(failed, tmp_path / "report")
        html = (tmp_path / "report" / "report.html").read_text()
        assert "(exit -9), run again in the main process" in html
        assert "was killed), given up" in html


def test_clusters_in_this_process_give_the_same_model(partitioned_run):
    """cluster_workers = 1 (one after the other here) against the fixture's two worker
    processes: the same model up to the threads' rounding (each cluster's random seed is its
    own, and the merge's is set after them)."""
    import tempfile
    from pathlib import Path

    from gpsfm_colmap.controllers.demo import make_demo_database
    from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper

    result, _ = partitioned_run
    with tempfile.TemporaryDirectory() as d:
        make_demo_database(Path(d) / "database.db", num_images=24, seed=0)
        options = MapperOptions(cluster_workers=1, partition=PartitionOptions(
            leaf_max_num_images=8, image_overlap=6))
        (m,) = run_mapper(Path(d) / "database.db", options).models
    (ref,) = result.models
    a, b = m.reconstruction, ref.reconstruction
    assert sorted(a.reg_image_ids()) == sorted(b.reg_image_ids())
    for i in a.reg_image_ids():
        Ra = a.image(i).cam_from_world().rotation.matrix()
        Rb = b.image(i).cam_from_world().rotation.matrix()
        # the models' frames are the reference cluster's: the same cluster in both runs
        angle = np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))
        assert angle < 0.05


def test_clusters_are_the_same_from_run_to_run(partitioned_run, monkeypatch):
    """Two workers of one thread each, and the first cluster here with one thread too: every
    cluster's model is the same in a second run, to the last bit (several threads would sum
    in an order of their own, and a marginal cluster's verification could flip: measured on
    the 198-image survey, not on this small scene)."""
    import tempfile
    from pathlib import Path

    from gpsfm_colmap.controllers import partitioned
    from gpsfm_colmap.controllers.demo import make_demo_database
    from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper

    threads_here = []
    inner = partitioned.reconstruct_cluster

    def recording(k, image_ids, n, inputs, graph, plan, *args, **kwargs):
        o = plan.options
        threads_here.append((o.num_threads, o.metric_ba.num_threads,
                             o.view_graph_cleaning.num_threads))
        return inner(k, image_ids, n, inputs, graph, plan, *args, **kwargs)

    monkeypatch.setattr(partitioned, "reconstruct_cluster", recording)
    result, _ = partitioned_run
    with tempfile.TemporaryDirectory() as d:
        make_demo_database(Path(d) / "database.db", num_images=24, seed=0)
        options = MapperOptions(cluster_workers=2, num_threads=2, partition=PartitionOptions(
            leaf_max_num_images=8, image_overlap=6))
        (m,) = run_mapper(Path(d) / "database.db", options).models
    assert threads_here == [(1, 1, 1)]  # the first cluster, here, with a worker's one thread
    (ref,) = result.models
    for ca, cb in zip(m.clusters, ref.clusters, strict=True):
        a, b = ca.reconstruction, cb.reconstruction
        assert sorted(a.reg_image_ids()) == sorted(b.reg_image_ids())
        assert a.num_points3D() == b.num_points3D()
        for i in a.reg_image_ids():
            pa, pb = a.image(i).cam_from_world(), b.image(i).cam_from_world()
            assert np.array_equal(pa.rotation.quat, pb.rotation.quat)
            assert np.array_equal(pa.translation, pb.translation)


def _empty_job(n_clusters: int):
    """A job without data: each of its clusters fails at once, without an error (a cluster
    that gives no model), so that only the executor's own behaviour is tested."""
    from gpsfm_colmap.controllers.cluster_executor import ClusterJob
    from gpsfm_colmap.controllers.finish import ComponentInputs
    from gpsfm_colmap.controllers.mapper import MapperOptions

    return ClusterJob(ComponentInputs(None, None, {}, frozenset(), None), None, MapperOptions(),
                      n_clusters)


def _local_executor(n_workers: int, job):
    """A local Dask cluster of ``n_workers`` worker processes and the executor on it, with
    every worker connected and the job's data on them."""
    from gpsfm_colmap.controllers.cluster_dask import DaskExecutor
    from gpsfm_colmap.controllers.cluster_local import LocalDaskCluster

    local = LocalDaskCluster(n_workers)
    executor = DaskExecutor(local.address, job, local=local)
    executor.client.wait_for_workers(n_workers, timeout=120)
    executor._ready()
    return local, executor


def test_a_local_cluster_skips_a_decision_its_task_did_not_ask_for():
    """``start`` hands one task to each worker and ``run`` refuses to go on before ``decide``;
    a task that ended before it asked for the decision (here: the job has no data, so the
    cluster fails at once) is simply done.  (That a waiting cluster gets the decision:
    test_partitioned_component_is_one_verified_model.)"""
    from gpsfm_colmap.controllers.cluster_executor import ClusterTask

    local, executor = _local_executor(2, _empty_job(5))
    with executor:
        left = executor.start([ClusterTask(k, np.arange(3), await_decision=True)
                               for k in (1, 2, 3)])
        assert [t.k for t in left] == [3]  # one task a worker
        with pytest.raises(RuntimeError, match="decide"):
            executor.run([])
        executor.decide(None)  # (no decision: each cluster would decide its own)
        out = executor.run(left + [ClusterTask(4, np.arange(3))], timeout_s=60)
        assert len(local.worker_pids()) == 2  # no worker choked
        assert executor.rerun_elsewhere() == {}  # each started once
    assert sorted(out) == [1, 2, 3, 4]
    assert all(o.model is None and not o.error for o in out.values())
    assert not local.worker_pids() and not Path(local._tmp.name).exists()  # nothing left


def test_a_local_cluster_gives_up_a_cluster_whose_worker_hangs():
    """Workers that stop answering (here: SIGSTOP, both, so that each holds a task) hold their
    tasks past the time limit: each task is given up (not run again: what hung there may hang
    the mapper too) and its worker process killed; a task left when no worker is: not run."""
    import signal

    from gpsfm_colmap.controllers.cluster_executor import ClusterTask

    local, executor = _local_executor(2, _empty_job(4))
    with executor:
        stopped = local.worker_pids()
        for pid in stopped:
            os.kill(pid, signal.SIGSTOP)
        out = executor.run([ClusterTask(k, np.arange(3)) for k in range(1, 4)],
                           timeout_s=10.0)
        time.sleep(1.0)
        assert not set(stopped) & set(local.worker_pids())  # killed
    assert sorted(out) == [1, 2, 3]
    assert all("no answer within 10 s" in out[k].error and not out[k].retry for k in (1, 2))
    assert "no worker left" in out[3].error


def test_a_local_worker_lost_mid_run_costs_only_its_cluster(partitioned_run, monkeypatch,
                                                            caplog):
    """A local worker process killed (SIGKILL) while its cluster runs: Dask runs that cluster
    again on the other worker, the model is the one of the run without the fault, and the
    summary names the cluster that was run again."""
    import logging
    import signal

    from distributed import Client

    from gpsfm_colmap.controllers import cluster_local, partitioned
    from gpsfm_colmap.controllers.cluster_dask import START_TOPIC, _worker_pids
    from gpsfm_colmap.controllers.demo import make_demo_database
    from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper
    from gpsfm_colmap.report import log_summary

    clusters: list = []
    init = cluster_local.LocalDaskCluster.__init__

    def recording_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        clusters.append(self)

    inner = partitioned.reconstruct_cluster
    killed: list[int] = []

    def first_kills_a_worker(k, *args, **kwargs):
        """(the first cluster, here: once both workers have started theirs, one is killed)"""
        with Client(clusters[0].address, set_as_default=False) as c:
            for _ in range(600):
                starts = [m for _, m in c.get_events(START_TOPIC)]
                if len(starts) >= 2:
                    break
                time.sleep(0.1)
            assert len(starts) >= 2, "the workers did not start their clusters"
            pids = c.run_on_scheduler(_worker_pids)
            victim = starts[0]
            os.kill(pids[victim["worker"]], signal.SIGKILL)
            killed.append(victim["k"])
        return inner(k, *args, **kwargs)

    monkeypatch.setattr(cluster_local.LocalDaskCluster, "__init__", recording_init)
    monkeypatch.setattr(partitioned, "reconstruct_cluster", first_kills_a_worker)
    with tempfile.TemporaryDirectory() as d:
        make_demo_database(Path(d) / "database.db", num_images=24, seed=0)
        options = MapperOptions(cluster_workers=2, num_threads=2, partition=PartitionOptions(
            leaf_max_num_images=8, image_overlap=6))
        result = run_mapper(Path(d) / "database.db", options)
    (m,) = result.models
    (k,) = killed
    assert m.cluster_stage.rerun_elsewhere == {k: 2}
    with caplog.at_level(logging.INFO, logger="gpsfm_colmap"):
        log_summary(result)
    assert f"cluster {k + 1}: its worker was lost, run again on another worker" in caplog.text
    (ref,) = partitioned_run[0].models
    for ca, cb in zip(m.clusters, ref.clusters, strict=True):  # each cluster's model: the same
        a, b = ca.reconstruction, cb.reconstruction
        assert sorted(a.reg_image_ids()) == sorted(b.reg_image_ids())
        for i in a.reg_image_ids():
            pa, pb = a.image(i).cam_from_world(), b.image(i).cam_from_world()
            assert np.array_equal(pa.rotation.quat, pb.rotation.quat)
            assert np.array_equal(pa.translation, pb.translation)
    a, b = m.reconstruction, ref.reconstruction  # (merged and refined on two threads: Ceres')
    assert sorted(a.reg_image_ids()) == sorted(b.reg_image_ids())
    for i in a.reg_image_ids():
        pa, pb = a.image(i).cam_from_world(), b.image(i).cam_from_world()
        assert np.allclose(pa.rotation.quat, pb.rotation.quat, atol=1e-7)


@pytest.mark.parametrize("calibrate_once", [False, True])
def test_a_freeing_decision_reaches_later_clusters_from_their_upgrade_choice(
        tmp_path, monkeypatch, calibrate_once):
    """The first cluster's test frees the principal points (forced here: the demo's are at the
    centres).  Without calibrate-once, every later cluster has them freed from its upgrade
    choice on (the first tests after its choice), refines them freed, and does not test them
    itself.  (Deciding after the choice instead, as the first cluster does, moved the camera
    centres of four partitioned Strecha runs by +1.6 to +3.4 %: docs/performance.md, "The
    rules behind the defaults".)  With it, the later clusters run no upgrade choice and hold
    the first cluster's cameras, freed principal points included; the merged model refines
    them freed."""
    import dataclasses

    from gpsfm_colmap.controllers import component, finish
    from gpsfm_colmap.controllers.demo import make_demo_database
    from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper
    from gpsfm_colmap.processors import principal_points

    tests, in_choice, in_refinement = [], [], []
    real_check, real_choose = principal_points.check_principal_points, component.choose_upgrade
    real_refine = finish.refine_metric

    def freeing(rec, cams, o):
        checked = real_check(rec, cams, o)
        tests.append(checked)
        test, tested = checked
        return dataclasses.replace(test, free=True), tested

    def choose(problem, proj, sc, data, options):
        in_choice.append(options.metric_ba.refine_principal_point)
        return real_choose(problem, proj, sc, data, options)

    def refine(problem, registered, K, R, t, camera_params, data, options, *args, **kwargs):
        in_refinement.append((options.ba.refine_principal_point,
                              options.ba.principal_point_camera_ids))
        return real_refine(problem, registered, K, R, t, camera_params, data, options, *args,
                           **kwargs)

    monkeypatch.setattr(principal_points, "check_principal_points", freeing)
    monkeypatch.setattr(component, "choose_upgrade", choose)
    monkeypatch.setattr(finish, "refine_metric", refine)
    make_demo_database(tmp_path / "database.db", num_images=24, seed=0)
    options = MapperOptions(cluster_workers=1, calibrate_once=calibrate_once,
                            partition=PartitionOptions(leaf_max_num_images=8, image_overlap=6))
    (m,) = run_mapper(tmp_path / "database.db", options).models
    K = len(m.clusters)
    assert K >= 3 and len(tests) == 1  # the first cluster's test only
    assert len(in_refinement) == K + 1
    if not calibrate_once:
        assert in_choice == [False] + [True] * (K - 1)
        # every cluster refined them freed (the first from its own test, the others from
        # it), and the merged model too
        assert all(free and ids == (1,) for free, ids in in_refinement), in_refinement
        return
    assert in_choice == [False]  # the first cluster's only
    assert in_refinement[0] == (True, (1,)) and in_refinement[-1] == (True, (1,))
    assert all(not free for free, _ in in_refinement[1:-1]), in_refinement
    first = m.clusters[0].reconstruction.cameras[1]
    for c in m.clusters[1:]:
        assert c.reconstruction.cameras[1].principal_point_x == first.principal_point_x


def test_the_time_per_stage_adds_up_to_the_run(partitioned_run):
    """Wall-clock stages that add up to the run's total; the stages inside the clusters (CPU
    side by side on the workers) are shown apart, not added in."""
    result, _ = partitioned_run
    times = dict(result.times)
    total = times.pop("total")
    assert sum(times.values()) == pytest.approx(total, abs=0.01)
    assert "clusters" in times and "projective reconstruction" not in times
    assert result.cluster_times["projective reconstruction"] > 0


def test_the_first_cluster_calibrates_only_the_cameras_it_sees_often_enough():
    """A camera with fewer than CALIBRATION_MIN_IMAGES images in the first cluster is left
    out of the calibration (the clusters with its images self-calibrate); with none left,
    there is no calibration."""
    import dataclasses

    from gpsfm_colmap.controllers.mapper import MapperOptions
    from gpsfm_colmap.controllers.partitioned import CALIBRATION_MIN_IMAGES, first_calibration
    from gpsfm_colmap.controllers.plan import RunPlan
    from gpsfm_colmap.controllers.results import ModelResult

    pycolmap.set_random_seed(0)
    opt = pycolmap.SyntheticDatasetOptions()
    opt.num_rigs, opt.num_cameras_per_rig, opt.num_frames_per_rig = 2, 1, 6
    rec = pycolmap.synthesize_dataset(opt)
    cams = sorted(rec.cameras)
    assert len(cams) == 2
    # the second camera keeps only CALIBRATION_MIN_IMAGES - 1 of its images
    second = [i for i in rec.reg_image_ids() if rec.image(i).camera_id == cams[1]]
    deregister_images(rec, second[CALIBRATION_MIN_IMAGES - 1:])
    m = ModelResult(rec, np.array(sorted(rec.images)), {})
    plan = RunPlan.resolve(MapperOptions())
    calibration = first_calibration(m, plan)
    assert sorted(calibration) == [cams[0]]
    assert np.array_equal(calibration[cams[0]], rec.cameras[cams[0]].params)
    first = [i for i in rec.reg_image_ids() if rec.image(i).camera_id == cams[0]]
    deregister_images(rec, first[CALIBRATION_MIN_IMAGES - 1:])
    assert first_calibration(m, plan) is None
    assert first_calibration(m, dataclasses.replace(
        plan, options=dataclasses.replace(plan.options, calibrate_once=False))) is None
