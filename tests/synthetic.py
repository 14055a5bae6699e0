"""The tests' synthetic scenes: projective cameras on a ring around points, what they see.

Every test that builds cameras, points, their visibility or their projections takes them from
here; the generator itself is the package's (:mod:`gpsfm_colmap.evaluation.synthetic`, which
``scripts/benchmarks/bench_projective_ba.py`` uses too), so there is one version of it.  A seed
gives the same scene everywhere: the random draws happen in a fixed order (see that module).
"""

from __future__ import annotations

from gpsfm_colmap.evaluation.synthetic import (
    K_PIXEL,
    all_observations,
    look_at,
    normal_height,
    normal_points,
    project,
    random_unit_intrinsics,
    random_visibility,
    ring_cameras,
    ring_scene,
    uniform_height,
    uniform_points,
)

__all__ = ["K_PIXEL", "all_observations", "look_at", "normal_height", "normal_points", "project",
           "random_unit_intrinsics", "random_visibility", "ring_cameras", "ring_scene",
           "uniform_height", "uniform_points"]
