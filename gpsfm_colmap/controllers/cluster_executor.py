"""What runs a partitioned component's clusters away from this process: the interface the
partitioned mapper uses, and what travels through it.

The mapper runs the first cluster itself while an executor starts on the next ones; those
wait, after their projective reconstruction, for the first cluster's decision (``decide``:
its principal-point test and calibration); then ``run`` takes the rest, each on the first free
worker.  A cluster whose worker died comes back with ``retry`` set and the mapper runs it
itself.  controllers.cluster_dask is the executor, on a Dask cluster: one of worker processes
on this machine (controllers.cluster_local) or a running one (``scheduler_address``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Protocol

import numpy as np

from ..scene.view_graph import ViewGraph
from .finish import ComponentInputs
from .options import MapperOptions
from .plan import ClusterDecision
from .results import ModelResult

if TYPE_CHECKING:
    import pycolmap


@dataclass
class ClusterJob:
    """What every cluster of one component needs (sent once to each worker)."""

    inputs: ComponentInputs  #: the component's part of the run's inputs
    graph: ViewGraph  #: the component's view graph
    options: MapperOptions  #: the run's options, resolved (RunPlan.options)
    n_clusters: int
    threads: int = 1  #: threads of each worker (numba, BLAS, Ceres)
    log_level: int = logging.INFO
    #: The component's private database (io.database.write_sanitized_copy of its part of the
    #: data) as the file's bytes, for workers that cannot read this machine's disk (None: they
    #: copy ``inputs.database_copy``).
    database: bytes | None = None


@dataclass
class ClusterTask:
    k: int
    image_ids: np.ndarray  #: (n,) the cluster's images
    #: The decision the cluster runs under (None: its own, or awaited).
    decision: ClusterDecision | None = None
    #: Wait for the mapper's decision (``decide``) before the metric upgrade: a task handed
    #: out before the first cluster, which decides, is done.
    await_decision: bool = False


@dataclass
class ClusterOutcome:
    model: ModelResult | None = None
    times: dict[str, float] = field(default_factory=dict)  #: seconds per stage in the cluster
    error: str = ""
    #: The cluster was not run to its end through no fault of its own (its worker died: a
    #: crash, killed for memory; or no worker was left) and may be run again by the mapper.
    #: Not after a timeout: what hung there may hang the mapper too.
    retry: bool = False


class ClusterExecutor(Protocol):
    """Runs clusters of one component on workers; a context manager."""

    #: Workers: ``start`` hands out up to this many tasks.
    workers: int
    #: Threads of each worker: the mapper runs its own clusters with as many (the same
    #: rounding wherever a cluster runs).
    threads: int

    def start(self, tasks: list[ClusterTask]) -> list[ClusterTask]:
        """Hand one task to each idle worker now; returns the tasks not handed out."""

    def decide(self, decision: ClusterDecision | None) -> None:
        """The decision to every task of ``start`` that awaits it."""

    def run(self, tasks: list[ClusterTask],
            on_done: Callable[[int, ClusterOutcome], None] | None = None,
            timeout_s: float | None = None) -> dict[int, ClusterOutcome]:
        """Every task (and those ``start`` handed out) to its end: k -> outcome."""

    def close(self, kill: bool = False) -> None:
        """End the workers (at once with ``kill``: the run is being abandoned)."""


def detach_reconstruction(m: ModelResult) -> ModelResult:
    """``m`` without its pycolmap objects (they do not pickle): the transports send the
    reconstruction as COLMAP's files and :func:`attach_reconstruction` puts it back."""
    m.reconstruction = None
    if m.metric is not None:
        m.metric.reconstruction = None
    if m.upgrade is not None:
        m.upgrade.core_reconstruction = None
    return m


def attach_reconstruction(m: ModelResult, rec: "pycolmap.Reconstruction") -> ModelResult:
    """``m`` with its reconstruction ``rec`` back (:func:`detach_reconstruction`)."""
    m.reconstruction = rec
    if m.metric is not None:
        m.metric.reconstruction = rec
    return m
