"""The mapper: a COLMAP database in, COLMAP sparse models out.

Reads top to bottom like the guide's diagram (``_run_mapper`` and ``reconstruct_component`` are
the stage sequence; each stage is one call, timed once, with a typed result)::

    read database (read-only) + pair filter                      read_stage
    -> view-graph cleaning: suspect pairs down-weighted          processors.view_graph_cleaning
    -> EFNS F for every usable pair, and the matches it keeps    refine_fundamental_matrices
    -> conflict-aware tracks + view graph from the kept matches  scene.tracks, scene.view_graph
    -> per view-graph component:
       projective reconstruction (cover, ADMM, cameras, BA)      controllers.projective
       -> self-calibration (metric upgrade)                      estimators.self_calibration
          (when inconsistent: of the largest consistent block)   processors.calibration_blocks
       -> upgrade choice (when self-calibration is unreliable)   choose_upgrade
          (-> once more from every triplet when none explains the images)
       -> principal points: free when the core tracks tell them  principal_point_stage
       -> metric refinement (pycolmap BA, track completion)      estimators.metric_ba
       -> verification against the verified pairs                processors.verification
       -> final BA, plain least squares (the outliers are gone)  final_bundle_adjustment
       -> metric ambiguity check (collinear centres)             metric_ambiguity
    -> a component of more than 32 images:                       reconstruct_partitioned
       overlapping clusters                                      processors.partition
       -> each cluster as above (one projective reconstruction)  cluster_stage
          on worker processes; a dead worker's cluster here      controllers.cluster_pool
       -> merged by their shared images                          estimators.cluster_merge
       -> metric refinement of all, verification, final BA
    -> write OUT/0, OUT/1, ... (largest first, each complete or absent; a model that failed
       verification only with write_unverified, and the run exits 3)
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pickle
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

from ..errors import UnverifiedModelError, UserError
from ..estimators.cluster_merge import ClusterMergeOptions, merge_clusters
from ..estimators.efns import EFNSOptions, efns_fundamental_batch
from ..estimators.kernels import available as kernels_available
from ..estimators.kernels import set_num_threads
from ..estimators.metric_ba import (
    MetricBAOptions,
    build_reconstruction,
    bundle_adjust,
    check_principal_points,
    final_bundle_adjustment,
    metric_refinement,
    principal_point_cameras,
)
from ..estimators.projective_ba import ProjectiveBAOptions
from ..estimators.registration import (
    deregister_images,
    register_missing_images,
    relocalize_weak_images,
)
from ..estimators.self_calibration import SelfCalibrationOptions, self_calibrate
from ..estimators.triangulation import metric_cameras, triangulate_metric
from ..io.database import (
    DatabaseData,
    ReadOptions,
    check_database_path,
    check_lock_timeout,
    read_database,
    write_sanitized_copy,
)
from ..io.model_writer import colour_points, prepare_output_path, write_models
from ..log import StageTimer, logger, progress, quiet_pycolmap
from ..processors.calibration_blocks import (
    CalibrationBlockOptions,
    covisibility,
    largest_consistent_block,
)
from ..processors.pair_filter import PairFilterOptions, filter_pairs
from ..processors.partition import PartitionOptions, needs_partition, partition_view_graph
from ..processors.verification import VerificationOptions, VerificationResult, verify_model
from ..processors.view_graph_cleaning import (
    ViewGraphCleaningOptions,
    ViewGraphCleaningResult,
    clean_view_graph,
)
from ..scene.camera import mean_focal_length, principal_point
from ..scene.tracks import TrackOptions, Tracks, build_tracks, longest_tracks_per_view
from ..scene.view_graph import ViewGraph
from .cluster_pool import ClusterJob, ClusterPool, ClusterTask
from .projective import ProjectiveOptions, projective_reconstruction


@dataclass
class MapperOptions:
    """All options of the mapper; the nested dataclasses are each stage's own."""

    read: ReadOptions = field(default_factory=ReadOptions)
    pair_filter: PairFilterOptions = field(default_factory=PairFilterOptions)
    tracks: TrackOptions = field(default_factory=TrackOptions)
    #: Re-estimate every pair's F by maximum likelihood (EFNS) before the global stage.
    use_efns: bool = True
    #: Started from COLMAP's F (same optimum as a Taubin start on real data, one step fewer).
    #: Matches farther than 3 σ̂ (the pair's robust noise level, at least 0.5 px) from the ML F
    #: are dropped, F is re-estimated once without them, and the tracks are built from the rest:
    #: a matcher's 4 px epipolar band lets through wrong matches on repeated structure, which
    #: then chain into wrong tracks.
    efns: EFNSOptions = field(default_factory=lambda: EFNSOptions(
        init="given", outlier_sigmas=3.0, max_drop_rounds=1))
    #: Build the tracks from the matches EFNS kept (True) or from all of COLMAP's inliers.
    tracks_from_efns_inliers: bool = True
    #: The projective BA with a Cauchy loss (2 px, then 0.5 px) instead of the paper's Huber
    #: (0.3, 0.01 px): wrong matches that survive the epipolar test (repeated structure) pull
    #: a Huber BA into a wrong minimum; a redescending loss ignores them (docs/method.md).
    #: Its last stage stops, like the warm-up, at a relative cost decrease of 1e-3, not the
    #: paper's 1e-4: at 0.5 px with ~1 px noise most inliers sit where the Cauchy loss is
    #: concave and the steps shrink geometrically (castle-P30's last stage: 22 iterations
    #: instead of 30, at a cost 0.7 % above; the 198-image surveys' clusters: 45–60 % fewer),
    #: and the metric BAs that follow refine the cameras anyway: the models' medians moved by
    #: −1 to −5 % on three surveys, by at most 1 % on the Strecha scenes (docs/scale.md).
    projective: ProjectiveOptions = field(default_factory=lambda: ProjectiveOptions(
        loss_scale_px=(2.0, 0.5), ba=ProjectiveBAOptions(loss="cauchy",
                                                         function_tolerance=1e-3)))
    self_calibration: SelfCalibrationOptions = field(default_factory=SelfCalibrationOptions)
    #: When the whole projective frame has no consistent upgrade and its upgrade does not
    #: explain the images: try the upgrade of its largest block of co-visible views that has
    #: one, and place the other images by absolute pose in the metric stage
    #: (processors.calibration_blocks).  castle-P30: 15 of 30 images, the model right on the
    #: first attempt (no focal-length guess), in 37 s instead of 99 s for the guesses and the
    #: rebuild from every triplet.
    calibration_blocks: CalibrationBlockOptions = field(default_factory=CalibrationBlockOptions)
    #: A component of more than ``partition.leaf_max_num_images + partition.image_overlap``
    #: images is reconstructed as overlapping clusters (processors.partition), each alone,
    #: merged by their shared images (estimators.cluster_merge), then refined and verified as
    #: one model (reconstruct_partitioned).  One projective frame of a 198-image aerial survey
    #: bends until no metric upgrade explains it; clusters of ~50 images do not.
    partition: PartitionOptions = field(default_factory=PartitionOptions)
    cluster_merge: ClusterMergeOptions = field(default_factory=ClusterMergeOptions)
    #: Ceres' relative function tolerance 1e-3: on the Strecha scenes the same rotations (to
    #: 1e-4 degrees) and focal lengths (to 1e-4 relative) as 1e-6, in a quarter of the
    #: iterations (the metric BA starts from cameras already refined on the core tracks).
    #: The model's last BA (after the verification) is plain least squares, as COLMAP's
    #: global BA: the robust rounds have filtered the outliers, and a Cauchy loss at 1 px
    #: down-weights the inliers themselves where the noise is ~1 px.  Measured 2026-12-20
    #: (rotation / position medians, ours with the Cauchy loss last → plain last; COLMAP's
    #: incremental mapper): 198-image survey 0.0294° / 40.7 mm → 0.0278° / 38.6 mm (0.0281° /
    #: 37.1); 495-image survey 0.0295° / 44.1 mm → 0.0276° / 43.3 mm (0.0274° / 42.6); the
    #: Strecha scenes within ±4 % either way (fountain-P11 0.0448° / 2.41 mm → 0.0449° /
    #: 2.51 mm, Herz-Jesus-P8 0.0316° / 3.71 → 0.0323° / 3.66, entry-P10 0.0532° / 10.03 →
    #: 0.0525° / 10.05, castle-P30 0.0561° / 24.95 → 0.0561° / 24.85; the incremental
    #: mapper's are 0.09–0.45° and 6–124 mm there).
    metric_ba: MetricBAOptions = field(
        default_factory=lambda: MetricBAOptions(function_tolerance=1e-3, final_loss="trivial"))
    #: The projective core runs on each image's this many longest tracks (0: all); every track
    #: is triangulated from the metric cameras afterwards.
    core_tracks_per_image: int = 1000
    #: After the BA on the core tracks: complete the tracks, then one full BA and filter (True),
    #: instead of BA, filter, complete, BA, filter (metric_ba.num_rounds = 2).  The same
    #: rotations and focal lengths on the Strecha scenes with one full BA fewer.
    metric_single_round: bool = True
    #: After the metric BA, place the component's images that are not in the model (no
    #: triplet reached them, or the BA removed them) by absolute pose on the model's points,
    #: and re-localise weak ones (below).
    register_images: bool = True
    #: Inliers an absolute pose needs to place an image.
    register_min_inliers: int = 30
    #: Re-localise (absolute pose on the other images' points) every image that keeps fewer
    #: than this fraction of the median share of its observations after the metric BA;
    #: 0 turns it off.
    relocalize_min_fraction: float = 0.25
    #: When no upgrade explains half the core observations, build the projective
    #: reconstruction once more from every valid triplet (a non-minimal cover).
    projective_retry: bool = True
    #: When self-calibration finds no consistent upgrade, also try this many of its other
    #: candidates (each through a metric BA on the core tracks) and keep the best.
    max_upgrade_candidates: int = 8
    #: Judge every verified pair by the triplets through it (wrong but self-consistent pairs
    #: on repeated structure) before EFNS, tracks and the cover
    #: (processors.view_graph_cleaning; ``gpsfm-colmap view_graph_check`` runs it alone).
    clean_view_graph: bool = True
    #: What the mapper does with the suspects: by default it keeps them for the tracks and the
    #: BA but gives them ``suspect_weight`` times their inlier count in the triplet cover and
    #: ADMM, so triplets avoid them where the graph allows; ``remove_suspect_pairs`` drops
    #: them everywhere.  Removing cut a 98-image aerial survey (no wrong pair at all) into
    #: weakly linked flight lines: 310 of its 1307 pairs, all between lines, were suspects,
    #: because pairs whose matches lie in a narrow band have ill-conditioned F's that one LM
    #: step from the triplet ADMM cannot fit; the mapper then failed (exit 3) where it is
    #: right without the cleaning.  The final verification catches what down-weighting lets
    #: through (castle-P30: right either way).
    remove_suspect_pairs: bool = False
    suspect_weight: float = 0.01
    #: Pairs the matcher found planar or planar-or-panoramic (COLMAP's config 4 and 6: a
    #: homography explains most of the F inliers) get this times their inlier count in the
    #: triplet cover and ADMM, as the suspects do: such an F is fixed by the matches only up
    #: to a family ([e']× H for any epipole e'), so the fitted F is noise in those directions
    #: and the triplets built on it are inconsistent.  The tracks and the BAs keep their
    #: matches.  Measured with 0.01 (2026-12-20), not better than 1 on the whole: the
    #: 198-image survey's clusters of 30 images, 8 of 9 right either way; of 52 images, 4 of
    #: 5 right on the first projective reconstruction with it, 1 to 5 of 5 without, run to
    #: run; the 50-image survey in one frame failed with it (exit 3) and is right without;
    #: Strecha unchanged (castle-P30 0.0561° → 0.0560°).
    planar_weight: float = 1.0
    view_graph_cleaning: ViewGraphCleaningOptions = field(
        default_factory=ViewGraphCleaningOptions)
    #: Check every model against the verified pairs it came from (processors.verification);
    #: images no verified triplet supports are placed again by absolute pose or removed.
    verify: bool = True
    verification: VerificationOptions = field(default_factory=VerificationOptions)
    #: Also write models that fail verification (they are never written otherwise, and the
    #: run exits non-zero either way).
    write_unverified: bool = False
    #: Components with fewer images are not reconstructed (a triplet needs 3).
    min_model_size: int = 3
    #: A model whose camera centres lie on one line (second / first singular value of the
    #: centred centres below this: a forward-moving sequence, one straight flight line) has an
    #: ambiguous metric upgrade; without a focal-length prior it is not written (its images are
    #: reported as not placed).  One flight line of 30 images with 1.5 m of jitter has a spread
    #: of about 0.01 and self-calibrates to a focal length 5–26 % off (cameras degrees off, yet
    #: consistent with their pairs); the Strecha arcs and courtyard have 0.14–0.80.
    min_centre_spread: float = 0.05
    #: Replace models already in the output folder.
    overwrite: bool = False
    #: Also write each model's projective cameras as ``projective_cameras.txt``.
    write_projective: bool = False
    #: Write binary (True) or text (False) models.
    binary: bool = True
    #: Seed of every random choice (the same database and options give the same model with
    #: ``num_threads = 1``; see num_threads).
    seed: int = 0
    #: Threads (COLMAP's flag; ≤ 0: all cores): the projective BA's reduced camera system
    #: (numba kernel, BLAS for its Cholesky above 1,000 unknowns), EFNS's compiled route
    #: (pairs on threads: 0.46 → 0.27 ms a pair with 2) and pycolmap's bundle adjustment
    #: (Ceres) and the view-graph cleaning (chunks of triplets on threads: 1.9× with 2 at 495
    #: images).  EFNS's numpy route (``GPSFM_NO_NUMBA=1``) stays on one thread: a thread per
    #: chunk was no faster with 2 (docs/scale.md).  With more than
    #: one thread the model can differ between runs at rounding level (Ceres' threaded BA);
    #: ``num_threads = 1`` repeats exactly.
    num_threads: int = -1
    #: A partitioned component's clusters after the first run in this many worker processes
    #: side by side (controllers.cluster_pool; each with num_threads / workers threads);
    #: ≤ 0: one per thread; 1: one after the other in this process.  The model does not
    #: depend on it (each cluster's random seed is its own), up to the threads' rounding.
    #: The first cluster runs here with a worker's threads too: with one thread a worker
    #: (the default when there are more clusters than cores), every cluster's model is the
    #: same from run to run.
    cluster_workers: int = 0
    #: A cluster whose worker has not answered within this many seconds (counted from when
    #: the task was handed over, a fresh worker's start-up included; for the clusters handed
    #: over while the first runs here, from its principal-point decision) is given up: the
    #: worker killed, the cluster's images placed by absolute pose like a failed cluster's, so
    #: a hang costs this long, not the run.  The slowest cluster measured (clusters of 30-32
    #: images, 198 to 1008 images in all) took 40 s; raise it together with
    #: ``--leaf_max_num_images``.  The first cluster, which runs in this process, has no limit.
    #: 0: no limit.
    cluster_timeout_s: float = 600.0

    def validate(self) -> None:
        checks = [
            (self.read.min_num_inliers >= 7, "min_num_inliers must be at least 7"),
            (self.min_model_size >= 3, "min_model_size must be at least 3"),
            (0 <= self.seed < 2**32, "seed must be between 0 and 4294967295"),
            (0 <= self.min_centre_spread < 1, "min_centre_spread must be in [0, 1)"),
            (self.core_tracks_per_image >= 0, "core_tracks_per_image must be 0 or more"),
            (not self.efns.outlier_sigmas or self.efns.outlier_sigmas >= 1,
             "efns_outlier_sigmas must be 0 or at least 1"),
            (0 <= self.projective.cover.min_collinearity < 10,
             "min_collinearity must be in [0, 10)"),
            (self.projective.admm.max_iterations >= 1, "admm_max_iterations must be at least 1"),
            (self.metric_ba.filter_max_reproj_error > 0,
             "filter_max_reproj_error must be positive"),
            (0 < self.suspect_weight <= 1, "suspect_weight must be in (0, 1]"),
            (0 < self.planar_weight <= 1, "planar_weight must be in (0, 1]"),
            (self.cluster_timeout_s >= 0, "cluster_timeout_s must be 0 (no limit) or more"),
            (self.verification.max_epipolar_error_px > 0,
             "verify_max_epipolar_error must be positive"),
            (0 <= self.metric_ba.filter_min_tri_angle < 90,
             "filter_min_tri_angle must be in [0, 90) degrees"),
            (self.metric_ba.principal_point_min_images >= 0,
             "principal_point_min_images must be 0 or more"),
            (0 < self.metric_ba.principal_point_significance < 1,
             "metric_ba.principal_point_significance must be in (0, 1)"),
            (self.metric_ba.max_principal_point_shift > 0,
             "metric_ba.max_principal_point_shift must be positive"),
            (self.metric_ba.principal_point_test_max_iterations >= 1,
             "metric_ba.principal_point_test_max_iterations must be at least 1"),
            (self.calibration_blocks.block_size >= 4,
             "calibration_blocks.block_size must be at least 4"),
            (self.calibration_blocks.growth > 0, "calibration_blocks.growth must be positive"),
            (0 < self.calibration_blocks.min_fraction <= 1,
             "calibration_blocks.min_fraction must be in (0, 1]"),
            (not self.partition.validate(), self.partition.validate()),
            (not self.partition.leaf_max_num_images or
             self.partition.image_overlap >= self.cluster_merge.min_shared_images,
             "image_overlap must be at least cluster_merge.min_shared_images "
             f"({self.cluster_merge.min_shared_images}): the merge aligns by them"),
            (self.cluster_merge.min_shared_images >= 3,
             "cluster_merge.min_shared_images must be at least 3"),
        ]
        for ok, message in checks:
            if not ok:
                raise UserError(f"Invalid option: {message}.")
        check_lock_timeout(self.read.lock_timeout_s)


