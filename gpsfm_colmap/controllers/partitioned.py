"""The partitioned component mapper: a component too large for one projective frame.

    partition into overlapping clusters (the one with the      processors.partition
    fewest suspect and planar pairs first)
    -> every cluster as a component of its own                 controllers.component
       (the first here, self-calibrated; the others on an      controllers.cluster_executor,
        executor's workers, each upgraded with the first       controllers.cluster_dask
        cluster's cameras and principal-point decision
        (calibrate once); a cluster whose worker died runs here)
    -> merge by the shared images                              estimators.cluster_merge
    -> metric refinement of the whole component from the merged cameras (images no merged
       cluster placed: by absolute pose) -> verification       controllers.finish
    -> final BA -> size check                                  controllers.finish
"""

from __future__ import annotations

import dataclasses
import logging
import pickle
from pathlib import Path

import numpy as np

from ..errors import ExecutorUnavailable
from ..estimators.cluster_merge import merge_clusters
from ..estimators.kernels import set_num_threads
from ..log import StageTimer, logger, progress
from ..processors.partition import Cluster, calibrating_cluster_first, partition_view_graph
from ..scene.view_graph import ViewGraph
from .cluster_executor import ClusterExecutor, ClusterJob, ClusterOutcome, ClusterTask
from .component import AwaitDecision, component_problem, reconstruct_component
from .finish import ComponentInputs, Start, finish, refine_and_verify
from .plan import ClusterDecision, RunPlan, seed_pycolmap
from .results import ClusterStageResult, ModelResult


def reconstruct_partitioned(inputs: ComponentInputs, graph: ViewGraph, plan: RunPlan,
                            timer: StageTimer, cluster_timer: StageTimer) -> ModelResult | None:
    """The component ``graph`` as overlapping clusters, merged, refined and verified as one
    model; None when it gives no model.  ``cluster_timer``: the seconds of the stages inside
    the clusters, summed over the clusters wherever they ran."""
    options = plan.options
    with timer("partition"):
        clusters = partition_view_graph(graph, options.partition)
        if options.calibrate_once:  # (the first cluster calibrates the others)
            clusters = calibrating_cluster_first(clusters, graph, inputs.down_weighted)
    logger.info("component of %d images cut into %d clusters of %s images (leaves of at most "
                "%d, %d shared with the neighbours)", graph.n_images, len(clusters),
                "/".join(str(c.image_ids.size) for c in clusters),
                options.partition.leaf_max_num_images, options.partition.image_overlap)
    with timer("clusters"):
        stage = cluster_stage(clusters, inputs, graph, plan, cluster_timer)
    models, pp_test = stage.models, stage.principal_points
    if all(m is None for m in models):
        return None
    seed_pycolmap(options.seed)  # the merge's RANSAC and absolute poses: the same draws
    with timer("cluster merge"):  # whoever ran the clusters
        merged = merge_clusters([None if m is None else m.reconstruction for m in models],
                                [c.leaf for c in clusters], options.cluster_merge)
    for a in merged.alignments:
        if not a.accepted:
            logger.warning("cluster %d/%d not merged: %s", a.cluster + 1, len(clusters), a.why)
    logger.info("cluster merge: %d of %d clusters in one frame (%d images; the shared cameras "
                "agree to a median %s deg after the alignments)", len(merged.merged_clusters),
                len(clusters), merged.image_ids.size,
                ", ".join(f"{a.rotation_deg:.3f}" for a in merged.alignments
                          if a.accepted and a.target >= 0) or "-")
    problem = component_problem(inputs, graph, options)
    registered = np.isin(problem.image_ids, merged.image_ids)
    if not np.array_equal(problem.image_ids[registered], merged.image_ids):  # K, R, t order
        raise ValueError("the merged images are not the component's, in its order")
    start = Start(registered, {int(v): "in no cluster whose model was merged"
                               for v in np.flatnonzero(~registered)},
                  merged.K, merged.R, merged.t, merged.camera_params)
    # The merged cameras are the clusters' (each refined on its own images, the overlaps
    # aligned): their metric BA runs to ClusterMergeOptions.function_tolerance, tighter than
    # the 1e-3 that suffices after a BA of the core tracks.
    plan = plan.decided(pp_test)
    merged_ba = dataclasses.replace(plan.metric_ba(), function_tolerance=min(
        options.metric_ba.function_tolerance, options.cluster_merge.function_tolerance))
    m = refine_and_verify(problem, start, graph, inputs, plan, timer, metric_ba=merged_ba,
                          register_first=True)
    if m is None:
        return None
    m.principal_points, m.clusters, m.merge, m.cluster_stage = pp_test, models, merged, stage
    return finish(m, dataclasses.replace(
        merged_ba, function_tolerance=options.cluster_merge.final_function_tolerance),
        options, timer)


