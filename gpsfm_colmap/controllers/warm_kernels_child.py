"""``python -m gpsfm_colmap.controllers.warm_kernels_child LOCK``: every kernel compiled into
numba's on-disk cache, then ``LOCK`` removed (controllers.warm_kernels starts it, detached).

The kernels compile on their first call for the types they are called with, so the child runs
what a run runs — the mapper on the demo's synthetic scene (12 images, in a temporary folder,
one thread: the run that started it has the other cores) — rather than calling each kernel on
made-up arguments whose types could differ from a real run's.
"""

from __future__ import annotations

import logging
import sys
import tempfile
from pathlib import Path

from ..estimators import kernels
from ..log import logger


def main(lock: str) -> int:
    """The child: the mapper on a small demo scene, then the lock removed; 0 when every
    kernel is in the cache afterwards."""
    try:
        logger.setLevel(logging.WARNING)
        if not kernels.available():  # (numba unusable here: nothing to compile)
            return 1
        # (after numba, so that pycolmap's extension comes after zlib: kernels.available)
        from .demo import make_demo_database
        from .mapper import MapperOptions, run_mapper

        with tempfile.TemporaryDirectory(prefix="gpsfm_warm_") as d:
            make_demo_database(Path(d) / "database.db", num_images=12, seed=0)
            run_mapper(Path(d) / "database.db", MapperOptions(num_threads=1))
        return 0 if kernels.cache_is_warm() else 2
    finally:
        Path(lock).unlink(missing_ok=True)


if __name__ == "__main__":
    import importlib

    sys.exit(importlib.import_module("gpsfm_colmap.controllers.warm_kernels_child").main(
        sys.argv[1]))