# --------------------------------------------------------------------------------------------
@dataclass
class ModelResult:
    """One reconstructed component."""

    reconstruction: Any  #: pycolmap.Reconstruction
    image_ids: np.ndarray  #: (n,) the component's image ids
    unplaced: dict[int, str]  #: image_id -> why it was not placed
    projective: Any = None  #: ProjectiveResult
    self_calibration: Any = None  #: SelfCalibrationResult
    metric: "MetricRefinementResult | None" = None
    verification: "VerificationStage | None" = None
    upgrade: "UpgradeChoice | None" = None
    #: Why the projective reconstruction was built again from every valid triplet (empty:
    #: the first, minimal cover gave this model); the summary names it.
    rebuilt_because: str = ""
    #: The principal-point test (``metric_ba.check_principal_points``' info; None: not run).
    principal_points: dict | None = None
    #: A partitioned component's clusters (reconstruct_partitioned), each a model of its own
    #: (None where a cluster gave no verified model); ``projective``, ``self_calibration`` and
    #: ``upgrade`` are then None: each cluster has its own.
    clusters: list | None = None
    #: The merge of the clusters (estimators.cluster_merge.MergedClusters).
    merge: Any = None
    #: How the clusters were run (ClusterStageResult: worker failures, clusters run again).
    cluster_stage: Any = None
    #: The last BA, plain least squares (metric_ba.final_bundle_adjustment's info), or None.
    final_ba: dict | None = None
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
class VerificationStage:
    """The verification stage of one model: the check, what it repaired, the final check."""

    first: VerificationResult
    final: VerificationResult
    #: Images that failed the first check and were placed again by absolute pose.
    replaced_image_ids: list[int] = field(default_factory=list)
    #: Images that failed and were taken out of the model.
    removed_image_ids: list[int] = field(default_factory=list)
    #: Other images the repair's BA round removed (bogus camera or too few observations).
    deregistered_image_ids: list[int] = field(default_factory=list)
    #: Of removed_image_ids: those removed because they were still misfit (bent).
    misfit_removed_image_ids: list[int] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def passed(self) -> bool:
        return self.final.passed


