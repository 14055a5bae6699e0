"""The clusters of a partitioned component on a Dask cluster (dask.distributed): the
ClusterExecutor (controllers.cluster_executor) behind ``--scheduler_address tcp://HOST:PORT``.

What crosses the network, and nothing else: the job (the component's images, keypoints, pairs,
tracks, F's and the run's options), pickled once, sent once to every worker as a worker plugin
(:class:`JobData`: the scheduler hands it to every worker, those that join later or come back
too, and a task depends on no data a lost worker could take with it); per task, its cluster's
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

import os
import pickle
import signal
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from distributed.diagnostics.plugin import WorkerPlugin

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
#: Seconds for the workers to take the job's data.
SETUP_TIMEOUT_S = 120.0
#: The scheduler's event topic of the clusters' starts ({"job", "k", "worker"} each).
START_TOPIC = "gpsfm-colmap-cluster-start"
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


#: On a worker: job id -> the job's pickled bytes (put there by :class:`JobData`).
_JOBS: dict[str, bytes] = {}


class JobData(WorkerPlugin):
    """The job's data as a Dask worker plugin: every worker of the cluster gets it once when
    it is registered, and so does every worker that connects later; unregistered (removed
    from the workers) when the run's executor closes.  (A plugin, not ``scatter``: scattered
    data lives on the workers it reached, so a worker lost before it was copied takes it with
    it, and the scheduler sends tasks where the data is rather than to an idle worker.)"""

    def __init__(self, job_id: str, data: bytes) -> None:
        self.job_id, self.data = job_id, data
        self.name = f"gpsfm-job-{job_id}"

    def setup(self, worker: Any) -> None:
        _JOBS[self.job_id] = self.data

    def teardown(self, worker: Any) -> None:
        _JOBS.pop(self.job_id, None)
        here = sys.modules.get("gpsfm_colmap.controllers.cluster_dask_worker")
        if here is not None:  # (the job unpickled there, and its database)
            here.forget_job(self.job_id)


def _run_on_worker(job_id: str, task: ClusterTask) -> tuple:
    """The task as a Dask worker runs it: controllers.cluster_dask_worker.run_cluster_task,
    imported there by name (that module imports the partitioned mapper, which imports this
    one)."""
    import importlib

    worker = importlib.import_module("gpsfm_colmap.controllers.cluster_dask_worker")
    data = _JOBS.get(job_id)
    if data is None:
        raise RuntimeError("this worker has not got the job's data")
    return worker.run_cluster_task(job_id, data, task)


def _worker_pids(dask_scheduler: Any) -> dict[str, int]:
    """Worker address -> its process id, run on the scheduler (``scheduler_info`` does not
    carry the pids)."""
    return {addr: ws.pid for addr, ws in dask_scheduler.workers.items()}


# -- on the driver ------------------------------------------------------------------------------
class DaskExecutor:
    """The clusters of one component on the Dask cluster at ``address`` (a running one, or a
    :class:`~gpsfm_colmap.controllers.cluster_local.LocalDaskCluster` given as ``local``,
    which this executor then ends with itself); a context manager.  Raises OSError when the
    scheduler cannot be reached or has no worker.

    At most one task per worker is in flight (the next is handed out when one ends), so the
    clusters start in their order, each on a free worker at once, and a task's time limit
    counts from its hand-over (for a task of ``start``, from ``decide``).  The job is
    sent in the background: the workers of a local cluster connect while the first
    cluster runs here."""

    def __init__(self, address: str, job: ClusterJob, max_workers: int | None = None,
                 local: Any = None) -> None:
        from distributed import Client, Variable

        self.local = local
        try:
            self.client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as e:
            if local is not None:
                local.close()
            raise OSError(f"cannot reach the Dask scheduler at {address}: {e}") from None
        try:
            if local is not None:  # (its workers are starting: not waited for)
                n = local.n_workers
            else:
                n = len(self.client.scheduler_info()["workers"])
                if n == 0:
                    self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
                    n = len(self.client.scheduler_info()["workers"])
            self.workers = n if max_workers is None else max(1, min(n, max_workers))
            self.threads = job.threads
            self.job_id = uuid.uuid4().hex
            data = pickle.dumps(job, protocol=pickle.HIGHEST_PROTOCOL)
            #: What each worker receives once (the job, pickled), in bytes.
            self.job_bytes = len(data)
            self._decision = Variable(f"gpsfm-pp-{self.job_id}", client=self.client)
        except BaseException:
            self._end_client()
            raise
        self._futures: dict[int, Any] = {}  # k -> future, in flight
        self._since: dict[int, float] = {}  # k -> when its time limit began (None: waits)
        self._awaiting: set[int] = set()
        self._decided = False
        self._given_up = 0  # tasks given up on a hung worker (each holds that worker)
        self._job: str | None = None  # the plugin's name, once every worker has the data
        self._pending: list[ClusterTask] = []
        self._setup_error: BaseException | None = None
        self._lock = threading.Lock()
        self._setup = threading.Thread(target=self._send_job, args=(data,), daemon=True,
                                       name="gpsfm-dask-job")
        self._setup.start()
        logger.info("clusters 2-%d on %s: %d worker(s) of %d thread(s), %.1f MB of data "
                    "sent to each", job.n_clusters,
                    "worker processes here (a local Dask cluster)" if local is not None
                    else f"the Dask scheduler {address}", n, job.threads,
                    self.job_bytes / 1e6)

    def __enter__(self) -> "DaskExecutor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(kill=exc[0] is not None)

    # -- the job's data, in the background ---------------------------------------------------
    def _send_job(self, data: bytes) -> None:
        try:
            t0 = time.monotonic()
            if self.local is not None:  # (its workers are starting: the plugin reaches
                # those connected; the others get it when they connect)
                self.client.wait_for_workers(1, timeout=SETUP_TIMEOUT_S)
            plugin = JobData(self.job_id, data)
            self.client.register_plugin(plugin, name=plugin.name)
            logger.debug("the job's data on the workers after %.2f s", time.monotonic() - t0)
            with self._lock:
                self._job = plugin.name
                for t in self._pending:
                    self._submit(t)
                self._pending.clear()
        except BaseException as e:  # (raised by _ready, in the mapper's thread)
            self._setup_error = e

    def _ready(self) -> None:
        self._setup.join()
        if self._setup_error is not None:
            raise self._setup_error

    def _submit(self, task: ClusterTask) -> None:
        """Hand ``task`` out (under the lock; before the workers have the job: when they
        have it)."""
        if self._job is None:
            self._pending.append(task)
        else:
            self._futures[task.k] = self.client.submit(
                _run_on_worker, self.job_id, task, key=f"gpsfm-cluster-{self.job_id}-{task.k}",
                pure=False)
        self._since[task.k] = time.monotonic()
        if task.await_decision:
            self._awaiting.add(task.k)

    def start(self, tasks: list[ClusterTask]) -> list[ClusterTask]:
        with self._lock:
            for t in tasks[: self.workers]:
                self._submit(t)
        return list(tasks[self.workers:])

    def decide(self, test: ClusterDecision | None) -> None:
        self._decision.set(pickle.dumps(test, protocol=pickle.HIGHEST_PROTOCOL))
        self._decided = True
        now = time.monotonic()
        for k in self._awaiting:  # (their time limit counts from now)
            self._since[k] = now
        self._awaiting.clear()

    def run(self, tasks: list[ClusterTask],
            on_done: Callable[[int, ClusterOutcome], None] | None = None,
            timeout_s: float | None = None) -> dict[int, ClusterOutcome]:
        if self._awaiting and not self._decided:
            raise RuntimeError("decide() first: the started tasks wait for the decision")
        self._ready()
        timeout_s = timeout_s or None  # (0: no limit)
        todo = list(tasks)
        out: dict[int, ClusterOutcome] = {}

        def finished(k: int, o: ClusterOutcome) -> None:
            out[k] = o
            self._futures.pop(k, None)
            if on_done is not None:
                on_done(k, o)

        while True:
            with self._lock:
                while todo and len(self._futures) < self.workers - self._given_up:
                    self._submit(todo.pop(0))
            if not self._futures:
                break
            time.sleep(0.2)  # (a poll: distributed.wait would want a default client)
            for k in [k for k, f in self._futures.items() if f.done()]:
                finished(k, self._outcome(self._futures[k]))
            now = time.monotonic()
            late = [k for k in self._futures
                    if timeout_s is not None and now - self._since[k] > timeout_s]
            if late:  # (a task that waited on its worker behind another: from its start)
                self._clock_from_starts(late)
            for k in [k for k in late if now - self._since[k] > timeout_s]:
                self._give_up(k)
                finished(k, ClusterOutcome(error=f"no answer within {timeout_s:g} s; given "
                                                 "up"))  # (not run again: it may hang here)
            if self.local is not None and self._futures and not self.local.worker_pids():
                for k in list(self._futures):  # every worker process is gone
                    finished(k, ClusterOutcome(error="no worker process left", retry=True))
            if self.workers - self._given_up <= 0:
                break
        for t in todo:  # every worker hung
            finished(t.k, ClusterOutcome(error="no worker left (each held by a cluster "
                                               "given up)"))
        return out

    def _clock_from_starts(self, ks: list[int]) -> None:
        """Tasks ``ks``' time limits from when their workers started them, where that is
        later than their hand-over (a scheduler may queue a task on a busy worker)."""
        try:
            events = self.client.get_events(START_TOPIC)
        except Exception as e:  # pragma: no cover - a scheduler gone
            logger.debug("the workers' events: %s", e)
            return
        wall, mono = time.time(), time.monotonic()
        for stamp, msg in events:
            k = int(msg.get("k", -1))
            if msg.get("job") == self.job_id and k in ks and k not in self._awaiting:
                started = mono - max(0.0, wall - float(stamp))  # (on this clock)
                self._since[k] = max(self._since[k], started)

    def _give_up(self, k: int) -> None:
        """Cancel task ``k`` (past its time limit); on a local cluster its worker process is
        killed too (a hang there would hold a core), elsewhere the worker is left to it."""
        future = self._futures[k]
        pid = None
        if self.local is not None:
            try:
                pids = self.client.run_on_scheduler(_worker_pids)
                for addr, keys in self.client.processing().items():
                    if future.key in keys:
                        pid = pids.get(addr)
            except Exception as e:  # pragma: no cover - a scheduler gone
                logger.debug("which worker holds %s: %s", future.key, e)
        future.cancel(force=True)
        if pid is not None:
            try:
                os.kill(int(pid), signal.SIGKILL)
            except OSError:  # pragma: no cover - it ended just now
                pass
        self._given_up += 1

    def rerun_elsewhere(self) -> dict[int, int]:
        """Cluster index -> how many times it was started, for the clusters Dask ran again
        after their worker was lost (each run logs its start: ``log_event``)."""
        try:
            events = self.client.get_events(START_TOPIC)
        except Exception as e:  # pragma: no cover - a scheduler gone
            logger.debug("the workers' events: %s", e)
            return {}
        starts: dict[int, int] = {}
        for _, msg in events:
            if msg.get("job") == self.job_id:
                starts[int(msg["k"])] = starts.get(int(msg["k"]), 0) + 1
        return {k: n for k, n in sorted(starts.items()) if n > 1}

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
        data there and disconnect; a local cluster is ended."""
        try:
            if not self._decided:  # (left set: a task that reaches its wait later ends too)
                self._decision.set(pickle.dumps(ABANDONED))
            elif not kill:
                self._decision.delete()  # (every task has ended: none waits any more)
            self._setup.join(timeout=SETUP_TIMEOUT_S)
            if self._futures:
                self.client.cancel(list(self._futures.values()), force=True)
                self._futures.clear()
            if self._job is not None and self.local is None:  # (a local cluster ends now)
                self.client.unregister_worker_plugin(self._job)
        except Exception as e:  # pragma: no cover - a lost scheduler
            logger.debug("Dask clean-up: %s", e)
        finally:
            self._end_client()

    def _end_client(self) -> None:
        try:
            self.client.close()
        finally:
            if self.local is not None:
                self.local.close()
