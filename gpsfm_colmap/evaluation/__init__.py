"""Measuring the mapper beside the pipeline: accuracy against ground truth, and synthetic data
with known truth to measure it on.

* :mod:`.accuracy`: :func:`compare_to_ground_truth` (rotation, position, focal and reprojection
  errors of a model against the truth) and :func:`format_comparison`;
* :mod:`.survey`: synthetic aerial surveys written as COLMAP databases, with their truth
  (``scripts/benchmarks/survey_benchmark.py``, ``projective_scale.py``);
* :mod:`.synthetic`: projective cameras on a ring around points, their observations (the tests'
  scenes, ``scripts/benchmarks/bench_projective_ba.py``);
* :mod:`.olsson`: the paper's Olsson-format ``.mat`` files read into the projective core's inputs
  (``scripts/benchmarks/paper_table.py``, the tests);
* :mod:`.dask_nodes`: a Dask scheduler and workers emulated on 127.0.0.1, each worker with a /tmp
  of its own (tests/test_dask.py, ``survey_benchmark.py --dask_workers``).

In the package's layers it sits beside the pipeline, not in it: it imports only ``scene/`` (and
the utilities), and only the top (``controllers/``, ``report``, ``cli.py``) imports it
(tests/test_layers.py).  Only :mod:`.accuracy` is imported with the package; the generators are
imported where they are used.
"""

from __future__ import annotations

import os
from pathlib import Path

from .accuracy import compare_to_ground_truth, format_comparison

__all__ = ["compare_to_ground_truth", "format_comparison", "shared_data"]


def shared_data(repository: Path) -> Path:
    """The shared data folder of the tests and benchmarks: ``$GPSFM_SHARED_DATA`` when set (the
    ``data`` folder itself, or the ``shared`` folder that holds it), else ``shared/data``
    beside the ``repository`` folder."""
    env = os.environ.get("GPSFM_SHARED_DATA")
    if env:
        p = Path(env).expanduser()
        return p / "data" if (p / "data").is_dir() else p
    return Path(repository).parent / "shared" / "data"