@dataclass
class MapperResult:
    models: list[ModelResult]
    unplaced: dict[int, str]  #: every image of the database that is in no model, with the reason
    times: dict[str, float]
    data: DatabaseData
    efns: dict = field(default_factory=dict)
    cleaning: ViewGraphCleaningResult | None = None


@dataclass
class ComponentProblem:
    """One view-graph component, set up for the projective core (view index v = position in
    ``image_ids``)."""

    image_ids: np.ndarray  #: (n,) database image ids, sorted
    F_hat: dict  #: (i, j) -> (3, 3) measured F_ij, the paper's convention x_iᵀ F_ij x_j = 0
    weights: dict  #: (i, j) -> inlier count
    tracks: Tracks  #: the component's tracks
    obs_view: np.ndarray  #: (n_obs,) view index of each track observation
    sizes: np.ndarray  #: (n, 2) image width, height
    cameras: list  #: (n,) database Camera of each view
    core: np.ndarray  #: (n_tracks,) bool: the tracks the projective core uses

    @property
    def core_obs(self) -> np.ndarray:
        """(n_obs,) bool: observations of core tracks."""
        return self.core[self.tracks.obs_track]

    @property
    def core_index(self) -> np.ndarray:
        """(n_tracks,) index of each core track among the core tracks."""
        return np.cumsum(self.core) - 1


@dataclass
class UpgradeCandidate:
    method: str
    explained: int  #: core observations within the filter threshold after a metric BA
    core_observations: int = 0  #: core observations of its images
    #: The upgrade of the largest consistently self-calibrating block (its images only).
    block: bool = False


@dataclass
class UpgradeChoice:
    """Which metric upgrade the metric refinement starts from, and the evidence."""

    K: np.ndarray  #: (r, 3, 3) of the registered views
    R: np.ndarray  #: (r, 3, 3)
    t: np.ndarray  #: (r, 3)
    candidates: list[UpgradeCandidate] = field(default_factory=list)
    chosen: int = 0
    core_observations: int = 0
    core_ba: dict | None = None  #: the metric BA on the core tracks of the chosen upgrade
    #: The chosen upgrade's pycolmap.Reconstruction of the core tracks after ``core_ba``.
    core_reconstruction: Any = None
    #: camera_id -> (p,) parameters the metric refinement starts from (the principal-point
    #: test's: focal length, principal point and distortion fitted together; None: the
    #: database's principal point, the chosen focal length, no distortion).
    camera_params: dict | None = None
    #: When the chosen upgrade is a consistent block's: the projective result with only the
    #: block's views registered, and the block's SelfCalibrationResult.
    projective: Any = None
    self_calibration: Any = None

    @property
    def explains_core(self) -> bool:
        """More than half of its core observations within the filter threshold: a wrong
        upgrade explains a few per cent (entry-P10: ≤ 9 % against 61–89 %)."""
        if not self.candidates:
            return True
        c = self.candidates[self.chosen]
        return c.explained >= 0.5 * c.core_observations


@dataclass
class MetricRefinementResult:
    """The metric refinement of one component (pycolmap BA, track completion, registration)."""

    reconstruction: Any  #: pycolmap.Reconstruction
    rounds: list[dict]  #: per BA round: costs, iterations, filtered/completed/merged counts
    final: dict  #: images, points, observations, mean reprojection error, focal per camera
    deregistered_image_ids: list[int] = field(default_factory=list)
    relocalized_image_ids: list[int] = field(default_factory=list)
    registered_by_pose_ids: list[int] = field(default_factory=list)


def reconstruct(
    database_path: str | os.PathLike,
    image_path: str | os.PathLike | None = None,
    output_path: str | os.PathLike | None = None,
    options: MapperOptions | None = None,
    report_path: str | os.PathLike | None = None,
) -> dict[int, Any]:
    """Reconstruct a COLMAP database; returns ``{k: pycolmap.Reconstruction}`` (largest first).

    ``output_path``, if given, receives ``output_path/k`` per model, each written completely or
    not at all.  ``image_path`` only colours the points (it may be missing or hold no images).
    The database is only read.
    """
    options = options or MapperOptions()
    options.validate()
    check_database_path(database_path)  # a wrong path fails before the output folder is made
    if report_path is not None:
        from ..report import require_matplotlib

        require_matplotlib()  # a missing matplotlib fails before anything runs or is written
    out = prepare_output_path(output_path, options.overwrite) if output_path else None
    if report_path is not None:
        from ..report import prepare_report_path

        report_path = prepare_report_path(Path(report_path))  # fail now, not after the run
    result = run_mapper(database_path, options)
    # A model that fails verification is never returned or written as a success.
    failed = [m for m in result.models if not m.verified]
    for m in failed:
        m.written = options.write_unverified
        if not m.written:  # its images are in no model the user gets
            result.unplaced.update({int(i): "its model failed verification and was not written"
                                    for i in m.reconstruction.reg_image_ids()})
    kept = [m for m in result.models if m.written]
    recs = [m.reconstruction for m in kept]
    for rec in recs:  # as COLMAP's mappers do: centred, camera centres spanning `extent` 10
        rec.normalize()  # (the projective cameras are in their own frame: left as they are)
    if image_path is not None and Path(image_path).is_dir():
        colour_points(recs, Path(image_path))
    from ..report import log_summary

    log_summary(result, options.write_unverified)
    if out is not None:
        if not recs and not failed:
            why = sorted({w for w in result.unplaced.values()})
            raise UserError("No model could be reconstructed; nothing was written "
                            f"(images not placed: {'; '.join(why[:3]) or 'none'}).")
        projective = None
        if options.write_projective:
            projective = []
            for m in kept:
                if m.projective is None:  # a partitioned model: one frame per cluster
                    logger.warning("write_projective: a model built from clusters has no "
                                   "single projective frame; no projective_cameras.txt for it")
                    projective.append({})
                    continue
                names = {int(i): result.data.images[int(i)].name for i in m.image_ids}
                projective.append({names[int(i)]: m.projective.P[v]
                                   for v, i in enumerate(m.image_ids)
                                   if m.projective.registered[v]})
        if recs:
            write_models(recs, out, binary=options.binary, projective=projective)
    if report_path is not None:
        from ..report import write_report

        write_report(result, Path(report_path))
    if failed:  # the models that passed (and, with write_unverified, the others) go with it
        raise UnverifiedModelError(_unverified_message(result, failed, options, out),
                                   models=dict(enumerate(recs)), result=result)
    return dict(enumerate(recs))


def run_mapper(
    database_path: str | os.PathLike, options: MapperOptions | None = None
) -> MapperResult:
    """The whole pipeline without writing anything: database in, reconstructions out."""
    with quiet_pycolmap():
        return _run_mapper(database_path, options or MapperOptions())


def _run_mapper(database_path: str | os.PathLike, options: MapperOptions) -> MapperResult:
    """The stages in order; each is one call, timed and logged once."""
    options.validate()
    options = _with_threads(options)
    _seed_everything(options)
    timer = StageTimer()
    t_start = time.perf_counter()
    with timer("read database"):                                    # 1. read (read-only)
        data = read_stage(database_path, options)
    cleaning = None
    if options.clean_view_graph:
        with timer("view-graph cleaning"):                          # 2. wrong pairs judged
            data, cleaning = view_graph_cleaning_stage(data, options)
    down_weighted = frozenset() if cleaning is None or options.remove_suspect_pairs else \
        frozenset((s.image_id1, s.image_id2) for s in cleaning.suspects)
    with timer("EFNS fundamental matrices"):                        # 3. EFNS per pair
        F, efns_summary = refine_fundamental_matrices(data, options)
        pairs = pairs_for_tracks(data, efns_summary, options)
    if not pairs:
        raise UserError(f"None of the {len(data.pairs)} usable pairs keeps "
                        f"{options.read.min_num_inliers} matches that fit its fundamental matrix.")
    with timer("tracks and view graph"):                            # 4. tracks, view graph
        tracks = build_tracks(data.keypoints, pairs, options.tracks, last=down_weighted)
        graph = ViewGraph.from_pairs(pairs)
    logger.info("%d tracks (mean length %.2f)", tracks.n_tracks,
                float(tracks.lengths.mean()) if tracks.n_tracks else 0.0)
    components, unplaced = select_components(graph, data, options)

    models: list[ModelResult] = []
    with tempfile.TemporaryDirectory(prefix="gpsfm_", ignore_cleanup_errors=True) as tmpdir:
        # pycolmap's track completion reads a database: give it a private copy, never the user's.
        # The copy holds only what the reader accepted (COLMAP's C++ reader must not meet
        # damaged blobs).
        database_copy = write_sanitized_copy(data, Path(tmpdir) / "database.db")
        for k, comp in enumerate(progress(components, "components", unit="component")):
            label = f"component {k + 1}/{len(components)}"
            logger.info("%s: %d images", label, comp.size)
            try:                                                    # 5.-9. per component
                run = reconstruct_partitioned if \
                    needs_partition(comp.size, options.partition) else reconstruct_component
                m = run(data, tracks, graph.subgraph(comp), F, options, timer, database_copy,
                        down_weighted)
            except Exception as e:  # one component's failure must not cost the others
                logger.warning("%s (%d images) failed: %s: %s; no model for it", label,
                               comp.size, type(e).__name__, e,
                               exc_info=logger.isEnabledFor(logging.DEBUG))
                unplaced.update({int(i): f"its component failed ({type(e).__name__}: {e})"
                                 for i in comp})
                continue
            why = "its component could not be reconstructed" if m is None else \
                metric_ambiguity(m, data, options, label)
            if why:
                unplaced.update({int(i): why for i in comp})
                continue
            unplaced.update(m.unplaced)
            models.append(m)
    models.sort(key=lambda m: -m.reconstruction.num_reg_images())
    timer.times["total"] = time.perf_counter() - t_start
    return MapperResult(models, unplaced, timer.times, data, efns_summary, cleaning)


