"""The mapper's options: one tree of per-stage dataclasses (each stage's own beside its code),
the mapper's own switches, and the views of it that each stage takes (``upgrade_choice``,
``metric_refinement``).  ``validate`` checks the tree before a run; the run then resolves it
once (controllers.plan: threads, seed) and never rewrites it."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import UserError
from ..estimators.calibrated_pairs import CalibratedPairsOptions
from ..estimators.cluster_merge import ClusterMergeOptions
from ..estimators.efns import EFNSOptions
from ..estimators.known_calibration import KnownCalibrationOptions
from ..estimators.metric_ba import MetricBAOptions
from ..estimators.metric_refinement import MetricRefinementOptions
from ..estimators.projective_ba import ProjectiveBAOptions
from ..estimators.self_calibration import SelfCalibrationOptions
from ..io.database import ReadOptions, check_lock_timeout
from ..processors.calibration_blocks import CalibrationBlockOptions
from ..processors.pair_filter import PairFilterOptions
from ..processors.partition import PartitionOptions
from ..processors.upgrade_choice import UpgradeChoiceOptions
from ..processors.verification import VerificationOptions
from ..processors.view_graph_cleaning import ViewGraphCleaningOptions
from ..scene.tracks import TrackOptions
from .projective import ProjectiveOptions


@dataclass
class MapperOptions:
    """All options of the mapper; the nested dataclasses are each stage's own."""

    read: ReadOptions = field(default_factory=ReadOptions)
    pair_filter: PairFilterOptions = field(default_factory=PairFilterOptions)
    tracks: TrackOptions = field(default_factory=TrackOptions)
    #: Re-estimate every pair's F by maximum likelihood (EFNS) before the global stage.
    use_efns: bool = True
    #: EFNS starts from COLMAP's F (the same optimum as a Taubin start on real data, one step
    #: fewer) and drops the matches farther than 3 σ̂ (the pair's robust noise level, at least
    #: 0.5 px) from the ML F, then re-estimates once: a matcher's 4 px epipolar band lets
    #: through wrong matches on repeated structure, which would chain into wrong tracks.
    efns: EFNSOptions = field(default_factory=lambda: EFNSOptions(
        init="given", outlier_sigmas=3.0, max_drop_rounds=1))
    #: Build the tracks from the matches EFNS kept (True) or from all of COLMAP's inliers.
    tracks_from_efns_inliers: bool = True
    #: The projective BA with a Cauchy loss (2 px, then 0.5 px) instead of the paper's Huber
    #: (0.3, 0.01 px): wrong matches that survive the epipolar test (repeated structure) pull
    #: a Huber BA into a wrong minimum; a redescending loss ignores them (docs/method.md).
    #: Its last stage stops at a relative cost decrease of 1e-3, not the paper's 1e-4: with
    #: ~1 px noise most inliers sit where the Cauchy loss is concave, the steps shrink
    #: geometrically, and the metric BAs that follow refine the cameras anyway.
    projective: ProjectiveOptions = field(default_factory=lambda: ProjectiveOptions(
        loss_scale_px=(2.0, 0.5), ba=ProjectiveBAOptions(loss="cauchy",
                                                         function_tolerance=1e-3)))
    self_calibration: SelfCalibrationOptions = field(default_factory=SelfCalibrationOptions)
    #: When the whole projective frame has no consistent upgrade and its upgrade does not
    #: explain the images: try the upgrade of its largest block of co-visible views that has
    #: one, and place the other images by absolute pose (processors.calibration_blocks).  It
    #: gets castle-P30 right on the first attempt, without a focal-length guess.
    calibration_blocks: CalibrationBlockOptions = field(default_factory=CalibrationBlockOptions)
    #: A component of more than ``partition.leaf_max_num_images + partition.image_overlap``
    #: images is reconstructed as overlapping clusters (processors.partition), each alone,
    #: merged by their shared images (estimators.cluster_merge), then refined and verified as
    #: one model: one projective frame of a large aerial survey bends until no metric upgrade
    #: explains it; clusters of a few dozen images do not.
    partition: PartitionOptions = field(default_factory=PartitionOptions)
    #: Calibrate a partitioned component once: the first cluster self-calibrates (and tests
    #: its principal points), and every other cluster is upgraded with its refined cameras
    #: (estimators.known_calibration: no focal search, no candidate BAs, the intrinsics held
    #: in its metric BA) — a cluster the calibration does not explain self-calibrates on its
    #: own.  The merged model refines the intrinsics once.  False: every cluster
    #: self-calibrates.  Where every camera has a focal-length prior (EXIF) the priors are the
    #: calibration, and the first cluster is upgraded with them too.
    calibrate_once: bool = True
    known_calibration: KnownCalibrationOptions = field(default_factory=KnownCalibrationOptions)
    #: A cluster under a decided calibration whose projective frame the calibration does not
    #: explain in full (a frame bent by ill-conditioned F's of near-planar pairs) is built
    #: again with those pairs' F from their essential matrix (estimators.calibrated_pairs),
    #: and the better upgrade of the two is kept.
    calibrated_pairs: CalibratedPairsOptions = field(default_factory=CalibratedPairsOptions)
    cluster_merge: ClusterMergeOptions = field(default_factory=ClusterMergeOptions)
    #: Ceres' relative function tolerance 1e-3: the metric BA starts from cameras already
    #: refined on the core tracks, and 1e-3 gives the same rotations and focal lengths as 1e-6
    #: on the Strecha scenes in a quarter of the iterations.  The model's last BA (after the
    #: verification) is plain least squares, as COLMAP's global BA: the robust rounds have
    #: filtered the outliers, and a Cauchy loss at 1 px would down-weight the inliers
    #: themselves where the noise is ~1 px (docs/performance.md has the figures).
    metric_ba: MetricBAOptions = field(
        default_factory=lambda: MetricBAOptions(function_tolerance=1e-3, final_loss="trivial"))
    #: The projective core runs on each image's this many longest tracks (0: all); every track
    #: is triangulated from the metric cameras afterwards.
    core_tracks_per_image: int = 1000
    #: After the BA on the core tracks: complete the tracks, then one full BA and filter (True),
    #: instead of BA, filter, complete, BA, filter: the same rotations and focal lengths with
    #: one full BA fewer.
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
    #: them everywhere.  Removing can cut a survey into weakly linked flight lines: pairs whose
    #: matches lie in a narrow band have ill-conditioned F's that the cleaning cannot tell from
    #: wrong ones.  The final verification catches what down-weighting lets through.
    remove_suspect_pairs: bool = False
    suspect_weight: float = 0.01
    #: Pairs the matcher found planar or planar-or-panoramic (COLMAP's config 4 and 6: a
    #: homography explains most of the F inliers) get this times their inlier count in the
    #: triplet cover and ADMM: such an F is fixed by the matches only up to a family
    #: ([e']× H for any epipole e'), so the triplets built on it can be inconsistent.  The
    #: tracks and the BAs keep their matches.  1: no down-weighting (down-weighting was not
    #: better on the whole).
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
    #: reported as not placed).  One flight line with 1.5 m of jitter has a spread of about
    #: 0.01 and self-calibrates to a focal length 5–26 % off; the Strecha arcs and courtyard
    #: have 0.14–0.80.
    min_centre_spread: float = 0.05
    #: Replace models already in the output folder.
    overwrite: bool = False
    #: Also write each model's projective cameras as ``projective_cameras.txt``.
    write_projective: bool = False
    #: Write binary (True) or text (False) models.
    binary: bool = True
    #: Seed of every random choice (the same database and options give the same model with
    #: ``num_threads = 1``).
    seed: int = 0
    #: Threads (COLMAP's flag; ≤ 0: all cores): the projective BA's compiled kernels, EFNS's
    #: compiled route, the view-graph cleaning and pycolmap's bundle adjustment (Ceres).
    #: EFNS's numpy route (``GPSFM_NO_NUMBA=1``) stays on one thread.  With more than one
    #: thread the model can differ between runs at rounding level (Ceres' threaded BA);
    #: ``num_threads = 1`` repeats exactly.
    num_threads: int = -1
    #: A partitioned component's clusters after the first run on a Dask cluster of this many
    #: worker processes on this machine (controllers.cluster_local; each with num_threads /
    #: workers threads, one cluster at a time); ≤ 0: one per thread; 1: one after the other
    #: in this process.  The model does not depend on it (each cluster's random seed is its
    #: own, and every cluster runs with a worker's threads wherever it runs).
    cluster_workers: int = 0
    #: A cluster whose worker has not answered within this many seconds (counted from when
    #: the task was handed over, or from the first cluster's decision it waited for) is given
    #: up: cancelled (a local worker process holding it is killed), the cluster's images
    #: placed by absolute pose like a failed cluster's, so a hang costs this long, not the
    #: run.  A worker lost mid-task is another matter: Dask runs its task again elsewhere.
    #: Raise it together with ``--leaf_max_num_images``.  The first cluster, which runs in
    #: this process, has no limit.  0: no limit.
    cluster_timeout_s: float = 600.0
    #: A running Dask scheduler (``tcp://HOST:PORT``: ``dask scheduler`` with ``dask worker``s,
    #: dask-jobqueue, Kubernetes) that runs the clusters after the first instead of worker
    #: processes here (controllers.cluster_dask; each cluster one at a time on a worker, with
    #: one thread).  Nothing of this machine's disk is read there: the component's data
    #: travels with the job.  Empty: a Dask cluster of worker processes here
    #: (``cluster_workers``).
    scheduler_address: str = ""

    def validate(self) -> None:
        """Raises UserError naming the first invalid option (each stage's own checks, then
        the mapper's and those across stages)."""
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
            (0 < self.suspect_weight <= 1, "suspect_weight must be in (0, 1]"),
            (0 < self.planar_weight <= 1, "planar_weight must be in (0, 1]"),
            (self.cluster_timeout_s >= 0, "cluster_timeout_s must be 0 (no limit) or more"),
            (not self.scheduler_address or "://" in self.scheduler_address,
             "scheduler_address must be a Dask scheduler's address, such as tcp://HOST:8786"),
            (self.verification.max_epipolar_error_px > 0,
             "verify_max_epipolar_error must be positive"),
            (not self.metric_ba.validate(), self.metric_ba.validate()),
            (not self.calibration_blocks.validate(), self.calibration_blocks.validate()),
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

    # The stages' views of the tree ------------------------------------------------------------

    def upgrade_choice(self, metric_ba: MetricBAOptions) -> UpgradeChoiceOptions:
        """The upgrade choice's options, its candidates judged with ``metric_ba`` (the run's
        metric BA under its principal-point decision: RunPlan.metric_ba)."""
        return UpgradeChoiceOptions(
            self_calibration=self.self_calibration, metric_ba=metric_ba,
            calibration_blocks=self.calibration_blocks, use_blocks=self.register_images,
            max_candidates=self.max_upgrade_candidates, min_model_size=self.min_model_size,
            core_tracks=self.core_tracks_per_image > 0, known_calibration=self.known_calibration)

    def metric_refinement(self, metric_ba: MetricBAOptions) -> MetricRefinementOptions:
        """The metric refinement's options with ``metric_ba`` (RunPlan.metric_ba)."""
        return MetricRefinementOptions(
            ba=metric_ba, core_tracks=self.core_tracks_per_image > 0,
            single_round=self.metric_single_round, register_images=self.register_images,
            register_min_inliers=self.register_min_inliers,
            relocalize_min_fraction=self.relocalize_min_fraction)
