"""A run's plan: the options resolved once when a run starts (threads, seed), and the decisions
taken during the run (the principal-point test and the calibration that hold for a
partitioned component's clusters), carried as data instead of rewritten options."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..estimators.kernels import available as kernels_available
from ..estimators.kernels import set_num_threads
from ..estimators.metric_ba import MetricBAOptions, PrincipalPointTest
from ..log import logger
from ..processors.principal_points import decided
from .options import MapperOptions


def seed_pycolmap(seed: int) -> None:
    """pycolmap's random generator (RANSAC, triangulation) from ``seed``: set where a stage's
    draws must not depend on what ran before it in this process (the run's start, each
    cluster, the merge)."""
    import pycolmap

    pycolmap.set_random_seed(int(seed))


@dataclass(frozen=True)
class ClusterDecision:
    """What the first cluster of a partitioned component decides for the others (sent to the
    workers that wait for it: controllers.cluster_executor)."""

    #: Its principal-point test (None: none was run; each cluster tests its own).
    principal_points: PrincipalPointTest | None = None
    #: camera_id -> (p,) COLMAP parameters of its refined cameras: the component's calibration,
    #: with which the other clusters are upgraded (None: each self-calibrates).
    calibration: dict[int, np.ndarray] | None = None


@dataclass(frozen=True)
class RunPlan:
    """What a run (or one worker's share of it) runs with."""

    #: The options with every stage's threads and seeds resolved (:meth:`resolve`).
    options: MapperOptions
    #: The principal-point test whose decision holds here (a cluster's: the first cluster's;
    #: None: each component tests its own).
    principal_points: PrincipalPointTest | None = None
    #: camera_id -> (p,) parameters: the component's calibration, decided once (a cluster's:
    #: the first cluster's cameras); the upgrade uses it and the metric BA holds it.  None:
    #: each component (cluster) self-calibrates.
    calibration: dict[int, np.ndarray] | None = None

    @classmethod
    def resolve(cls, options: MapperOptions, num_threads: int | None = None) -> "RunPlan":
        """The plan of a run with ``options`` (``num_threads``: instead of
        ``options.num_threads``, as a worker's share).  numba's pool is set to the threads."""
        n = set_num_threads(options.num_threads if num_threads is None else num_threads)
        logger.debug("%d thread(s)", n)
        efns = (dataclasses.replace(options.efns, num_threads=n) if kernels_available()
                else options.efns)  # (the numpy route's chunk threads were no faster)
        return cls(dataclasses.replace(
            options, num_threads=n, efns=efns,
            view_graph_cleaning=dataclasses.replace(options.view_graph_cleaning, num_threads=n),
            metric_ba=dataclasses.replace(options.metric_ba, num_threads=n,
                                          random_seed=int(options.seed))))

    @property
    def num_threads(self) -> int:
        return self.options.num_threads

    def with_threads(self, num_threads: int) -> "RunPlan":
        """This plan with ``num_threads`` threads (sets numba's pool: the caller sets it back)."""
        plan = RunPlan.resolve(self.options, num_threads)
        return dataclasses.replace(plan, principal_points=self.principal_points,
                                   calibration=self.calibration)

    def decided(self, test: PrincipalPointTest | None) -> "RunPlan":
        """This plan under ``test``'s decision (None: unchanged)."""
        if test is None:
            return self
        return dataclasses.replace(self, principal_points=test)

    def under(self, decision: ClusterDecision | None) -> "RunPlan":
        """This plan under a cluster decision: its principal-point test and calibration (None:
        unchanged)."""
        if decision is None:
            return self
        return dataclasses.replace(self.decided(decision.principal_points),
                                   calibration=decision.calibration)

    def uncalibrated(self) -> "RunPlan":
        """This plan without a decided calibration (a cluster that self-calibrates)."""
        return dataclasses.replace(self, calibration=None)

    def metric_ba(self) -> MetricBAOptions:
        """The metric BA's options under the plan's decisions: the cameras the principal-point
        test freed refined, none tested again; with a decided calibration, the intrinsics held
        (they are refined once, on the whole component)."""
        o = self.options.metric_ba
        if self.principal_points is not None:
            o = decided(o, self.principal_points)
        if self.calibration is not None:
            o = dataclasses.replace(o, refine_focal_length=False, refine_principal_point=False,
                                    refine_extra_params=False, principal_point_min_images=0)
        return o