def _with_threads(options: MapperOptions) -> MapperOptions:
    """A copy of ``options`` whose stages use ``num_threads`` threads (resolved: all cores
    for ≤ 0); numba's pool is set to it."""
    n = set_num_threads(options.num_threads)
    logger.debug("%d thread(s)", n)
    efns = (dataclasses.replace(options.efns, num_threads=n) if kernels_available()
            else options.efns)   # the numpy route's chunk threads were slower (docs/scale.md)
    return dataclasses.replace(
        options, num_threads=n, efns=efns,
        view_graph_cleaning=dataclasses.replace(options.view_graph_cleaning, num_threads=n),
        metric_ba=dataclasses.replace(options.metric_ba, num_threads=n))


def _seed_everything(options: MapperOptions) -> None:
    """``options.seed`` reaches every random choice: pycolmap's RANSAC and triangulation."""
    import pycolmap

    pycolmap.set_random_seed(int(options.seed))
    options.metric_ba.random_seed = int(options.seed)


def read_stage(database_path: str | os.PathLike, options: MapperOptions) -> DatabaseData:
    """The database, read-only, with the pairs whose matches disagree with their own F
    filtered out; a user's mistake (nothing extracted, nothing matched) is one sentence."""
    data = filter_pairs(read_database(database_path, options.read), options.pair_filter)
    if not data.images:
        raise UserError(f"Database {data.path} has no images; run colmap feature_extractor first.")
    if not data.keypoints:
        raise UserError(f"Database {data.path} has no keypoints; run colmap feature_extractor.")
    if data.num_verified_pairs == 0:
        raise UserError(f"Database {data.path} has no verified image pairs; "
                        "run a colmap matcher (e.g. exhaustive_matcher) first.")
    if not data.pairs:
        reasons = ", ".join(f"{k}: {v}" for k, v in data.excluded.items())
        raise UserError(f"None of the {data.num_verified_pairs} verified pairs can be used "
                        f"({reasons}).")
    return data


def view_graph_cleaning_stage(data: DatabaseData, options: MapperOptions
                              ) -> tuple[DatabaseData, ViewGraphCleaningResult]:
    """The suspects of processors.view_graph_cleaning; the database's pairs without them
    with ``remove_suspect_pairs`` (else all of them: the suspects are down-weighted)."""
    sizes = {i: (data.cameras[im.camera_id].width, data.cameras[im.camera_id].height)
             for i, im in data.images.items() if im.camera_id in data.cameras}
    result = clean_view_graph(data.pairs, data.keypoints, sizes, options.view_graph_cleaning)
    result.image_names = {i: im.name for i, im in data.images.items()}
    remove = options.remove_suspect_pairs
    result.action = "removed" if remove else "down-weighted"
    if result.suspects:
        logger.info("view-graph cleaning: %d of %d pairs %s (the triplets through them "
                    "contradict their matches: wrong but self-consistent pairs, e.g. repeated "
                    "structure, or ill-conditioned F's)%s", len(result.suspects),
                    result.num_pairs, "removed" if remove else
                    f"down-weighted ×{options.suspect_weight:g} in the triplet cover and ADMM",
                    f"; {len(result.kept_for_connectivity)} such pairs kept to keep the view "
                    "graph connected" if remove and result.kept_for_connectivity else "")
    return (dataclasses.replace(data, pairs=list(result.kept)) if remove else data), result


def refine_fundamental_matrices(
    data: DatabaseData, options: MapperOptions
) -> tuple[dict[int, np.ndarray], dict]:
    """EFNS for every usable pair: pair_id -> F (x2ᵀ F x1 = 0), and a summary.

    The summary's ``inlier_masks`` maps pair_id -> (n_matches,) bool, the matches the
    estimate kept, for the pairs where EFNS dropped some (the others keep all).
    """
    F = {p.pair_id: p.F for p in data.pairs}
    summary = {"pairs": len(data.pairs), "refined": 0, "fallback": 0, "rms_before": [],
               "rms_after": [], "dropped_matches": 0,
               "inlier_masks": {}}
    if not options.use_efns or not data.pairs:
        return F, summary
    x1s = [data.keypoints[p.image_id1][p.matches[:, 0]] for p in data.pairs]
    x2s = [data.keypoints[p.image_id2][p.matches[:, 1]] for p in data.pairs]
    F_init = [p.F for p in data.pairs]
    try:
        F_new, infos = efns_fundamental_batch(x1s, x2s, F_inits=F_init, options=options.efns)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError) as e:
        logger.warning("EFNS failed (%s: %s); COLMAP's F used for every pair", type(e).__name__, e)
        summary["fallback"] = len(data.pairs)
        return F, summary
    for p, Fk, info in zip(data.pairs, F_new, infos):
        if info.converged and np.all(np.isfinite(Fk)):
            F[p.pair_id] = Fk
            summary["refined"] += 1
            if info.inlier_mask is not None and info.inlier_mask.shape == (p.num_inliers,) \
                    and not info.inlier_mask.all():
                summary["inlier_masks"][p.pair_id] = info.inlier_mask
                summary["dropped_matches"] += int((~info.inlier_mask).sum())
        else:
            summary["fallback"] += 1
        summary["rms_after"].append(float(info.rms_px))
        before = info.rms_px_init
        summary["rms_before"].append(float(before) if before is not None else float("nan"))
    if summary["fallback"]:
        logger.info("EFNS did not converge on %d of %d pairs; COLMAP's F used there",
                    summary["fallback"], len(data.pairs))
    n_matches = sum(p.num_inliers for p in data.pairs)
    logger.info("EFNS: %d of %d pairs refined; %d of %d matches (%.1f %%) farther than the "
                "outlier threshold from their F", summary["refined"], len(data.pairs),
                summary["dropped_matches"], n_matches,
                100.0 * summary["dropped_matches"] / max(n_matches, 1))
    return F, summary


def pairs_for_tracks(data: DatabaseData, summary: dict, options: MapperOptions) -> list:
    """The usable pairs with only the matches EFNS kept (pairs left with fewer than
    ``read.min_num_inliers`` are not used)."""
    if not options.tracks_from_efns_inliers:
        return list(data.pairs)
    out, lost = [], 0
    for p in data.pairs:
        mask = summary["inlier_masks"].get(p.pair_id)
        q = p if mask is None else dataclasses.replace(p, matches=p.matches[mask])
        if q.num_inliers >= options.read.min_num_inliers:
            out.append(q)
        else:
            lost += 1
    if lost:
        logger.info("%d pairs have fewer than %d matches within the EFNS threshold; not used",
                    lost, options.read.min_num_inliers)
    return out


def select_components(graph: ViewGraph, data: DatabaseData, options: MapperOptions
                      ) -> tuple[list[np.ndarray], dict[int, str]]:
    """The view-graph components to reconstruct (``min_model_size`` images or more), and why
    every other image is not placed."""
    components = graph.components()
    logger.info("%d images, %d usable pairs, %d view-graph component(s): %s", len(data.images),
                len(graph.pairs), len(components), " ".join(str(c.size) for c in components))
    in_graph = set(graph.image_ids.tolist())
    unplaced: dict[int, str] = {
        i: ("it has no usable keypoints" if i not in data.keypoints else
            "in no usable verified pair") for i in data.images if i not in in_graph
    }
    for c in components:
        if c.size < options.min_model_size:
            unplaced.update({int(i): f"its view-graph component has only {c.size} image(s) "
                             f"(< {options.min_model_size})" for i in c})
    big = [c for c in components if c.size >= options.min_model_size]
    if not big:
        raise UserError(f"No view-graph component has {options.min_model_size} or more images; "
                        "this method needs image triplets (match more images).")
    return big, unplaced


def reconstruct_component(
    data: DatabaseData, tracks: Tracks, graph: ViewGraph, F: dict[int, np.ndarray],
    options: MapperOptions, timer: StageTimer, database_copy: Path | None,
    down_weighted: frozenset = frozenset(), final_ba: bool = True,
    decide_principal_points: Callable[[], dict | None] | None = None,
) -> ModelResult | None:
    """One view-graph component, stage by stage:

    projective reconstruction -> self-calibration -> upgrade choice -> metric refinement
    -> verification (-> once more from every valid triplet when no upgrade explains the
    images or the model fails verification) -> final BA (plain least squares).

    ``decide_principal_points``: called at most once, before the first upgrade choice (not
    at all when no attempt gets that far); it returns the principal-point test that decides
    for this component (a cluster's: the first cluster's; it may block until that is known,
    controllers.cluster_pool), or None when the component tests its own.  The final BA here
    does not see that decision (the clusters, which get one, have none).
    """
    problem = component_problem(data, tracks, graph, F, options, down_weighted)
    attempts = projective_attempts(options)
    best: ModelResult | None = None
    why = ""
    decided: list = []  # the decision, once asked for

    def decide(o: MapperOptions) -> MapperOptions:
        if decide_principal_points is None:
            return o
        if not decided:
            decided.append(decide_principal_points())
        return o if decided[0] is None else _principal_points_decided(o, decided[0])

    for attempt, projective_options in enumerate(attempts):
        last = attempt == len(attempts) - 1
        m = _attempt(problem, projective_options, graph, data, options, timer, database_copy,
                     last, decide)
        if m is not None:
            m.rebuilt_because = why
            if best is None or _agreement(m) > _agreement(best):
                best = m
        if best is not None and (best.verified or last):
            break
        why = ("the minimal cover gave no usable model (see the lines above)" if m is None else
               "the first model failed verification: " + m.verification.final.describe(
                   {i: im.name for i, im in data.images.items()}, max_items=3))
        logger.warning("%s; building the projective reconstruction again from every valid "
                       "triplet", why)
    if best is None:
        return None
    if final_ba:
        with timer("final BA"):
            best.final_ba = final_bundle_adjustment(
                best.reconstruction,
                _with_principal_points(options, best.principal_points).metric_ba)
    if best.reconstruction.num_reg_images() < options.min_model_size:
        return None
    return best


