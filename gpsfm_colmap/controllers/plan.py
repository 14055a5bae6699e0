"""A run's plan: the options resolved once when a run starts (threads, seed), and the decisions
taken during the run (the principal-point test that holds for a component and its clusters),
carried as data instead of rewritten options."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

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
class RunPlan:
    """What a run (or one worker's share of it) runs with."""

    #: The options with every stage's threads and seeds resolved (:meth:`resolve`).
    options: MapperOptions
    #: The principal-point test whose decision holds here (a cluster's: the first cluster's;
    #: None: each component tests its own).
    principal_points: PrincipalPointTest | None = None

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
        return dataclasses.replace(plan, principal_points=self.principal_points)

    def decided(self, test: PrincipalPointTest | None) -> "RunPlan":
        """This plan under ``test``'s decision (None: unchanged)."""
        if test is None:
            return self
        return dataclasses.replace(self, principal_points=test)

    def metric_ba(self) -> MetricBAOptions:
        """The metric BA's options under the plan's principal-point decision: the cameras the
        test freed refined; none tested again."""
        o = self.options.metric_ba
        return o if self.principal_points is None else decided(o, self.principal_points)
