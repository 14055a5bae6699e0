"""``python -m gpsfm_colmap.estimators.kernels.warm LOCK``: compile every kernel into numba's
on-disk cache, then remove ``LOCK`` (kernels.compile_in_background starts it, detached).

The kernels compile on their first call for the types they are called with, so the child runs
what a run runs — the mapper on the demo's synthetic scene (12 images, in a temporary folder)
— rather than calling each kernel on made-up arguments whose types could differ from a real
run's.  It uses one thread (the run that started it has the other cores).
"""

from __future__ import annotations

import logging
import sys
import tempfile
from pathlib import Path


def main(lock: str) -> int:
    try:
        from ...log import logger
        from . import available, cache_is_warm

        logger.setLevel(logging.WARNING)
        if not available():  # (numba unusable here: nothing to compile)
            return 1
        from ...controllers.demo import make_demo_database
        from ...controllers.mapper import MapperOptions, run_mapper

        with tempfile.TemporaryDirectory(prefix="gpsfm_warm_") as d:
            make_demo_database(Path(d) / "database.db", num_images=12, seed=0)
            run_mapper(Path(d) / "database.db", MapperOptions(num_threads=1))
        return 0 if cache_is_warm() else 2
    finally:
        Path(lock).unlink(missing_ok=True)


if __name__ == "__main__":
    import importlib

    sys.exit(importlib.import_module("gpsfm_colmap.estimators.kernels.warm").main(sys.argv[1]))