def _component_data(data: DatabaseData, graph: ViewGraph) -> DatabaseData:
    """``data`` with only the images, keypoints and pairs of ``graph``'s component (what the
    cluster workers get: each holds a copy)."""
    ids = set(graph.image_ids.tolist())
    images = {i: im for i, im in data.images.items() if i in ids}
    cams = {im.camera_id for im in images.values()}
    return dataclasses.replace(
        data, images=images, cameras={c: v for c, v in data.cameras.items() if c in cams},
        keypoints={i: v for i, v in data.keypoints.items() if i in ids}, pairs=list(graph.pairs))


def reconstruct_cluster(
    k: int, image_ids: np.ndarray, n_clusters: int, data: DatabaseData, tracks: Tracks,
    graph: ViewGraph, F: dict[int, np.ndarray], options: MapperOptions, timer: StageTimer,
    database_copy: Path | None, down_weighted: frozenset = frozenset(),
    decide_principal_points: Callable[[], dict | None] | None = None,
) -> ModelResult | None:
    """Cluster ``k`` of a partitioned component (``image_ids`` of the component's ``graph``)
    as a component of its own, without its final BA; None when it gives no verified model.
    pycolmap's random seed is set from ``options.seed`` and ``k``: the same model in this
    process or in a worker (controllers.cluster_pool).  ``decide_principal_points``: see
    reconstruct_component."""
    import pycolmap

    pycolmap.set_random_seed((int(options.seed) + k) % 2**31)
    label = f"cluster {k + 1}/{n_clusters}"
    logger.info("%s: %d images", label, len(image_ids))
    try:
        m = reconstruct_component(data, tracks, graph.subgraph(image_ids), F, options, timer,
                                  database_copy, down_weighted, final_ba=False,
                                  decide_principal_points=decide_principal_points)
    except Exception as e:  # one cluster's failure leaves its images to the others
        logger.warning("%s failed: %s: %s", label, type(e).__name__, e,
                       exc_info=logger.isEnabledFor(logging.DEBUG))
        return None
    if m is None:
        logger.warning("%s: no model; its images are left to the others' points", label)
        return None
    if not m.verified:
        logger.warning("%s: its model failed verification; not merged", label)
        return None
    return m


@dataclass
class ClusterStageResult:
    """What the clusters of a partitioned component gave (cluster_stage)."""

    #: One per cluster, in the partition's order: its verified model, or None.
    models: list
    #: The principal-point test that decided for all clusters (the first cluster's, else the
    #: first cluster with one), or None.
    principal_points: dict | None
    #: Cluster index -> why its worker gave no answer (died, timed out), for the clusters
    #: the pool did not finish.
    worker_errors: dict = field(default_factory=dict)
    #: The clusters run again in this process after their worker died.
    rerun_here: list = field(default_factory=list)


