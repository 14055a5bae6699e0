"""What a run gives back, typed end to end: per model, per cluster, per run."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..estimators.cluster_merge import MergedClusters
from ..estimators.metric_ba import BAReport, PrincipalPointTest
from ..estimators.metric_refinement import MetricRefinementResult
from ..estimators.self_calibration import SelfCalibrationResult
from ..io.database import DatabaseData
from ..processors.model_repair import VerificationStage
from ..processors.upgrade_choice import UpgradeChoice
from ..processors.view_graph_cleaning import ViewGraphCleaningResult
from .projective import ProjectiveResult

if TYPE_CHECKING:
    import pycolmap


@dataclass
class EFNSSummary:
    """The EFNS stage over every usable pair (controllers.front_end)."""

    pairs: int = 0
    refined: int = 0  #: pairs whose F EFNS re-estimated
    fallback: int = 0  #: pairs that kept COLMAP's F (EFNS did not converge, or failed)
    rms_before: list[float] = field(default_factory=list)  #: per pair, COLMAP's F (px)
    rms_after: list[float] = field(default_factory=list)  #: per pair, EFNS's F (px)
    dropped_matches: int = 0
    #: pair_id -> (n_matches,) bool, the matches the estimate kept, for the pairs where EFNS
    #: dropped some (the others keep all).
    inlier_masks: dict[int, np.ndarray] = field(default_factory=dict)


@dataclass
class ClusterStageResult:
    """What the clusters of a partitioned component gave (controllers.partitioned)."""

    #: One per cluster, in the partition's order: its verified model, or None.
    models: list["ModelResult | None"]
    #: The principal-point test that decided for all clusters (the first cluster's, else the
    #: first cluster with one), or None.
    principal_points: PrincipalPointTest | None
    #: Cluster index -> why its worker gave no answer (died, timed out), for the clusters
    #: the workers did not finish.
    worker_errors: dict[int, str] = field(default_factory=dict)
    #: The clusters run again in this process after their worker died.
    rerun_here: list[int] = field(default_factory=list)
    #: camera_id -> (p,) the first cluster's cameras, with which the others were upgraded
    #: (calibrate once; None: each self-calibrated).  Which cluster took them: its
    #: ``upgrade.candidates[0].method`` starts with "known calibration".
    calibration: dict[int, np.ndarray] | None = None
    #: Cluster index -> how many times it was started, for the clusters that Dask ran again
    #: on another worker after theirs was lost (a killed worker, a lost node).
    rerun_elsewhere: dict[int, int] = field(default_factory=dict)


@dataclass
class ModelResult:
    """One reconstructed component."""

    reconstruction: "pycolmap.Reconstruction"
    image_ids: np.ndarray  #: (n,) the component's image ids
    unplaced: dict[int, str]  #: image_id -> why it was not placed
    projective: ProjectiveResult | None = None
    self_calibration: SelfCalibrationResult | None = None
    metric: MetricRefinementResult | None = None
    verification: VerificationStage | None = None
    upgrade: UpgradeChoice | None = None
    #: Why the projective reconstruction was built again from every valid triplet (empty:
    #: the first, minimal cover gave this model); the summary names it.
    rebuilt_because: str = ""
    #: The component's own principal-point test (None: not run, or decided elsewhere).
    principal_points: PrincipalPointTest | None = None
    #: A partitioned component's clusters, each a model of its own (None where a cluster gave
    #: no verified model); ``projective``, ``self_calibration`` and ``upgrade`` are then None:
    #: each cluster has its own.
    clusters: list["ModelResult | None"] | None = None
    #: The merge of the clusters.
    merge: MergedClusters | None = None
    #: How the clusters were run (worker failures, clusters run again).
    cluster_stage: ClusterStageResult | None = None
    #: The last BA, plain least squares, or None.
    final_ba: BAReport | None = None
    #: Written to / returned by ``reconstruct`` (False: it failed verification and
    #: ``write_unverified`` is off; its images are then in ``MapperResult.unplaced``).
    written: bool = True

    @property
    def self_calibration_consistent(self) -> bool:
        """The whole projective frame self-calibrated consistently (no candidate was needed)."""
        return self.upgrade is None or len(self.upgrade.candidates) <= 1

    @property
    def verified(self) -> bool:
        """Not checked (verification off) counts as verified: nothing contradicts it."""
        return self.verification is None or self.verification.passed


@dataclass
class MapperResult:
    models: list[ModelResult]
    unplaced: dict[int, str]  #: every image of the database that is in no model, with the reason
    #: Wall-clock seconds per stage of the run, in order; they add up to ``total``.
    times: dict[str, float]
    data: DatabaseData
    efns: EFNSSummary = field(default_factory=EFNSSummary)
    cleaning: ViewGraphCleaningResult | None = None
    #: Seconds per stage inside the partitioned components' clusters, summed over the
    #: clusters wherever they ran (CPU side by side; part of the "clusters" stage of
    #: ``times``).
    cluster_times: dict[str, float] = field(default_factory=dict)
    #: Seconds of ``times`` this process spent compiling numba's kernels (a first run after
    #: installing; 0 when they came from numba's cache).
    compile_seconds: float = 0.0
