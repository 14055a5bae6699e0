"""The clusters of a partitioned component on a Dask cluster (dask.distributed): the
ClusterExecutor (controllers.cluster_executor) behind ``--scheduler_address tcp://HOST:PORT``.

What crosses the network, and nothing else: the job (the component's images, keypoints, pairs,
tracks, F's and the run's options) scattered once to every worker; per task, its cluster's
image ids and decision; back, the cluster's ModelResult with its
reconstruction as the bytes of COLMAP's binary files.  A worker reads nothing of the driver's
disk: pycolmap's track completion gets its database on the worker, written from the job's
data (io.database.write_sanitized_copy, as the driver writes its own).

Faults are Dask's: a worker or node lost mid-run has its tasks run again on the others (the
scheduler's own retries); a task Dask gives up on (``KilledWorker``) comes back with
``retry`` set and the mapper runs it itself.  A task hung past ``cluster_timeout_s`` — no task
finished for that long — is given up (cancelled; not run again).  Determinism: a worker runs
one cluster at a time (a process lock: the seed and numba's threads are the process's) with
the job's threads, and every cluster is seeded from the run's seed and its index, so the
model does not depend on which worker ran what.

The tasks handed out with ``start`` wait, after their projective reconstruction, for the
first cluster's decision (principal points, calibration): a Dask ``Variable`` named for this
job, which ``decide`` sets.
"""

from __future__ import annotations

import pickle
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from ..log import logger
from .cluster_executor import (
    ClusterJob,
    ClusterOutcome,
    ClusterTask,
    attach_reconstruction,
    detach_reconstruction,
)
from .plan import ClusterDecision

#: Seconds to reach the scheduler before the run gives up on it.
CONNECT_TIMEOUT_S = 30.0
#: The decision a run sets when it ends without one (an error, Ctrl-C): the tasks waiting
#: for it end instead of holding their worker.
ABANDONED = "abandoned"


def model_to_bytes(m: Any) -> dict[str, bytes]:
    """``m``'s reconstruction as COLMAP binary files' bytes (name -> bytes), detached from
    ``m`` (pycolmap objects do not pickle)."""
    with tempfile.TemporaryDirectory(prefix="gpsfm_cluster_") as d:
        m.reconstruction.write_binary(d)
        files = {p.name: p.read_bytes() for p in Path(d).iterdir()}
    detach_reconstruction(m)
    return files


def model_from_bytes(m: Any, files: dict[str, bytes]) -> Any:
    """``m`` with its reconstruction read back from :func:`model_to_bytes`'s files."""
    import pycolmap

    with tempfile.TemporaryDirectory(prefix="gpsfm_cluster_") as d:
        for name, data in files.items():
            (Path(d) / name).write_bytes(data)
        rec = pycolmap.Reconstruction(d)
    return attach_reconstruction(m, rec)


def _run_on_worker(job_id: str, job: ClusterJob, task: ClusterTask) -> tuple:
    """The task as a Dask worker runs it: controllers.cluster_dask_worker.run_cluster_task,
    imported there by name (that module imports the partitioned mapper, which imports this
    one)."""
    import importlib

    worker = importlib.import_module("gpsfm_colmap.controllers.cluster_dask_worker")
    return worker.run_cluster_task(job_id, job, task)