def reconstruct_cluster(k: int, image_ids: np.ndarray, n_clusters: int,
                        inputs: ComponentInputs, graph: ViewGraph, plan: RunPlan,
                        timer: StageTimer, await_decision: AwaitDecision | None = None
                        ) -> ModelResult | None:
    """Cluster ``k`` (``image_ids`` of the component's ``graph``) as a component of its own,
    one projective reconstruction, without its final BA; None when it gives no verified model.
    pycolmap's random seed is set from the seed and ``k``: the same model in this process or
    in a worker."""
    seed_pycolmap((int(plan.options.seed) + k) % 2**31)
    label = f"cluster {k + 1}/{n_clusters}"
    logger.info("%s: %d images", label, len(image_ids))
    # One projective reconstruction per cluster: a cluster that no upgrade explains is not
    # built again from every triplet (its images are placed by absolute pose on the merged
    # clusters' points instead, as the metric stage places any image no triplet reached).
    # All upgrade candidates are tried, and a cluster goes on with the best even when none
    # explains half of its core observations: a wrong cluster is the merge's to reject
    # (dropping such clusters lost more images than it saved).
    try:
        m = reconstruct_component(inputs, graph.subgraph(image_ids), plan, timer,
                                  final_ba=False, retry=False, await_decision=await_decision)
    except Exception as e:  # one cluster's failure leaves its images to the others
        logger.warning("%s failed: %s: %s", label, type(e).__name__, e,
                       exc_info=logger.isEnabledFor(logging.DEBUG))
        return None
    if m is None:
        logger.warning("%s: no model; its images are left to the others' points", label)
        return None
    if not m.verified:
        logger.warning("%s: its model failed verification; not merged", label)
        return None
    return m


def component_inputs(inputs: ComponentInputs, graph: ViewGraph) -> ComponentInputs:
    """``inputs`` with only the images, keypoints, pairs and tracks of ``graph``'s component
    (what the cluster workers get: each holds a copy)."""
    data = inputs.data
    ids = set(graph.image_ids.tolist())
    images = {i: im for i, im in data.images.items() if i in ids}
    cams = {im.camera_id for im in images.values()}
    data = dataclasses.replace(
        data, images=images, cameras={c: v for c, v in data.cameras.items() if c in cams},
        keypoints={i: v for i, v in data.keypoints.items() if i in ids}, pairs=list(graph.pairs))
    return dataclasses.replace(inputs, data=data,
                               tracks=inputs.tracks.subset(graph.image_ids.tolist()),
                               F={p.pair_id: inputs.F[p.pair_id] for p in graph.pairs})


