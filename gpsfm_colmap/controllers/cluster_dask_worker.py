"""A Dask worker's side of controllers.cluster_dask: one cluster of a partitioned component
from the job the worker got once (cluster_dask.JobData), its database written there from
the job's data."""

from __future__ import annotations

import dataclasses
import os
import pickle
import tempfile
import threading
from pathlib import Path
from typing import Any

from ..estimators.linalg import BLASThreads
from ..log import StageTimer, logger, quiet_pycolmap
from .cluster_dask import ABANDONED, START_TOPIC, model_to_bytes
from .cluster_executor import ClusterJob, ClusterTask
from .partitioned import reconstruct_cluster
from .plan import ClusterDecision, RunPlan

#: One cluster at a time in a worker process (the seed and numba's thread pool are the
#: process's), whatever the worker's thread count.
_worker_lock = threading.Lock()
#: job id -> (the job, its inputs with this worker's own database copy): unpickled and
#: written once per job.
_worker_jobs: dict[str, tuple[ClusterJob, Any]] = {}
_worker_dirs: list[tempfile.TemporaryDirectory] = []


def _job_here(job_id: str, data: bytes) -> tuple[ClusterJob, Any]:
    """The job (from the bytes the driver sent once: unpickled here once, not by Dask on
    every transfer) and its inputs with a database of this worker's own."""
    if job_id not in _worker_jobs:
        job: ClusterJob = pickle.loads(data)
        database = None
        for d in _worker_dirs:  # (the last job's copy: one job at a time is kept)
            d.cleanup()
        _worker_dirs.clear()
        if job.database is not None:  # (inputs.database_copy is the driver's: not read here)
            from distributed import get_worker

            # (in the worker's own scratch folder, which Dask removes when the worker ends,
            # and a local cluster's with its folder: a killed worker leaves nothing in /tmp)
            d = tempfile.TemporaryDirectory(prefix="gpsfm_worker_",
                                            dir=get_worker().local_directory)
            _worker_dirs.append(d)
            database = Path(d.name) / "database.db"
            database.write_bytes(job.database)
        inputs = dataclasses.replace(job.inputs, database_copy=database)
        _worker_jobs.clear()  # (one job at a time is kept)
        _worker_jobs[job_id] = (job, inputs)
    return _worker_jobs[job_id]


#: glibc's malloc thresholds a worker resets when it was started with MALLOC_TRIM_THRESHOLD_
#: (a ``dask worker``'s nanny sets 65536 for its worker process): with it set, glibc gives
#: every block above 128 KiB its own mmap and every freed 64 KiB back to the system, so each of
#: the clusters' numpy arrays is page-faulted in anew -- a cluster of a 1,000-image survey ran
#: at half speed.  These are glibc's own dynamic thresholds' ceilings (mallopt's M_TRIM_THRESHOLD
#: and M_MMAP_THRESHOLD).
_MALLOC_THRESHOLDS = {-1: 64 << 20, -3: 32 << 20}
_malloc_reset: list[bool] = []


def _malloc_as_usual() -> None:
    """Undo a MALLOC_TRIM_THRESHOLD_ of this process's environment (once; glibc only)."""
    if _malloc_reset or "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return
    _malloc_reset.append(True)
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        for param, value in _MALLOC_THRESHOLDS.items():
            libc.mallopt(param, value)
        logger.debug("malloc thresholds reset (MALLOC_TRIM_THRESHOLD_ was %s)",
                     os.environ["MALLOC_TRIM_THRESHOLD_"])
    except (OSError, AttributeError):  # not glibc: nothing to undo
        pass


def forget_job(job_id: str) -> None:
    """Drop the job ``job_id`` and its database here (its run has ended)."""
    if _worker_jobs.pop(job_id, None) is not None:
        for d in _worker_dirs:
            d.cleanup()
        _worker_dirs.clear()


def run_cluster_task(job_id: str, data: bytes, task: ClusterTask
                     ) -> tuple[Any, dict[str, bytes] | None, dict[str, float]]:
    """One cluster on a Dask worker: (the ModelResult without its reconstruction, or None;
    the reconstruction's files; seconds per stage)."""
    def awaited() -> ClusterDecision | None:
        from distributed import Variable, get_client, get_worker

        # No time limit here (the driver's is the run's); a run that ends without a decision
        # sets ABANDONED, and a task the scheduler has let go (its driver is gone) ends too.
        variable = Variable(f"gpsfm-pp-{job_id}", client=get_client())
        worker = get_worker()
        key = worker.get_current_task()
        while True:
            try:
                test = pickle.loads(variable.get(timeout=5.0))
                break
            except TimeoutError:
                ts = worker.state.tasks.get(key)
                if ts is None or ts.state in ("cancelled", "released", "forgotten"):
                    raise RuntimeError("the run ended before its cluster decision"
                                       ) from None
        if isinstance(test, str) and test == ABANDONED:
            raise RuntimeError("the run ended before its cluster decision")
        return test

    from distributed import get_worker

    with _worker_lock, quiet_pycolmap():
        worker = get_worker()
        # (each start is logged: a cluster started twice was run again after a lost worker)
        worker.log_event(START_TOPIC, {"job": job_id, "k": int(task.k),
                                       "worker": worker.address})
        _malloc_as_usual()
        job, inputs = _job_here(job_id, data)
        logger.setLevel(job.log_level)
        timer = StageTimer()
        plan = RunPlan.resolve(job.options, job.threads).under(task.decision)
        # (BLAS on the job's threads too: a ``dask worker`` started without
        # OPENBLAS_NUM_THREADS has one BLAS thread per core, and several such workers on a
        # node oversubscribe it; numba's pool is set by RunPlan.resolve)
        with BLASThreads(job.threads):
            m = reconstruct_cluster(task.k, task.image_ids, job.n_clusters, inputs, job.graph,
                                    plan, timer, awaited if task.await_decision else None)
        files = model_to_bytes(m) if m is not None else None
        return m, files, timer.times
