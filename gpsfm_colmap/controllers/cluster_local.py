"""The Dask cluster a run starts on this machine when it is given none (no
``--scheduler_address``): a scheduler in this process and ``n`` worker processes, each a
fresh interpreter (controllers.cluster_local_worker).  The clusters then run on it through
the same executor as on any Dask cluster (controllers.cluster_dask), so one machine and many
take one path.

Why not ``distributed.LocalCluster``: its workers are ``multiprocessing`` children, and the
spawn and forkserver methods import the caller's main module again (a user's script without an
``if __name__ == "__main__"`` guard would run its mapping twice), while forking a process
whose numba/OpenMP and BLAS threads have started is unsafe.  A worker here is started with
``python -m``, as ``dask worker`` is, from a folder of the run's own (a module in the caller's
working directory cannot shadow one of the package's), with its BLAS and OpenMP threads set
in its environment before anything starts them.  It ignores Ctrl-C (the run's to handle) and
ends with this process (Linux: the parent-death signal; elsewhere when the scheduler is gone).

Nothing is left behind: :meth:`LocalDaskCluster.close` ends the workers and removes their
folder (the workers' scratch space).
"""

from __future__ import annotations

import asyncio
import logging
import os
import site
import sys
import tempfile
from pathlib import Path

from distributed.deploy.spec import ProcessInterface

from ..log import logger

#: distributed's own loggers in this process (its scheduler, the cluster's manager): only
#: their errors reach the user (what concerns the run is logged by the executor).
DISTRIBUTED_LOG_LEVEL = logging.ERROR


def worker_environment(threads: int) -> dict[str, str]:
    """The environment of a worker process: BLAS, OpenMP and numba on ``threads`` threads
    (set before the libraries start their pools), and the package this process imported on
    its path also when it runs from a source tree (an installed one is there already)."""
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
              "NUMBA_NUM_THREADS"):
        env[k] = str(threads)
    root = str(Path(__file__).resolve().parents[2])
    if root not in site.getsitepackages() + [site.getusersitepackages()]:
        env["PYTHONPATH"] = os.pathsep.join(
            [root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


class WorkerProcess(ProcessInterface):
    """One worker process of a :class:`LocalDaskCluster` (the spec that
    ``distributed.SpecCluster`` starts and ends)."""

    def __init__(self, scheduler: str, threads: int, directory: str,
                 name: str | int | None = None) -> None:
        self.scheduler, self.threads, self.directory = scheduler, threads, directory
        self.name = name
        self.process: asyncio.subprocess.Process | None = None
        super().__init__()

    async def start(self) -> None:
        self.process = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "gpsfm_colmap.controllers.cluster_local_worker",
            self.scheduler, self.directory, str(self.name), stdin=asyncio.subprocess.DEVNULL,
            env={**worker_environment(self.threads), "TMPDIR": self.directory},
            cwd=self.directory)  # (its temporary files in the run's folder: removed with it)
        await super().start()

    async def close(self) -> None:
        if self.process is not None and self.process.returncode is None:
            try:
                self.process.kill()
            except ProcessLookupError:  # pragma: no cover - it ended just now
                pass
            await self.process.wait()
        self.process = None
        await super().close()


class LocalDaskCluster:
    """A scheduler here and ``n_workers`` worker processes of ``threads`` threads each, one
    task at a time each; a context manager.  Starting returns at once (the workers connect
    while the run goes on); :attr:`address` is the scheduler's."""

    def __init__(self, n_workers: int, threads: int = 1) -> None:
        import dask
        from distributed import Scheduler, SpecCluster

        self.n_workers, self.threads = n_workers, threads
        self._tmp = tempfile.TemporaryDirectory(prefix="gpsfm_dask_",
                                                ignore_cleanup_errors=True)
        directory = self._tmp.name
        worker = {"cls": WorkerProcess, "options": {"threads": threads,
                                                      "directory": directory}}
        try:
            # One task on a single-threaded worker at a time, none queued behind it (Dask's
            # default sends a second: a cluster would wait there while another worker idles).
            with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
                self.cluster = SpecCluster(
                    scheduler={"cls": Scheduler, "options": {
                        "host": "127.0.0.1", "port": 0, "dashboard": False,
                        "dashboard_address": None}},
                    workers={i: worker for i in range(n_workers)}, worker=worker,
                    silence_logs=DISTRIBUTED_LOG_LEVEL, name="gpsfm-colmap")
        except BaseException:
            self._tmp.cleanup()
            raise
        self.address: str = self.cluster.scheduler_address
        logger.debug("local Dask cluster at %s: %d worker process(es) of %d thread(s)",
                     self.address, n_workers, threads)

    def __enter__(self) -> "LocalDaskCluster":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def worker_pids(self) -> list[int]:
        """The worker processes still running (their process ids)."""
        return [w.process.pid for w in self.cluster.workers.values()
                if getattr(w, "process", None) is not None and w.process.returncode is None]

    def close(self) -> None:
        """End the workers and the scheduler, and remove the workers' folder."""
        try:
            self.cluster.close(timeout=30)
        except Exception as e:  # pragma: no cover - a cluster already half gone
            logger.debug("local Dask cluster close: %s", e)
        finally:
            self._tmp.cleanup()
