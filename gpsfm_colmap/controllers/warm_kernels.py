"""Filling a cold numba cache in the background: a run that should not wait for the compile
(the demo) starts a detached child that compiles every kernel into numba's on-disk cache,
and runs the numpy routes itself (estimators.kernels.use_numpy_routes).

The child is controllers.warm_kernels_child; ``LOCK``, a file in numba's cache folder that
it removes when done, keeps a second process from starting another one.

``GPSFM_COMPILE=background`` asks it of any run, ``GPSFM_COMPILE=foreground`` (compile in
place on first use, as ``mapper`` and ``reconstruct`` do by default) of the demo too.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from ..estimators import kernels
from ..log import logger

#: A child that has not finished within this many seconds is taken for dead: its lock is
#: stale.
LOCK_STALE_S = 900.0


def compile_mode(default: str) -> str:
    """``GPSFM_COMPILE`` (``background`` or ``foreground``), else ``default``."""
    env = os.environ.get("GPSFM_COMPILE", "").strip().lower()
    return env if env in ("background", "foreground") else default


def compile_in_background_if_cold(default: str = "foreground") -> bool:
    """In ``background`` mode (:func:`compile_mode`), when numba is usable and its cache
    lacks a kernel: start the child (unless one is at work already) and use the numpy routes
    in this process; True when it did.  Call it before the run's first kernel."""
    if compile_mode(default) != "background" or not kernels.available() or \
            kernels.cache_is_warm():
        return False
    d = kernels.cache_dir()
    lock = d / "gpsfm_warm.lock"
    try:
        d.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if time.time() - lock.stat().st_mtime < LOCK_STALE_S:
                logger.info("numba's kernels are being compiled by another process; this run "
                            "uses the slower numpy routes")
                kernels.use_numpy_routes()
                return True
            lock.unlink(missing_ok=True)  # (stale: its child died)
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.close(fd)
        env = {k: v for k, v in os.environ.items() if k != "GPSFM_COMPILE"}
        env.update(GPSFM_COMPILE="foreground", NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
        with open(d / "gpsfm_warm.log", "wb") as log:
            # (the child imports this very copy of the package: numba keys its cache by the
            # kernels' source folder, and ``-m`` from another folder could import another
            # copy, e.g. a source tree in the current folder beside an installed one)
            root = str(Path(os.path.abspath(__file__)).parents[2])
            code = (f"import sys; sys.path.insert(0, {root!r}); "
                    "from gpsfm_colmap.controllers import warm_kernels_child as c; "
                    f"sys.exit(c.main({str(lock)!r}))")
            subprocess.Popen([sys.executable, "-c", code],
                             stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=env,
                             start_new_session=True, close_fds=True, cwd="/")
    except OSError as e:  # (a read-only installation; no process could start): compile here
        logger.debug("no background compile (%s); the kernels compile here", e)
        lock.unlink(missing_ok=True)
        return False
    logger.info("numba's kernels are not compiled yet (a first run after installing): a "
                "background process compiles them into numba's cache (a minute or two), and "
                "this run uses the slower numpy routes; later runs load the kernels")
    kernels.use_numpy_routes()
    return True

