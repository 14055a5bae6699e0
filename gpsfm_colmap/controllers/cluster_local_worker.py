"""A worker process of controllers.cluster_local: ``python -m
gpsfm_colmap.controllers.cluster_local_worker SCHEDULER DIRECTORY NAME`` — a
``distributed.Worker`` of one thread (one cluster at a time) that serves the scheduler at
SCHEDULER until it is ended, with its scratch space in DIRECTORY."""

from __future__ import annotations

import sys


def _end_with_parent() -> None:
    """Linux: this process is killed when the process that started it ends (a driver killed
    with SIGKILL leaves no worker behind).  Elsewhere the worker ends when it loses the
    scheduler (its ``death_timeout``)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
        pass


def main(scheduler: str, directory: str, name: str) -> int:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the run's: it ends the workers
    _end_with_parent()
    import asyncio
    import logging

    import dask
    from distributed import Worker

    # No dashboard here, so nothing to sample the running task's stack for (every 10 ms by
    # default, under the GIL the cluster's Python code needs) or the machine's load for.
    dask.config.set({"distributed.worker.profile.enabled": False,
                     "distributed.admin.system-monitor.interval": "5s"})

    # (the package's __init__, imported with this, puts zlib before pycolmap; distributed
    # does not import pycolmap)
    from ..log import disable_progress_bars, logger

    disable_progress_bars()  # several workers' progress bars would garble
    logging.getLogger("distributed").setLevel(logging.ERROR)
    handler = logging.StreamHandler(sys.stderr)  # (the run's terminal: this process's stderr)
    handler.setFormatter(logging.Formatter(
        f"[%(asctime)s %(levelname)s] [worker {name}] %(message)s", "%H:%M:%S"))
    logger.handlers[:] = [handler]
    logger.propagate = False

    async def serve() -> None:
        async with Worker(scheduler, nthreads=1, name=name, memory_limit=0,
                          local_directory=directory, host="127.0.0.1", dashboard=False,
                          death_timeout=60) as worker:
            await worker.finished()

    asyncio.run(serve())
    return 0


if __name__ == "__main__":
    # The package's module, not this __main__ copy (a relative import cannot run here).
    import importlib

    sys.exit(importlib.import_module("gpsfm_colmap.controllers.cluster_local_worker").main(
        *sys.argv[1:4]))