def cluster_stage(clusters: list, data: DatabaseData, tracks: Tracks, graph: ViewGraph,
                  F: dict[int, np.ndarray], options: MapperOptions, timer: StageTimer,
                  database_copy: Path | None, down_weighted: frozenset = frozenset()
                  ) -> ClusterStageResult:
    """Every cluster as a component of its own (reconstruct_cluster): the first here while
    the worker processes start (controllers.cluster_pool), its principal-point decision for
    the others, the others on the workers (or here, one after the other), a cluster whose
    worker died run again here."""
    # One projective reconstruction per cluster: a cluster that no upgrade explains is not
    # built again from every triplet (its images are placed by absolute pose on the merged
    # clusters' points instead, as the metric stage places any image no triplet reached).
    # All upgrade candidates are tried, and a cluster goes on with the best even when none
    # explains half of its core observations: measured 2026-12-20, dropping such clusters
    # instead (self-calibration's and the largest consistent block's upgrades only) lost 7 of
    # the 42 clusters of the 1008-image survey, and 11 more could then not be merged (fewer
    # than 4 images shared with the merged ones); a wrong cluster is the merge's to reject.
    cluster_options = dataclasses.replace(options, projective_retry=False)
    K = len(clusters)
    workers = min(options.num_threads if options.cluster_workers <= 0
                  else options.cluster_workers, K - 1)
    pool = None
    if workers > 1:  # started now: their start-up overlaps the first cluster
        try:
            pool = ClusterPool(workers, ClusterJob(
                _component_data(data, graph), tracks.subset(graph.image_ids.tolist()), graph,
                F, database_copy, down_weighted, K,
                threads=max(1, options.num_threads // workers),
                log_level=logger.getEffectiveLevel()))
            logger.info("clusters 2-%d on %d worker processes (%d thread(s) each)", K,
                        workers, pool.job.threads)
        except (OSError, pickle.PicklingError, ValueError) as e:
            logger.warning("no worker processes (%s: %s); the clusters run one after the "
                           "other here", type(e).__name__, e)
    models: list[ModelResult | None] = [None] * K
    errors: dict[int, str] = {}
    rerun: list[int] = []

    def here(o: MapperOptions) -> MapperOptions:
        # A cluster run in this process (the first; one whose worker died) gets a worker's
        # threads, not all of them: with several threads Ceres and numba sum in an order of
        # their own, so the first cluster's model and its principal-point decision (for every
        # cluster) changed from run to run (measured 2026-12-21 on the 198-image survey:
        # 31,382 / 31,380 / 31,376 points in three runs, its first upgrade candidate
        # explaining 18,248 or 18,240 observations; a marginal cluster's verification can tip
        # on less).  Single-threaded, every cluster's model is the same whoever runs it.
        return o if pool is None else _with_threads(
            dataclasses.replace(o, num_threads=pool.job.threads))

    try:
        with timer("clusters"):
            if pool is not None:
                # The workers start on clusters 2, 3, ... now; each waits for the first
                # cluster's principal-point decision before its upgrade choice.  Their start-up
                # and those clusters' projective reconstructions overlap the first cluster (the
                # cores are shared by one process more meanwhile); before, every worker waited
                # for the first cluster before it began.
                left = pool.start([ClusterTask(k, clusters[k].image_ids, cluster_options,
                                               await_principal_points=True)
                                   for k in range(1, 1 + workers)])
                started = set(range(1, 1 + workers)) - {t.k for t in left}
            models[0] = reconstruct_cluster(0, clusters[0].image_ids, K, data, tracks, graph,
                                            F, here(cluster_options), timer, database_copy,
                                            down_weighted)
            pp_test = models[0].principal_points if models[0] is not None else None
            if pool is not None:
                pool.decide(pp_test)
            if pp_test is not None:
                # The first cluster's principal-point test decides for the others and the
                # merge (one test instead of one per cluster: the same cameras).
                cluster_options = _principal_points_decided(cluster_options, pp_test)
            if pool is not None:
                finished = [1]

                def done(k: int, outcome) -> None:
                    for name, t in outcome.times.items():  # (summed over the workers)
                        timer.times[name] = timer.times.get(name, 0.0) + t
                    if outcome.error:
                        logger.warning("cluster %d/%d failed: %s", k + 1, K, outcome.error)
                    finished[0] += 1
                    logger.info("clusters: %d/%d done (cluster %d: %s)", finished[0], K, k + 1,
                                "a model" if outcome.model is not None else "no model")
                outcomes = pool.run([ClusterTask(k, clusters[k].image_ids, cluster_options)
                                     for k in range(1, K) if k not in started], on_done=done,
                                    timeout_s=options.cluster_timeout_s)
                for k, o in outcomes.items():
                    models[k] = o.model
                    if o.error:
                        errors[k] = o.error
                # A cluster whose worker process died (killed for memory, a crash) runs here.
                lost = rerun = sorted(k for k, o in outcomes.items() if o.retry)
            else:
                lost = list(range(1, K))
            for k in progress(lost, "clusters", unit="cluster"):
                models[k] = reconstruct_cluster(k, clusters[k].image_ids, K, data, tracks,
                                                graph, F, here(cluster_options), timer,
                                                database_copy, down_weighted)
    except BaseException:
        if pool is not None:  # the run is abandoned (an error, Ctrl-C): end them at once
            pool.close(kill=True)
            pool = None
        raise
    finally:
        set_num_threads(options.num_threads)  # numba's pool is the process's (here())
        if pool is not None:
            pool.close()
    if pp_test is None:  # the first cluster with a test (each tested itself)
        pp_test = next((m.principal_points for m in models
                        if m is not None and m.principal_points is not None), None)
    return ClusterStageResult(models, pp_test, errors, rerun)


def reconstruct_partitioned(
    data: DatabaseData, tracks: Tracks, graph: ViewGraph, F: dict[int, np.ndarray],
    options: MapperOptions, timer: StageTimer, database_copy: Path | None,
    down_weighted: frozenset = frozenset(),
) -> ModelResult | None:
    """A component too large for one projective frame, stage by stage:

    partition into overlapping clusters (processors.partition) -> each cluster as a component
    of its own (cluster_stage: reconstruct_component without its final BA, on worker
    processes; a cluster whose model fails verification is not used) -> merge by the shared
    images (estimators.cluster_merge) -> metric refinement of the whole component from the
    merged cameras (images no merged cluster placed: by absolute pose) -> verification ->
    final BA.
    """
    import pycolmap

    with timer("partition"):
        clusters = partition_view_graph(graph, options.partition)
    logger.info("component of %d images cut into %d clusters of %s images (leaves of at most "
                "%d, %d shared with the neighbours)", graph.n_images, len(clusters),
                "/".join(str(c.image_ids.size) for c in clusters),
                options.partition.leaf_max_num_images, options.partition.image_overlap)
    stage = cluster_stage(clusters, data, tracks, graph, F, options, timer, database_copy,
                          down_weighted)
    models, pp_test = stage.models, stage.principal_points
    if all(m is None for m in models):
        return None
    pycolmap.set_random_seed(int(options.seed))  # the merge's RANSAC and absolute poses:
    with timer("cluster merge"):                 # the same draws whoever ran the clusters
        merged = merge_clusters([None if m is None else m.reconstruction for m in models],
                                [c.leaf for c in clusters], options.cluster_merge)
    for a in merged.alignments:
        if not a.accepted:
            logger.warning("cluster %d/%d not merged: %s", a.cluster + 1, len(clusters), a.why)
    logger.info("cluster merge: %d of %d clusters in one frame (%d images; the shared cameras "
                "agree to a median %s deg after the alignments)", len(merged.merged_clusters),
                len(clusters), merged.image_ids.size,
                ", ".join(f"{a.rotation_deg:.3f}" for a in merged.alignments
                          if a.accepted and a.target >= 0) or "-")
    problem = component_problem(data, tracks, graph, F, options, down_weighted)
    registered = np.isin(problem.image_ids, merged.image_ids)
    if not np.array_equal(problem.image_ids[registered], merged.image_ids):  # K, R, t order
        raise ValueError("the merged images are not the component's, in its order")
    proj = SimpleNamespace(registered=registered, unplaced={
        int(v): "in no cluster whose model was merged" for v in np.flatnonzero(~registered)})
    choice = UpgradeChoice(merged.K, merged.R, merged.t, camera_params=merged.camera_params)
    # The merged cameras are the clusters' (each refined on its own images, the overlaps
    # aligned to 0.05–0.4°): the metric BA of all of them runs to Ceres' relative tolerance
    # of 1e-4 (ClusterMergeOptions.function_tolerance), not the 1e-3 that suffices after a BA
    # of the core tracks.
    options = _with_principal_points(options, pp_test)
    options = dataclasses.replace(options, metric_ba=dataclasses.replace(
        options.metric_ba, function_tolerance=min(options.metric_ba.function_tolerance,
                                                  options.cluster_merge.function_tolerance)))
    with timer("metric refinement"):
        try:
            metric = metric_refinement_stage(problem, proj, choice, data, options,
                                             database_copy, register_first=True)
        except ValueError as e:
            logger.warning("component of %d images: metric refinement of the merged clusters "
                           "failed (%s)", graph.n_images, e)
            return None
    rec = metric.reconstruction
    check = None
    if options.verify:
        with timer("verification"):
            check = verify_and_repair(rec, graph.pairs, data, problem.image_ids, database_copy,
                                      metric_refinement_options(options), options)
    m = ModelResult(rec, problem.image_ids, _unplaced(proj, metric, check, problem.image_ids),
                    metric=metric, verification=check, principal_points=pp_test,
                    clusters=models, merge=merged, cluster_stage=stage)
    with timer("final BA"):
        m.final_ba = final_bundle_adjustment(rec, dataclasses.replace(
            options.metric_ba, function_tolerance=options.cluster_merge.final_function_tolerance))
    if rec.num_reg_images() < options.min_model_size:
        return None
    return m


def _agreement(m: ModelResult) -> float:
    """How well a model agrees with its pairs (to keep the better of two attempts)."""
    v = m.verification
    return 2.0 if v is None or v.passed else float(v.final.model_agreement)


def _attempt(problem: ComponentProblem, projective_options: ProjectiveOptions,
             graph: ViewGraph, data: DatabaseData, options: MapperOptions, timer: StageTimer,
             database_copy: Path | None, last: bool,
             decide: Callable[[MapperOptions], MapperOptions] = lambda o: o
             ) -> ModelResult | None:
    """One projective reconstruction, its metric upgrade, refinement and verification; None
    when it places too few images, when no upgrade explains the images (unless ``last``) or
    when nothing is left to refine.  ``decide``: the options with the principal-point
    decision, applied from the upgrade choice on (the stages before do not use it)."""
    image_ids = problem.image_ids
    with timer("projective reconstruction"):
        proj = projective_stage(problem, projective_options)
    if proj.registered.sum() < options.min_model_size:
        logger.warning("component of %d images: only %d placed", len(image_ids),
                       int(proj.registered.sum()))
        return None
    with timer("self-calibration"):
        sc = self_calibration_stage(problem, proj, data, options)
    options = decide(options)
    with timer("upgrade choice"):
        choice = choose_upgrade(problem, proj, sc, data, options)
    if choice.projective is not None:  # the consistent block's upgrade: its views only
        proj, sc = choice.projective, choice.self_calibration
    if not (choice.explains_core or last):
        logger.info("no metric upgrade explains half of the core observations (best %d of %d)",
                    choice.candidates[choice.chosen].explained, choice.core_observations)
        return None
    with timer("principal-point test"):
        pp_test = principal_point_stage(choice, problem.image_ids[proj.registered], data,
                                        options)
    options = _with_principal_points(options, pp_test)
    with timer("metric refinement"):
        try:
            metric = metric_refinement_stage(problem, proj, choice, data, options,
                                             database_copy)
        except ValueError as e:  # nothing left to refine
            logger.warning("component of %d images: metric refinement failed (%s)",
                           len(image_ids), e)
            return None
    rec = metric.reconstruction
    check = None
    if options.verify:
        with timer("verification"):
            check = verify_and_repair(rec, graph.pairs, data, image_ids, database_copy,
                                      metric_refinement_options(options), options)
    return ModelResult(rec, image_ids, _unplaced(proj, metric, check, image_ids), proj, sc,
                       metric, check, choice, principal_points=pp_test)


def _unplaced(proj, metric: MetricRefinementResult, check: VerificationStage | None,
              image_ids: np.ndarray) -> dict[int, str]:
    """image_id -> why it is not in the model, for the component's images."""
    unplaced = {int(image_ids[v]): why for v, why in proj.unplaced.items()}
    for i in metric.registered_by_pose_ids + (check.replaced_image_ids if check else []):
        unplaced.pop(int(i), None)
    for i in metric.deregistered_image_ids:
        unplaced[int(i)] = ("removed by the metric bundle adjustment (its camera did not fit "
                            "the other images)")
    for i in (check.deregistered_image_ids if check else []):
        unplaced[int(i)] = ("removed by the metric bundle adjustment after the verification's "
                            "repair (its camera did not fit the other images)")
    for i in (check.removed_image_ids if check else []):
        unplaced[int(i)] = ("its verified pairs contradict its placement, and absolute pose "
                            "could not place it consistently")
    for i in (check.misfit_removed_image_ids if check else []):
        unplaced[int(i)] = ("the model explains its verified pairs far worse than their own "
                            "two-view geometries (bent), also after placing it again by "
                            "absolute pose")
    return unplaced


def component_problem(data: DatabaseData, tracks: Tracks, graph: ViewGraph,
                      F: dict[int, np.ndarray], options: MapperOptions,
                      down_weighted: frozenset = frozenset()) -> ComponentProblem:
    """The component's F's in the paper's convention, their weights (inlier counts, times
    ``suspect_weight`` for the cleaning's suspects in ``down_weighted``, (image_id1,
    image_id2) pairs), tracks and core tracks."""
    image_ids = graph.image_ids
    index = {int(i): k for k, i in enumerate(image_ids)}
    # The paper's convention: x_iᵀ F_ij x_j = 0; COLMAP's F of (id1, id2) is F_{id2 id1}.
    F_hat, weights = {}, {}
    for p in graph.pairs:
        i, j = index[p.image_id1], index[p.image_id2]
        F_hat[(i, j)] = F[p.pair_id].T
        weights[(i, j)] = float(p.num_inliers) * (
            options.suspect_weight if (p.image_id1, p.image_id2) in down_weighted else 1.0) * (
            options.planar_weight if p.config in (4, 6) else 1.0)
    sub = tracks.subset(image_ids.tolist())
    obs_view = np.searchsorted(image_ids, sub.obs_image_id)
    cams = [data.cameras[data.images[int(i)].camera_id] for i in image_ids]
    sizes = np.array([[c.width, c.height] for c in cams], dtype=np.float64)
    # The projective core on a subset of the tracks (its BA is the costly part).
    core = longest_tracks_per_view(obs_view, sub.obs_track, sub.n_tracks,
                                   options.core_tracks_per_image)
    return ComponentProblem(image_ids, F_hat, weights, sub, obs_view, sizes, cams, core)


def projective_attempts(options: MapperOptions) -> list[ProjectiveOptions]:
    """The minimal triplet cover, then (``projective_retry``) every valid triplet: a
    projective reconstruction that no metric upgrade explains is built once more from a
    non-minimal cover (more redundancy in ADMM, another start for the projective BA)."""
    attempts = [options.projective]
    if options.projective_retry and options.core_tracks_per_image > 0:
        attempts.append(dataclasses.replace(options.projective, cover=dataclasses.replace(
            options.projective.cover, minimal=False)))
    return attempts


def projective_stage(problem: ComponentProblem, options: ProjectiveOptions):
    """GPSfM on the core tracks: cover, ADMM, cameras, triangulation, projective BA."""
    co, sub = problem.core_obs, problem.tracks
    proj = projective_reconstruction(
        problem.F_hat, problem.weights, problem.obs_view[co],
        problem.core_index[sub.obs_track[co]], sub.obs_xy[co],
        n_views=len(problem.image_ids), image_sizes=problem.sizes, options=options)
    logger.info("projective reconstruction: %d/%d images, %d of %d tracks, median "
                "reprojection error %.3f px", int(proj.registered.sum()), len(problem.image_ids),
                int(problem.core.sum()), sub.n_tracks, float(np.nanmedian(proj.obs_residual_px)))
    return proj


def self_calibration_stage(problem: ComponentProblem, proj, data: DatabaseData,
                           options: MapperOptions):
    """The metric upgrade of the registered views (estimators.self_calibration)."""
    sc = self_calibrate_views(problem, proj, data, options, np.flatnonzero(proj.registered))
    if not sc.reliable:
        logger.warning("self-calibration is unreliable for this component; the metric "
                       "bundle adjustment may not recover")
    return sc


def consistent_block_stage(problem: ComponentProblem, proj, data: DatabaseData,
                           options: MapperOptions):
    """The self-calibration of the largest block of registered views that has a consistent
    one (processors.calibration_blocks), with the projective result restricted to it (the
    other views unplaced: the metric stage places them by absolute pose); None when no block
    of ``calibration_blocks.min_fraction`` of the views is consistent."""
    reg = np.flatnonzero(proj.registered)
    co = problem.core_obs
    C = covisibility(problem.obs_view[co], problem.core_index[problem.tracks.obs_track[co]],
                     len(problem.image_ids))

    def calibrate(views: np.ndarray):
        with _QuietSelfCalibration():  # the blocks that fail say nothing new
            try:
                return self_calibrate_views(problem, proj, data, options, views)
            except (RuntimeError, ValueError, np.linalg.LinAlgError) as e:
                # (e.g. nearly collinear views: no start value): an inconsistent block
                logger.debug("block of %d views: self-calibration failed (%s)", len(views), e)
                return SimpleNamespace(reliable=False)

    enough = max(options.min_model_size,
                 int(np.ceil(options.calibration_blocks.min_fraction * len(reg))))
    block, block_sc = largest_consistent_block(C, reg, calibrate, options.calibration_blocks,
                                               enough=enough)
    if block is None or len(block) < enough:
        logger.info("no block of %.0f %% of the images self-calibrates consistently (largest "
                    "%d of %d)", 100 * options.calibration_blocks.min_fraction,
                    0 if block is None else len(block), len(reg))
        return None
    logger.info("self-calibration: the largest consistent block has %d of %d images (focal "
                "length %s px); upgraded alone, the other %d images to be placed by absolute "
                "pose on its points", len(block), len(reg),
                ", ".join(f"{f:.1f}" for f in block_sc.focal if np.isfinite(f)),
                len(reg) - len(block))
    registered = np.zeros_like(proj.registered)
    registered[block] = True
    unplaced = dict(proj.unplaced)
    unplaced.update({int(v): "outside the largest block of images that self-calibrates "
                     "consistently" for v in reg if not registered[v]})
    return block_sc, dataclasses.replace(proj, registered=registered, unplaced=unplaced)


class _QuietSelfCalibration:
    """Self-calibration's warnings off (the block search tries many blocks that fail)."""

    def __enter__(self):
        self.level = logger.level
        logger.setLevel(max(self.level, logging.ERROR))

    def __exit__(self, *exc):
        logger.setLevel(self.level)


def self_calibrate_views(problem: ComponentProblem, proj, data: DatabaseData,
                         options: MapperOptions, views: np.ndarray):
    """Self-calibration of the projective cameras of ``views`` (k,) sorted view indices, with
    the core observations among them (for cheirality)."""
    cam_ids = np.array([data.images[int(problem.image_ids[v])].camera_id for v in views])
    uniq_cams, cam_index = np.unique(cam_ids, return_inverse=True)
    pps = np.stack([principal_point(problem.cameras[v]) for v in views])
    focal_prior = np.array([
        mean_focal_length(data.cameras[c]) if data.cameras[c].has_prior_focal_length and
        data.cameras[c].model_known else np.nan for c in uniq_cams
    ])
    pos = np.full(len(problem.image_ids), -1)
    pos[views] = np.arange(len(views))
    co = problem.core_obs
    ov = problem.obs_view[co]
    inside = pos[ov] >= 0
    return self_calibrate(
        proj.P[views], proj.X, principal_points=pps, image_sizes=problem.sizes[views],
        camera_index=cam_index, focal_prior=focal_prior, options=options.self_calibration,
        obs_image_index=pos[ov][inside],
        obs_point_index=problem.core_index[problem.tracks.obs_track[co]][inside],
    )


def choose_upgrade(problem: ComponentProblem, proj, sc, data: DatabaseData,
                   options: MapperOptions) -> UpgradeChoice:
    """Self-calibration's upgrade; when it is unreliable, the first of these whose metric BA on
    the core tracks explains half of its core observations (else the one that explains the
    largest share; the images decide): self-calibration's own, the upgrade of the largest
    consistently self-calibrating block (consistent_block_stage: its other images are placed
    by absolute pose later), the other candidates (refined starts, then fixed focal
    lengths)."""
    if options.core_tracks_per_image <= 0:
        return UpgradeChoice(sc.K, sc.R, sc.t)
    threshold = options.metric_ba.filter_max_reproj_error

    def candidates():
        yield sc, proj
        if sc.reliable:
            return
        # (the block's other images must be placed by absolute pose in the metric stage)
        if options.calibration_blocks.enabled and options.register_images:
            block = consistent_block_stage(problem, proj, data, options)
            if block is not None:
                yield block
        for alternative in sc.alternatives[:options.max_upgrade_candidates]:
            yield alternative, proj

    choice = UpgradeChoice(sc.K, sc.R, sc.t)
    best_rec, best_share = None, -1.0
    for k, (cand, p) in enumerate(candidates()):
        reg = np.flatnonzero(p.registered)
        _, ov, ot, oxy = _registered_observations(problem, p)
        in_core = problem.core[ot]
        rec = _build_metric(problem, p, data, cand.K, cand.R, cand.t, threshold * 4,
                            in_core=in_core)
        pre = bundle_adjust(rec, options.metric_ba, refine_extra_params=False)
        K, R, t = metric_cameras(rec, problem.image_ids[reg])
        _, ok = triangulate_metric(K, R, t, problem.sizes[reg], ov, ot, oxy,
                                   problem.tracks.n_tracks, threshold, obs_mask=in_core)
        c = UpgradeCandidate(cand.method, int(ok.sum()), int(in_core.sum()),
                             block=p is not proj)
        choice.candidates.append(c)
        if not sc.reliable:
            logger.info("upgrade candidate %d (%s%s): %d of %d core observations within %.0f "
                        "px after a metric BA (%d iterations, %.2f s)", k, cand.method,
                        f", a block of {reg.size} images" if c.block else "", c.explained,
                        c.core_observations, threshold, pre["iterations"], pre["seconds"])
        share = c.explained / max(c.core_observations, 1)
        if share > best_share:
            choice.chosen, choice.K, choice.R, choice.t, choice.core_ba = k, K, R, t, pre
            choice.core_observations = c.core_observations
            choice.projective = p if c.block else None
            choice.self_calibration = cand if c.block else None
            choice.core_reconstruction = rec
            best_rec, best_share = rec, share
        if choice.explains_core:
            break
    if len(choice.candidates) > 1:  # a doubtful start: converge on the core tracks first
        reg_ids = problem.image_ids[np.flatnonzero(
            (choice.projective or proj).registered)]
        choice.core_ba = bundle_adjust(best_rec, dataclasses.replace(
            options.metric_ba, function_tolerance=1e-6, max_num_iterations=200),
            refine_extra_params=False)
        choice.K, choice.R, choice.t = metric_cameras(best_rec, reg_ids)
    return choice


def principal_point_stage(choice: UpgradeChoice, reg_ids: np.ndarray, data: DatabaseData,
                          options: MapperOptions) -> dict | None:
    """Whether the metric refinement frees the principal points: every camera of the model
    shared by enough images, at COLMAP's default principal point, and the core tracks telling
    it (estimators.metric_ba.check_principal_points); None when not tested.  When they are
    freed, ``choice`` starts the refinement from the test's converged cameras of ``reg_ids``
    (its K, R, t and ``camera_params``).  ``choice.core_reconstruction`` is let go."""
    o = options.metric_ba
    rec, choice.core_reconstruction = choice.core_reconstruction, None
    if o.refine_principal_point or rec is None or o.principal_point_min_images <= 0:
        return None
    cams = principal_point_cameras(rec, data.cameras, o.principal_point_min_images)
    model_cams = {int(rec.image(i).camera_id) for i in rec.reg_image_ids()}
    if not cams or set(cams) != model_cams:
        # (pycolmap frees the principal points of all cameras or of none, and a camera with
        # few images or a calibrated one must keep its own)
        logger.info("principal points fixed: %d of the model's %d camera(s) have %d or more "
                    "images and the default principal point", len(cams), len(model_cams),
                    o.principal_point_min_images)
        return None
    info = check_principal_points(rec, cams, o)
    if info is None:
        return None
    tested = info.pop("reconstruction")
    if info["free"]:
        choice.K, choice.R, choice.t = metric_cameras(tested, reg_ids)
        choice.camera_params = info["camera_params"]
    shifts = ", ".join(f"camera {c} {s:.1f} px" for c, s in info["shift_px"].items())
    if info["free"]:
        logger.info("principal points refined: the core tracks tell them (%s from the image "
                    "centre; likelihood ratio %.3g > %.3g, %.2f s)", shifts, info["statistic"],
                    info["threshold"], info["seconds"])
    elif not info["converged"]:
        logger.info("principal points fixed at the image centres: the test's BAs found no "
                    "optimum within %d iterations (a long valley, as of nearly parallel "
                    "views; free: %s)", o.principal_point_test_max_iterations, shifts)
    elif not info["within_limit"]:
        logger.warning("principal points fixed at the image centres: free, one moved more "
                       "than %.0f%% of its image (%s)", 100 * o.max_principal_point_shift,
                       shifts)
    else:
        logger.info("principal points fixed at the image centres: the core tracks do not tell "
                    "them (likelihood ratio %.3g ≤ %.3g; free: %s)", info["statistic"],
                    info["threshold"], shifts)
    return info


def _with_principal_points(options: MapperOptions, test: dict | None) -> MapperOptions:
    """``options`` with the metric BA freeing the principal points the test freed (and only
    those cameras': metric_ba.principal_point_camera_ids); unchanged when it freed none."""
    if test is None or not test["free"]:
        return options
    return dataclasses.replace(options, metric_ba=dataclasses.replace(
        options.metric_ba, refine_principal_point=True,
        principal_point_camera_ids=tuple(sorted(test["camera_params"]))))


def _principal_points_decided(options: MapperOptions, test: dict) -> MapperOptions:
    """``options`` that carry a principal-point test's decision: the freed cameras refined,
    or (fixed) no further test."""
    if test["free"]:
        return _with_principal_points(options, test)
    return dataclasses.replace(options, metric_ba=dataclasses.replace(
        options.metric_ba, principal_point_min_images=0))


def metric_refinement_options(options: MapperOptions) -> MetricBAOptions:
    """The full metric BA's options: with the cameras settled on the core tracks, complete the
    tracks first, then one BA (distortion included) and a filter."""
    # (The plain least-squares polish runs once, after the verification: final_stage.)
    metric_options = dataclasses.replace(options.metric_ba, final_loss=None)
    if options.core_tracks_per_image > 0 and options.metric_single_round:
        metric_options = dataclasses.replace(metric_options, extra_params_from_round=0,
                                             triangulate_first=True, num_rounds=1)
    elif options.core_tracks_per_image > 0:  # distortion from the first round
        metric_options = dataclasses.replace(metric_options, extra_params_from_round=0)
    return metric_options


def metric_refinement_stage(problem: ComponentProblem, proj, choice: UpgradeChoice,
                            data: DatabaseData, options: MapperOptions,
                            database_copy: Path | None,
                            register_first: bool = False) -> MetricRefinementResult:
    """Every track triangulated from the chosen cameras, pycolmap's BA with track completion;
    weak images re-localised, missing ones placed by absolute pose, then one more round
    (``register_first``: the missing ones placed before the first BA, which then refines
    them too — for cameras that are already metric and refined, as a merge's).
    Raises ValueError when nothing is left to refine."""
    if choice.core_ba is not None:
        logger.info("metric BA on the core tracks: %d iterations, %.2f s",
                    choice.core_ba["iterations"], choice.core_ba["seconds"])
    metric_options = metric_refinement_options(options)
    db = str(database_copy) if database_copy else None
    rec = _build_metric(problem, proj, data, choice.K, choice.R, choice.t,
                        options.metric_ba.filter_max_reproj_error * 4)
    for camera_id, params in (choice.camera_params or {}).items():
        rec.cameras[int(camera_id)].params = params
    first = register_missing_images(rec, problem.image_ids, db, metric_options,
                                    options.register_min_inliers) \
        if register_first and options.register_images else []
    info = metric_refinement(rec, metric_options, database_path=db)
    result = MetricRefinementResult(rec, info["rounds"], info["final"],
                                    list(info["deregistered_image_ids"]))
    result.registered_by_pose_ids = [i for i in first
                                     if i not in result.deregistered_image_ids]
    # An image that kept few of its observations has a pose the metric BA could not pull back
    # (a projectively distorted camera, e.g. a near-planar view of a facade): re-localise it
    # on the other images' points.  Images no triplet reached, or that the metric BA removed,
    # are placed by absolute pose on the model's points, as an incremental mapper registers
    # its next image.
    reg_ids = problem.image_ids[np.flatnonzero(proj.registered)]
    moved = relocalize_weak_images(rec, data, problem.tracks, reg_ids,
                                   options.relocalize_min_fraction)
    added = register_missing_images(rec, problem.image_ids, db, metric_options,
                                    options.register_min_inliers) \
        if options.register_images else []
    result.relocalized_image_ids = moved
    # Complete the new images' tracks, then one more BA + filter round; images that round
    # removes (their camera moved with the new ones) get one more chance by absolute pose,
    # and one more round.
    for k in range(2):
        if not (moved or added):
            break
        again = metric_refinement(rec, dataclasses.replace(
            metric_options, num_rounds=1, triangulate_first=True, extra_params_from_round=0),
            database_path=db)
        result.rounds += again["rounds"]
        result.final = again["final"]
        result.registered_by_pose_ids += added
        lost = [int(i) for i in again["deregistered_image_ids"]]
        result.deregistered_image_ids = [i for i in result.deregistered_image_ids
                                         if i not in result.registered_by_pose_ids] + lost
        moved, added = [], []
        if k == 0 and lost and options.register_images:
            added = register_missing_images(rec, problem.image_ids, db, metric_options,
                                            options.register_min_inliers, candidates=lost)
    return result


def verify_and_repair(rec, pairs: list, data: DatabaseData, image_ids: np.ndarray,
                      database_copy: Path | None, metric_options: MetricBAOptions,
                      options: MapperOptions) -> VerificationStage:
    """The model against its component's verified ``pairs`` (processors.verification).

    Images that no verified triplet supports, whose pairs mostly disagree, or that the model
    explains far worse than their pairs' own F's do (misfit: bent), in a model that is
    supported as a whole, are taken out and placed again by absolute pose on the others'
    points (then one BA round); those that no verified triplet supports then, or that are
    still misfit, are removed.  A model that is not supported as a whole is left as it is:
    the caller does not write it as a success.
    """
    t0 = time.perf_counter()
    names = {i: im.name for i, im in data.images.items()}
    first = verify_model(rec, pairs, data.keypoints, options.verification)
    logger.info("verification: %s", first.describe(names))
    stage = VerificationStage(first, first)
    if not first.suspect_image_ids or not first.model_supported:
        if not first.passed:
            logger.warning("the model disagrees with its verified pairs: %s",
                           first.describe(names))
        stage.seconds = time.perf_counter() - t0
        return stage
    # Suspects (no verified triplet, or most of their matches disagree) are placed again from
    # the other images' points alone; afterwards only verified-triplet support decides.
    failed = list(first.suspect_image_ids)
    deregister_images(rec, failed)
    db = str(database_copy) if database_copy else None
    placed = register_missing_images(rec, image_ids, db, metric_options,
                                     options.register_min_inliers, candidates=failed)
    if placed:
        info = metric_refinement(rec, dataclasses.replace(
            metric_options, num_rounds=1, triangulate_first=True, extra_params_from_round=0),
            database_path=db)
        stage.deregistered_image_ids = [int(i) for i in info["deregistered_image_ids"]
                                        if int(i) not in failed]
    final = verify_model(rec, pairs, data.keypoints, options.verification)
    # A model the repair shows to be unsupported as a whole fails as it is: trimming it down to
    # the images that still agree would measure the majority against a shrunken model.
    # Images still misfit after being placed again are bent with their neighbours: removed.
    # (One that became misfit only now had no second chance: it stays, and the model fails.)
    bent = [i for i in final.misfit_image_ids if i in failed and i not in final.failed_image_ids]
    still = list(final.failed_image_ids) + bent if final.model_supported else []
    stage.misfit_removed_image_ids = bent if final.model_supported else []
    if still:
        deregister_images(rec, still)
        final = verify_model(rec, pairs, data.keypoints, options.verification)
    posed = {int(i) for i in rec.reg_image_ids()}
    stage.final = final
    stage.replaced_image_ids = [i for i in placed if i in posed]
    stage.removed_image_ids = [i for i in failed if i not in posed] + \
        [i for i in still if i not in failed]
    logger.info("verification: %d suspect image(s): %d placed again by absolute pose, %d "
                "removed; %s", len(failed),
                len(stage.replaced_image_ids), len(stage.removed_image_ids),
                final.describe(names))
    stage.seconds = time.perf_counter() - t0
    return stage


def metric_ambiguity(m: ModelResult, data: DatabaseData, options: MapperOptions,
                     label: str) -> str:
    """Why the model must not be written (its camera centres lie on one line, as in a
    forward-moving sequence, and no focal-length prior fixes the metric upgrade), or ""."""
    spread = centre_spread(m.reconstruction)
    prior = any(data.cameras[data.images[int(i)].camera_id].has_prior_focal_length
                for i in m.image_ids)
    if spread >= options.min_centre_spread:
        return ""
    if prior:
        logger.warning("%s: camera centres nearly collinear (spread %.2g); the model relies on "
                       "the focal-length prior", label, spread)
        return ""
    logger.warning("%s: the camera centres of its %d placed images lie on one line (spread "
                   "%.2g < %g: a forward-moving sequence); without a focal-length prior its "
                   "metric upgrade is ambiguous, so no model is written for it", label,
                   m.reconstruction.num_reg_images(), spread, options.min_centre_spread)
    return ("camera centres collinear (forward-moving sequence): the metric upgrade is "
            "ambiguous without a focal prior")


def _unverified_message(result: MapperResult, failed: list[ModelResult],
                        options: MapperOptions, out: Path | None) -> str:
    """One sentence per failed model: what disagrees, and whether it was written."""
    names = {i: im.name for i, im in result.data.images.items()}
    parts = []
    for m in failed:
        n = m.reconstruction.num_reg_images()
        fate = ("written anyway (--write_unverified 1)" if options.write_unverified and out
                else "returned anyway (in the exception's models)" if options.write_unverified
                else "not written (--write_unverified 1 writes it)" if out
                else "not returned (write_unverified returns it)")
        parts.append(f"a model of {n} images failed verification and was {fate}: "
                     f"{m.verification.final.describe(names, max_items=3)}")
    return "; ".join(parts) + "."


def centre_spread(rec: Any) -> float:
    """σ2/σ1 of the registered images' centred camera centres: 0 when they lie on one line."""
    C = np.array([rec.image(i).projection_center() for i in rec.reg_image_ids()], np.float64)
    if len(C) < 3 or not np.all(np.isfinite(C)):
        return 0.0
    s = np.linalg.svd(C - C.mean(axis=0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def _registered_position(proj) -> np.ndarray:
    """(n,) position of each view among the registered views (-1: not registered)."""
    reg = np.flatnonzero(proj.registered)
    reg_pos = np.full(len(proj.registered), -1)
    reg_pos[reg] = np.arange(reg.size)
    return reg_pos


def _registered_observations(problem: ComponentProblem, proj):
    """Observations of the registered views: (mask (n_obs,), view among registered, track,
    xy)."""
    keep = proj.registered[problem.obs_view]
    reg_pos = _registered_position(proj)
    sub = problem.tracks
    return keep, reg_pos[problem.obs_view[keep]], sub.obs_track[keep], sub.obs_xy[keep]


def _build_metric(problem: ComponentProblem, proj, data: DatabaseData, K, R, t,
                  max_err: float, in_core: np.ndarray | None = None):
    """Tracks triangulated from metric cameras K [R | t] into a pycolmap reconstruction."""
    keep, ov, ot, oxy = _registered_observations(problem, proj)
    reg = np.flatnonzero(proj.registered)
    sub = problem.tracks
    X, ok = triangulate_metric(K, R, t, problem.sizes[reg], ov, ot, oxy, sub.n_tracks, max_err,
                               obs_mask=in_core)
    sel = np.flatnonzero(keep)[ok if in_core is None else ok & in_core]
    return build_reconstruction(
        data.cameras, data.images, data.keypoints, problem.image_ids[reg], K, R, t, X,
        sub.obs_image_id[sel], sub.obs_point2D_idx[sel], sub.obs_track[sel])