def open_executor(n_clusters: int, inputs: ComponentInputs, graph: ViewGraph,
                  plan: RunPlan) -> ClusterExecutor | None:
    """Dask workers for clusters 2, 3, ... (started now: their start-up overlaps the first
    cluster): the scheduler at ``scheduler_address``, else a local cluster of
    ``cluster_workers`` worker processes (controllers.cluster_local); or None: the clusters
    run one after the other here."""
    from .cluster_dask import DaskExecutor

    options = plan.options
    if n_clusters <= 1:
        return None
    local = None
    if not options.scheduler_address:
        workers = min(options.num_threads if options.cluster_workers <= 0
                      else options.cluster_workers, n_clusters - 1)
        if workers <= 1:
            return None
        threads = max(1, options.num_threads // workers)
    else:  # (one thread a cluster: a Dask cluster grows by its workers)
        threads = 1
    part = component_inputs(inputs, graph)
    # The run's private database copy travels with the job, the one the clusters run here
    # complete their tracks from: a copy of only the component's part (fewer bytes) gave
    # pycolmap's track completion other images and ids, and the workers' clusters other
    # models than the same clusters run here (rotations apart by up to 1e-3 at 198 images).
    database = (Path(inputs.database_copy).read_bytes() if inputs.database_copy is not None
                else None)
    job = ClusterJob(part, graph, options, n_clusters, threads=threads,
                     log_level=logger.getEffectiveLevel(), database=database)
    if options.scheduler_address:
        try:
            return DaskExecutor(options.scheduler_address, job)
        except (OSError, ValueError, TypeError) as e:  # (unreachable; a malformed address)
            raise ExecutorUnavailable(f"{e}; check --scheduler_address, or leave it out to run "
                                      "the clusters on this machine.") from None
    try:
        from .cluster_local import LocalDaskCluster

        local = LocalDaskCluster(workers, threads)
        executor = DaskExecutor(local.address, job, local=local)
    except (OSError, RuntimeError, pickle.PicklingError, ValueError) as e:
        logger.warning("no worker processes (%s: %s); the clusters run one after the other "
                       "here", type(e).__name__, e)
        return None
    return executor


def cluster_stage(clusters: list[Cluster], inputs: ComponentInputs, graph: ViewGraph,
                  plan: RunPlan, cluster_timer: StageTimer) -> ClusterStageResult:
    """Every cluster as a component of its own (reconstruct_cluster): the first here while
    the executor's workers start on the next ones, its decision (principal points,
    calibration) for the others, the others on the workers (or here, one after the other),
    a cluster whose worker died run again here."""
    K = len(clusters)
    executor = open_executor(K, inputs, graph, plan)
    # A cluster run here (the first; one whose worker died) gets a worker's threads, not all
    # of them: with several threads Ceres and numba sum in an order of their own, so the
    # first cluster's model and its decision (for every cluster) would change
    # from run to run.  Single-threaded, every cluster's model is the same whoever runs it.
    here = plan if executor is None else plan.with_threads(executor.threads)
    models: list[ModelResult | None] = [None] * K
    errors: dict[int, str] = {}
    rerun: list[int] = []
    elsewhere: dict[int, int] = {}
    # Focal-length priors for every camera (EXIF): the calibration is decided before any
    # cluster runs, and every cluster, the first too, is upgraded with it.
    prior = prior_calibration(inputs, graph, plan)
    if prior is not None:
        logger.info("calibrated once from the database's focal-length priors: every cluster "
                    "is upgraded with them (%s)", calibration_text(prior, inputs))
        here = here.under(ClusterDecision(None, prior))
    try:
        started: set[int] = set()
        if executor is not None:
            # The workers start on clusters 2, 3, ... now; each waits for the first cluster's
            # decision before its metric upgrade (none to wait for with the priors).
            n = executor.workers
            left = executor.start([
                ClusterTask(k, clusters[k].image_ids, await_decision=True) if prior is None
                else ClusterTask(k, clusters[k].image_ids, ClusterDecision(None, prior))
                for k in range(1, 1 + n)])
            started = set(range(1, 1 + n)) - {t.k for t in left}
        models[0] = reconstruct_cluster(0, clusters[0].image_ids, K, inputs, graph, here,
                                        cluster_timer)
        pp_test = models[0].principal_points if models[0] is not None else None
        decision = ClusterDecision(pp_test, prior if prior is not None
                                   else first_calibration(models[0], plan))
        if decision.calibration is not None and prior is None:
            logger.info("calibrated once: the other clusters are upgraded with cluster 1's "
                        "cameras (%s)", calibration_text(decision.calibration, inputs))
        if executor is not None:
            try:
                executor.decide(decision)
            except Exception as e:  # (e.g. the Dask scheduler lost): the clusters run here
                logger.warning("the cluster executor failed (%s: %s); the clusters left run "
                               "here", type(e).__name__, e)
                executor.close(kill=True)
                executor = None
        # The first cluster's principal-point test decides for the others and the merge (one
        # test instead of one per cluster: the same cameras), and its cameras are theirs.
        here = here.under(decision)
        if executor is not None:
            finished = [1]

            def done(k: int, outcome: ClusterOutcome) -> None:
                for name, t in outcome.times.items():
                    cluster_timer.times[name] = cluster_timer.times.get(name, 0.0) + t
                if outcome.error:
                    logger.warning("cluster %d/%d failed: %s", k + 1, K, outcome.error)
                finished[0] += 1
                logger.info("clusters: %d/%d done (cluster %d: %s)", finished[0], K, k + 1,
                            "a model" if outcome.model is not None else "no model")
            try:
                outcomes = executor.run([ClusterTask(k, clusters[k].image_ids, decision)
                                         for k in range(1, K) if k not in started],
                                        on_done=done, timeout_s=plan.options.cluster_timeout_s)
            except Exception as e:  # (the transport itself failed): what is left runs here
                logger.warning("the cluster executor failed (%s: %s); the clusters left run "
                               "here", type(e).__name__, e)
                executor.close(kill=True)
                executor = None
                outcomes = {k: ClusterOutcome(error=f"the executor failed ({e})", retry=True)
                            for k in range(1, K)}
            for k, o in outcomes.items():
                models[k] = o.model
                if o.error:
                    errors[k] = o.error
            # A cluster whose worker process died (killed for memory, a crash) runs here.
            lost = rerun = sorted(k for k, o in outcomes.items() if o.retry)
            if executor is not None:  # (Dask's own reruns on another worker)
                elsewhere = {k: n for k, n in executor.rerun_elsewhere().items()
                             if k not in lost}
        else:
            lost = list(range(1, K))
        for k in progress(lost, "clusters", unit="cluster"):
            models[k] = reconstruct_cluster(k, clusters[k].image_ids, K, inputs, graph, here,
                                            cluster_timer)
    except BaseException:
        if executor is not None:  # the run is abandoned (an error, Ctrl-C): end them at once
            executor.close(kill=True)
            executor = None
        raise
    finally:
        set_num_threads(plan.num_threads)  # numba's pool is the process's (here)
        if executor is not None:
            executor.close()
    if pp_test is None:  # the first cluster with a test (each tested itself)
        pp_test = next((m.principal_points for m in models
                        if m is not None and m.principal_points is not None), None)
    return ClusterStageResult(models, pp_test, errors, rerun, decision.calibration, elsewhere)


#: A camera is calibrated by the first cluster when it has at least this many of its images
#: (fewer tell its focal length poorly; the clusters with its other images self-calibrate).
CALIBRATION_MIN_IMAGES = 5


def first_calibration(m: ModelResult | None, plan: RunPlan) -> dict[int, np.ndarray] | None:
    """The component's calibration from the first cluster's model (camera_id -> (p,) the
    refined parameters of each camera with ``CALIBRATION_MIN_IMAGES`` images there), or None:
    no verified model, no such camera, or ``calibrate_once`` off.  (Where every image has a
    camera of its own, as COLMAP's feature extractor makes them without
    ``--ImageReader.single_camera``, there is none, and every cluster self-calibrates.)"""
    if m is None or not m.verified or not plan.options.calibrate_once:
        return None
    rec = m.reconstruction
    count: dict[int, int] = {}
    for i in rec.reg_image_ids():
        c = int(rec.image(i).camera_id)
        count[c] = count.get(c, 0) + 1
    return {c: np.array(rec.cameras[c].params, dtype=float) for c in sorted(count)
            if count[c] >= CALIBRATION_MIN_IMAGES} or None


def prior_calibration(inputs: ComponentInputs, graph: ViewGraph,
                      plan: RunPlan) -> dict[int, np.ndarray] | None:
    """The component's calibration from the database (camera_id -> (p,) its parameters) when
    every camera of ``graph``'s images has a focal-length prior (EXIF), else None (or with
    ``calibrate_once`` off).  A prior that does not fit a cluster's projective frame is
    refused there like any calibration: that cluster self-calibrates
    (controllers.component.reconstruct_frame)."""
    if not plan.options.calibrate_once:
        return None
    data = inputs.data
    cams = sorted({int(data.images[int(i)].camera_id) for i in graph.image_ids})
    if not all(data.cameras[c].has_prior_focal_length and data.cameras[c].model_known
               for c in cams):
        return None
    return {c: np.array(data.cameras[c].params, dtype=float) for c in cams}


def calibration_text(calibration: dict[int, np.ndarray], inputs: ComponentInputs) -> str:
    """The calibration's focal lengths in words (camera_id: px)."""
    from ..scene.camera import mean_focal_length

    parts = []
    for c, params in calibration.items():
        cam = inputs.data.cameras[c]
        f = mean_focal_length(dataclasses.replace(cam, params=params))
        parts.append(f"camera {c}: focal length {f:.1f} px")
    return ", ".join(parts)