# -- on the driver ------------------------------------------------------------------------------
class DaskExecutor:
    """The clusters of one component on the Dask cluster at ``address``; a context manager.
    Raises OSError when the scheduler cannot be reached or has no worker."""

    def __init__(self, address: str, job: ClusterJob, max_workers: int | None = None) -> None:
        from distributed import Client, Variable

        try:
            self.client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise OSError(f"cannot reach the Dask scheduler at {address}: {e}") from None
        try:
            n = len(self.client.scheduler_info()["workers"])
            if n == 0:
                self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
                n = len(self.client.scheduler_info()["workers"])
            self.workers = n if max_workers is None else max(1, min(n, max_workers))
            self.threads = job.threads
            self.job_id = uuid.uuid4().hex
            #: What each worker receives once (the job, pickled), in bytes.
            self.job_bytes = len(pickle.dumps(job, protocol=pickle.HIGHEST_PROTOCOL))
            # (hash=False: a key of its own, not one derived from the content, so another
            # run's clean-up cannot take this run's data)
            self._job = self.client.scatter(job, broadcast=True, hash=False)
            self._decision = Variable(f"gpsfm-pp-{self.job_id}", client=self.client)
        except BaseException:
            self.client.close()
            raise
        self._futures: dict[int, Any] = {}
        self._decided = False
        self.timeout_s = job.options.cluster_timeout_s or None
        logger.info("clusters on the Dask scheduler %s (%d worker(s); %.1f MB of data sent "
                    "to each)", address, n, self.job_bytes / 1e6)

    def __enter__(self) -> "DaskExecutor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(kill=exc[0] is not None)

    def _submit(self, task: ClusterTask) -> None:
        self._futures[task.k] = self.client.submit(
            _run_on_worker, self.job_id, self._job, task, key=f"gpsfm-cluster-{self.job_id}-"
            f"{task.k}", pure=False)

    def start(self, tasks: list[ClusterTask]) -> list[ClusterTask]:
        for t in tasks[: self.workers]:
            self._submit(t)
        return list(tasks[self.workers:])

    def decide(self, test: ClusterDecision | None) -> None:
        self._decision.set(pickle.dumps(test, protocol=pickle.HIGHEST_PROTOCOL))
        self._decided = True

    def run(self, tasks: list[ClusterTask],
            on_done: Callable[[int, ClusterOutcome], None] | None = None,
            timeout_s: float | None = None) -> dict[int, ClusterOutcome]:
        if self._futures and not self._decided:
            raise RuntimeError("decide() first: the started tasks wait for the decision")
        timeout_s = timeout_s or None  # (0: no limit)
        for t in tasks:
            self._submit(t)
        out: dict[int, ClusterOutcome] = {}
        pending = dict(self._futures)
        last = time.monotonic()
        while pending:
            time.sleep(0.2)  # (a poll: distributed.wait would want a default client)
            for k in [k for k, f in pending.items() if f.done()]:
                out[k] = self._outcome(pending.pop(k))
                last = time.monotonic()
                if on_done is not None:
                    on_done(k, out[k])
            if pending and timeout_s is not None and time.monotonic() - last > timeout_s:
                for k, f in pending.items():
                    f.cancel()
                    out[k] = ClusterOutcome(error=f"no answer within {timeout_s:.0f} s; given "
                                                  "up")  # (not run again: it may hang here)
                    if on_done is not None:
                        on_done(k, out[k])
                pending.clear()
        self._futures.clear()
        return out

    @staticmethod
    def _outcome(future: Any) -> ClusterOutcome:
        from distributed import KilledWorker

        try:
            m, files, times = future.result()
        except KilledWorker as e:  # the scheduler gave up on the workers that ran it
            return ClusterOutcome(error=f"its workers died ({e})", retry=True)
        except Exception as e:  # (reconstruct_cluster catches the cluster's own failures:
            # this is the transport's — a lost scheduler, a worker that cannot load the job)
            return ClusterOutcome(error=f"{type(e).__name__}: {e}".replace("\n", " "),
                                  retry=True)
        if m is not None:
            m = model_from_bytes(m, files)
        return ClusterOutcome(m, times)

    def close(self, kill: bool = False) -> None:
        """Cancel what is left (nothing is left running on the workers for this run: a task
        that waits for the decision is woken by :data:`ABANDONED` and ends), forget the job's
        data there and disconnect."""
        try:
            if not self._decided:  # (left set: a task that reaches its wait later ends too)
                self._decision.set(pickle.dumps(ABANDONED))
            elif not kill:
                self._decision.delete()  # (every task has ended: none waits any more)
            if self._futures:
                self.client.cancel(list(self._futures.values()), force=True)
                self._futures.clear()
            self.client.cancel([self._job], force=True)
        except Exception as e:  # pragma: no cover - a lost scheduler
            logger.debug("Dask clean-up: %s", e)
        finally:
            self.client.close()
